"""The viewer page at `/` in a real headless Chromium (Debian's chromium + chromium-driver,
driven by Selenium) against a real `python -m service`: the page loads with the STB pair, its
pose request draws 21 points in each view and in the 3D view, the 3D view turns with the
mouse, the bundle / alarm / jobs panels fill in, an uploaded pair is posed; the screenshot of
the STB answer is saved to docs/viewer.png. Skipped, with the reason, without Chromium."""

from __future__ import annotations

import os

import pytest

from clients import Client
from tests.support.browser import chromium, needs_chromium, wait_for
from tests.support.server import ADMIN_TOKEN, ROOT, STB

# The committed screenshot is rewritten only on request (S2DHAND_UPDATE_SCREENSHOT=1), so a
# test run leaves the work tree as it found it.
SCREENSHOT = ROOT / "docs" / "viewer.png"
# The viewer's joint colours (viewer.js): wrist, then thumb .. little.
PALETTE = {(0, 0, 0), (0xE6, 0x19, 0x4B), (0xF5, 0x82, 0x31), (0x3C, 0xB4, 0x4B), (0x43, 0x63, 0xD8),
           (0x91, 0x1E, 0xB4)}

pytestmark = needs_chromium


@pytest.fixture(scope="module")
def browser():
    with chromium(console_log=True) as driver:
        yield driver


def _wait(driver, script: str, timeout_s: float = 120.0):
    return wait_for(driver, script, timeout_s,
                    lambda d: "status: " + d.execute_script("return document.getElementById('status').textContent"))


def _wait_posed(driver) -> None:
    _wait(driver, "const s = document.getElementById('status').dataset.state; return s === 'done' || s === 'error'")
    status = driver.execute_script("return document.getElementById('status').textContent")
    assert driver.execute_script("return document.getElementById('status').dataset.state") == "done", status


# The pixel under each drawn point of a view: its own colour, or another joint's / the white
# outline where points overlap; never the photo underneath.
PIXELS = """
const key = arguments[0], c = document.getElementById(key), ctx = c.getContext('2d');
return viewer.drawn[key].map(([u, v]) =>
  Array.from(ctx.getImageData(Math.round(u), Math.round(v), 1, 1).data.slice(0, 3)));
"""


def _check_points(driver, key: str) -> list[list[float]]:
    drawn = driver.execute_script(f"return viewer.drawn.{key}")
    uv = driver.execute_script(f"return viewer.result.{key}.uv_px")
    assert len(drawn) == 21 and drawn == uv  # 21 points, where the answer says
    pixels = [tuple(p) for p in driver.execute_script(PIXELS, key)]
    on_skeleton = sum(p in PALETTE for p in pixels)
    assert all(p in PALETTE or p == (255, 255, 255) for p in pixels), pixels
    assert on_skeleton >= 15, pixels  # most points are not covered by a neighbour's outline
    return drawn


def test_viewer_poses_the_stb_pair_and_an_uploaded_pair(browser, service_server, tmp_path):
    d = browser
    d.get(service_server.url + "/")
    assert d.title == "S2DHand viewer"
    _wait_posed(d)  # the page loads the STB pair and asks for its pose by itself
    for key in ("view1", "view2"):
        _check_points(d, key)
    assert len(d.execute_script("return viewer.drawn.view3d")) == 21
    assert d.execute_script("return viewer.result.hand") == "left"
    with Client(service_server.url, timeout=60) as c:
        active = c.bundles().active
    _wait(d, f"return document.getElementById('bundle').textContent.includes({active!r})", 30)
    _wait(d, "return document.getElementById('alarm').textContent.startsWith('layout ')", 30)
    shot = SCREENSHOT if os.environ.get("S2DHAND_UPDATE_SCREENSHOT") == "1" else tmp_path / "viewer.png"
    assert d.save_screenshot(str(shot)) and shot.stat().st_size > 0

    # the 3D view turns with the mouse
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    before = d.execute_script("return [viewer.yaw, viewer.drawn.view3d]")
    canvas = d.find_element(By.ID, "view3d")
    ActionChains(d).move_to_element(canvas).click_and_hold().move_by_offset(80, 30).release().perform()
    after = d.execute_script("return [viewer.yaw, viewer.drawn.view3d]")
    assert after[0] > before[0] and after[1] != before[1] and len(after[1]) == 21

    # the jobs panel with the admin token
    token = d.find_element(By.ID, "token")
    token.send_keys(ADMIN_TOKEN)
    d.find_element(By.ID, "box1").click()  # leaving the field commits it (change event)
    _wait(d, "return !document.getElementById('jobs').textContent.includes('enter the admin token')", 30)
    assert "forbidden" not in d.find_element(By.ID, "jobs").text

    # upload a pair (swapped views, no boxes: the full-image rule) and pose it
    d.find_element(By.ID, "file1").send_keys(str(STB / "BB_right_0.png"))
    d.find_element(By.ID, "file2").send_keys(str(STB / "BB_left_0.png"))
    _wait(d, "return viewer.images[0] && viewer.images[1] && viewer.result === null && "
             "document.getElementById('box1').value === ''", 30)
    d.find_element(By.ID, "hand").send_keys("right")
    d.find_element(By.ID, "run").click()
    _wait_posed(d)
    assert d.execute_script("return viewer.result.view1.box_source") == "full_image"
    for key in ("view1", "view2"):
        _check_points(d, key)
    errors = [e for e in d.get_log("browser") if e["level"] == "SEVERE" and "favicon.ico" not in e["message"]]
    assert not errors, errors  # no script error, no failed request
