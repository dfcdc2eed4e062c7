"""The dashboard in a real headless browser: Debian chromium driven by Playwright.

Starts the dashboard on a random-initialised tiny run (port 0), waits for the 3D canvas,
clicks "Single step" twice and checks that the server made two decisions and that the camera
panel changed; a second tab shows the same session, and closing it leaves the server serving
the first. Saves a screenshot to test-artifacts/dashboard.png.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from dashboards.bench import CHROMIUM, launch_chromium, random_run

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).is_file(), reason=f"Debian chromium is not installed at {CHROMIUM} (apt-get install -y chromium)"
)

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
TIMEOUT_MS = 180_000


def wait_for(condition, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {condition.__doc__ or condition}")
        time.sleep(0.1)


def test_single_step_twice_in_chromium(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    from dashboards.app import start

    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", port=0, max_steps=100)
    try:
        with sync_api.sync_playwright() as playwright:
            browser = launch_chromium(playwright)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.set_default_timeout(TIMEOUT_MS)
                page.goto(app.url)
                page.wait_for_selector("canvas")
                wait_for(lambda: len(app.server.get_clients()) == 1)
                cameras = page.locator("img:visible")
                cameras.first.wait_for(state="visible")
                before = [cameras.nth(i).screenshot() for i in range(cameras.count())]
                start_count, start_renders = app.session.decisions_made, app.rendered

                step = page.get_by_role("button", name="Single step")
                for clicks in (1, 2):
                    step.click()
                    wait_for(
                        lambda clicks=clicks: (
                            app.session.decisions_made == start_count + clicks
                            and app.rendered >= start_renders + clicks
                        )
                    )
                assert app.session.decisions_made == start_count + 2
                assert len(app.session.live.frames) == 1 + 2 * app.session.settings.execute
                sync_api.expect(page.get_by_text(f"decisions {start_count + 2}")).to_be_visible(timeout=TIMEOUT_MS)
                page.wait_for_timeout(2000)  # let the browser draw the last update
                after = [cameras.nth(i).screenshot() for i in range(cameras.count())]
                assert len(after) == len(before) and after != before, (
                    "the camera panel did not change after two decisions"
                )
                for notice in page.get_by_role("alert").get_by_role("button").all():  # the software-WebGL notice
                    notice.click()
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "dashboard.png"))

                second = browser.new_page(viewport={"width": 1400, "height": 900})
                second.set_default_timeout(TIMEOUT_MS)
                second.goto(app.url)
                try:
                    wait_for(lambda: len(app.server.get_clients()) == 2, timeout=60.0)
                except AssertionError:  # on a loaded machine a first websocket can time out: reload, as a user would
                    second.reload()
                    wait_for(lambda: len(app.server.get_clients()) == 2)
                sync_api.expect(second.get_by_text(f"decisions {start_count + 2}")).to_be_visible(timeout=TIMEOUT_MS)
                second.close()
                wait_for(lambda: len(app.server.get_clients()) == 1)
                step.click()
                sync_api.expect(page.get_by_text(f"decisions {start_count + 3}")).to_be_visible(timeout=TIMEOUT_MS)
            finally:
                browser.close()
    finally:
        app.close()
