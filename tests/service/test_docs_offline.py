"""The API docs with no internet: a real headless Chromium (Debian's chromium + chromium-driver,
driven by Selenium, as tests/clients/test_viewer.py) whose every request off loopback goes to a
dead proxy and whose every host name fails to resolve opens `/docs` of a real
`python -m service` and finds every operation of the schema listed; every file the pages
loaded came from the service. That the network is off is checked too: a CDN fetch fails.
Skipped, with the reason, without Chromium."""

from __future__ import annotations

import pytest

from tests.support.browser import chromium, needs_chromium, wait_for

CDN = "https://cdn.jsdelivr.net/npm/swagger-ui-dist@5/swagger-ui-bundle.js"

pytestmark = needs_chromium


@pytest.fixture(scope="module")
def offline_browser():
    # The network off: loopback is direct (Chromium never proxies it), everything else goes to
    # port 9 (discard, nothing listens), and no name resolves.
    with chromium("--proxy-server=http://127.0.0.1:9",
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1") as driver:
        driver.set_script_timeout(30)
        yield driver


def _wait(driver, script: str, timeout_s: float = 60.0):
    return wait_for(driver, script, timeout_s, lambda d: f"page: {d.page_source[:2000]}")


def _operations(server) -> set[tuple[str, str]]:
    with server.client() as c:
        schema = c.get("/openapi.json").json()
    return {(method.upper(), path) for path, item in schema["paths"].items() for method in item}


def _resources_off_the_service(driver, url: str) -> list[str]:
    names = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    return [n for n in names if not n.startswith(url)]


def test_the_network_is_off(offline_browser, service_server):
    offline_browser.get(service_server.url + "/healthz")
    result = offline_browser.execute_async_script(
        "const done = arguments[arguments.length - 1];"
        f"fetch({CDN!r}, {{mode: 'no-cors'}}).then(() => done('reached'), (e) => done('failed: ' + e));")
    assert result.startswith("failed"), result


def test_swagger_ui_lists_every_operation_offline(offline_browser, service_server):
    d = offline_browser
    d.get(service_server.url + "/docs")
    expected = _operations(service_server)
    shown = _wait(d, """
        const ops = [...document.querySelectorAll('.opblock')].map(o => [
            o.querySelector('.opblock-summary-method')?.textContent.trim(),
            o.querySelector('.opblock-summary-path')?.getAttribute('data-path')]);
        return ops.length ? ops : null;""")
    assert {(m, p) for m, p in shown} == expected
    assert d.execute_script("return document.querySelector('.info .title')?.textContent").startswith("S2DHand")
    assert _resources_off_the_service(d, service_server.url) == []
