"""A service without an admin token refuses every change (admin_disabled), and SIGTERM lets
the request in flight finish, refuses new connections, then exits."""

import signal
import threading
import time

import httpx
import pytest

from tests.support.server import assert_error, start_server, stb_request


@pytest.fixture(scope="module")
def tokenless(tmp_path_factory):
    """One server for both tests; the SIGTERM test (last in this file) ends it."""
    server = start_server(tmp_path_factory.mktemp("tokenless") / "data", token=None, max_batch=4)
    yield server
    server.stop()


def test_no_token_means_changes_are_disabled(tokenless):
    with tokenless.client() as c:
        bundle = c.get("/readyz").json()["bundle_id"]
        for method, path in (("POST", f"/v1/bundles/{bundle}/activate"), ("POST", "/v1/bundles/rollback"),
                             ("DELETE", f"/v1/bundles/{bundle}"), ("POST", "/v1/bundles")):
            r = c.request(method, path, headers={"Authorization": "Bearer anything"})
            assert_error(r, 403, "admin_disabled")
        assert c.get("/v1/bundles").status_code == 200


def test_sigterm_finishes_the_request_in_flight(tokenless):
    files, data = stb_request()
    request = httpx.Request("POST", tokenless.url + "/v1/pose", files=files, data=data)
    body = request.read()
    half = len(body) // 2
    first_sent, resume = threading.Event(), threading.Event()

    def slow_body():
        yield body[:half]
        first_sent.set()  # the server is now reading this request
        resume.wait(10)
        yield body[half:]

    result = {}

    def send():
        with httpx.Client(timeout=60) as c:
            result["r"] = c.post(tokenless.url + "/v1/pose", content=slow_body(),
                                 headers={"content-type": request.headers["content-type"]})

    thread = threading.Thread(target=send)
    thread.start()
    assert first_sent.wait(10)
    time.sleep(0.3)
    tokenless.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    refused = False
    while time.monotonic() < deadline and not refused:  # new connections are refused
        try:
            httpx.get(tokenless.url + "/healthz", timeout=1)
            time.sleep(0.05)
        except httpx.TransportError:
            refused = True
    assert refused
    assert tokenless.proc.poll() is None  # still running: the request is in flight
    resume.set()
    thread.join(30)
    r = result["r"]
    assert r.status_code == 200, r.text
    assert r.json()["view1"]["joints_mm"]
    code = tokenless.proc.wait(30)
    assert code in (0, -signal.SIGTERM)  # uvicorn re-raises the signal it handled
    assert "Traceback" not in tokenless.log_text()
