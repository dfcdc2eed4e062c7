"""``python -m dashboards.screenshot``: the dashboard saved as a PNG from a real headless browser."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import pytest

from dashboards import screenshot as module
from dashboards.bench import CHROMIUM


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "picture.jpg"], "must name a .png file"),
        (["--out", "no-such-folder/picture.png"], "must name a .png file in a folder that exists"),
        (["--out", "picture.png", "--decisions", "0"], "decisions"),
    ],
)
def test_bad_flags_exit_2_with_one_line_before_anything_starts(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(module, "random_run", lambda *a, **k: pytest.fail("a run was built for a refused request"))
    monkeypatch.setattr(sys, "argv", ["screenshot", *args])
    with pytest.raises(SystemExit) as exit_:
        module.main()
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason=f"Debian chromium is not installed at {CHROMIUM}")
def test_the_screenshot_is_the_page_after_its_decisions(tmp_path):
    pytest.importorskip("playwright.sync_api")
    out = module.screenshot(tmp_path / "dashboard.png", decisions=1, width=800, height=600)
    from PIL import Image

    with Image.open(out) as saved:
        assert saved.mode == "P" and len(saved.getcolors()) <= module.PALETTE_COLOURS
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (600, 800, 3)
    assert image.std() > 10  # a drawn page, not a blank one
