"""The dashboard as a browser shows it, saved as a PNG (the README's picture).

    .venv/bin/python -m dashboards.screenshot --run runs/demo --out docs/dashboard.png

serves the run's dashboard on a free loopback port, makes ``decisions`` decisions of test episode
``seed`` of ``task``, opens the page in headless Debian chromium (:func:`dashboards.bench.launch_chromium`,
never a downloaded browser) and saves the page once it shows them, as a PNG of :data:`PALETTE_COLOURS`
colours. Without ``--run`` it shows a random-initialised tiny model: the layout, not a policy.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import tyro

from dashboards.bench import launch_chromium, random_run
from eva_lab.envs import EVAL_SEED_OFFSET
from eva_lab.validate import positive_int

TIMEOUT_S = 300.0
"""How long the browser may take to show the decisions (software WebGL on a busy machine is slow)."""


def _wait_until(condition, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"the dashboard did not show {what} within {TIMEOUT_S:.0f} s")
        time.sleep(0.2)


def screenshot(
    out: Path,
    run: Path | None = None,
    task: str = "reach-v3",
    seed: int = EVAL_SEED_OFFSET,
    decisions: int = 4,
    width: int = 1400,
    height: int = 900,
) -> Path:
    """Save the dashboard of ``run`` (a random tiny model without one) after ``decisions`` decisions to ``out``."""
    from playwright.sync_api import sync_playwright

    from dashboards.app import start

    positive_int("decisions", decisions)
    out = Path(out)
    if out.suffix != ".png" or not out.parent.is_dir():
        raise ValueError(f"--out {out} must name a .png file in a folder that exists")
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(run) if run is not None else random_run(Path(scratch) / "tiny", "tiny")
        app = start(root, task=task, seed=seed, port=0)
        try:
            with sync_playwright() as playwright:
                browser = launch_chromium(playwright)
                try:
                    _capture(app, browser, out, decisions, width, height)
                finally:
                    browser.close()
        finally:
            app.close()
    return out


def _capture(app, browser, out: Path, decisions: int, width: int, height: int) -> None:
    page = browser.new_page(viewport={"width": width, "height": height})
    page.set_default_timeout(TIMEOUT_S * 1000)
    page.goto(app.url)
    page.wait_for_selector("canvas")
    _wait_until(lambda: len(app.server.get_clients()) == 1, "a connected browser")
    step = page.get_by_role("button", name="Single step")
    start_count = app.session.decisions_made
    for made in range(1, decisions + 1):
        step.click()
        _wait_until(lambda made=made: app.session.decisions_made >= start_count + made, f"decision {made}")
    page.get_by_text(f"decisions {start_count + decisions}").wait_for(state="visible")
    page.wait_for_timeout(2000)  # the last update drawn
    for notice in page.get_by_role("alert").get_by_role("button").all():  # the software-WebGL notice
        notice.click()
    page.screenshot(path=str(out))
    _palette(out)


PALETTE_COLOURS = 128
"""Colours of the saved PNG's palette: a page of flat panels and one shaded scene stays legible in 128, at about a
quarter of the full-colour file's size (the picture is committed beside the README)."""


def _palette(path: Path) -> None:
    from PIL import Image

    with Image.open(path) as page:
        image = page.convert("RGB")
    image.quantize(colors=PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main() -> None:
    """``python -m dashboards.screenshot``: the flags are :func:`screenshot`'s arguments; exit 2 on bad input."""
    try:
        print(tyro.cli(screenshot))
    except (ValueError, FileNotFoundError, TimeoutError) as err:
        print(f"dashboards.screenshot: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
