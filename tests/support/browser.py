"""The headless Chromium the page tests drive (Debian's chromium + chromium-driver, through
Selenium): one way to start it, one way to wait on the page, one skip rule where it is missing."""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
needs_chromium = pytest.mark.skipif(CHROMIUM is None or DRIVER is None,
                                    reason="needs chromium and chromedriver (apt-get install chromium chromium-driver)")
_ARGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
         "--window-size=1400,900")


@contextmanager
def chromium(*extra_args: str, console_log: bool = False) -> Iterator[object]:
    """A Selenium Chrome driver on a fresh profile (removed afterwards); `extra_args` are
    Chromium switches, `console_log` keeps the page's console for `driver.get_log`."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="test-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (*_ARGS, f"--user-data-dir={profile}", *extra_args):
        opts.add_argument(arg)
    if console_log:
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def wait_for(driver, script: str, timeout_s: float, describe: Callable[[object], str] = lambda d: "") -> object:
    """Run `script` every 0.1 s until it returns something truthy (returned); an
    AssertionError after `timeout_s`, with `describe(driver)` appended."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for: {script}; {describe(driver)}")
