"""The Python client and `python -m clients` against a real `python -m service` on loopback:
every method (sync and async), every error code mapped to its own exception, 503 retries
(against a real local HTTP server that answers 503 + Retry-After), unreachable services."""

from __future__ import annotations

import asyncio
import gzip
import inspect
import json
import re
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from clients import AsyncClient, Client, Pair, calls
from clients import errors as E
from clients import models as M
from clients.client import METHODS
from tests.support.server import ADMIN_TOKEN, ROOT, STB, start_server

BOXES = json.loads((STB / "boxes.json").read_text())
LEFT, RIGHT = STB / "BB_left_0.png", STB / "BB_right_0.png"
BOX1, BOX2 = BOXES["BB_left_0.png"], BOXES["BB_right_0.png"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("clients") / "data", max_batch=2, max_batch_pairs=3,
                     max_image_bytes=1_500_000, min_pairs=4, cancel_deadline_s=2)
    yield s
    s.stop()


@pytest.fixture
def client(server):
    with Client(server.url, ADMIN_TOKEN, timeout=120) as c:
        yield c


def _flat(rows: list[list[float]]) -> list[float]:
    return [v for row in rows for v in row]


def _free_port_url() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"  # closed again: nothing listens there


def _cli(*args: str, url: str, token: str | None = ADMIN_TOKEN, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "clients", "--url", url, *(["--token", token] if token else []), *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


# --------------------------------------------------------------------------- shape of the API
def test_both_clients_have_the_same_methods_and_signatures():
    for name in [*METHODS, "wait"]:
        s, a = getattr(Client, name), getattr(AsyncClient, name)
        assert inspect.signature(s) == inspect.signature(a), name
        assert inspect.iscoroutinefunction(a) and not inspect.iscoroutinefunction(s), name


def test_every_operation_is_a_method_of_both_clients_with_its_parameters():
    """clients/calls.py builds each request once; both clients have one method per operation
    (METHODS), written in source, taking exactly the parameters of its request builder."""
    operations = {n for n, f in vars(calls).items()
                  if inspect.isfunction(f) and f.__module__ == calls.__name__ and not n.startswith("_")}
    public = {n for n in vars(Client) if not n.startswith("_")} - {"wait", "close"}
    assert set(METHODS) == operations == public and len(METHODS) == len(set(METHODS))
    for name in METHODS:
        params = list(inspect.signature(getattr(calls, name)).parameters.values())
        assert list(inspect.signature(getattr(Client, name)).parameters.values())[1:] == params, name
        assert getattr(Client, name).__doc__ == getattr(AsyncClient, name).__doc__, name


def test_the_client_imports_without_numpy():
    code = ("import sys, clients, clients.cli; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'cv2')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_timeouts_are_always_set():
    with pytest.raises(ValueError, match="timeouts"):
        Client("http://127.0.0.1:1", timeout=0)
    with Client("http://127.0.0.1:1") as c:
        assert c._http.timeout.read and c._http.timeout.connect


def test_local_input_is_refused_before_sending_with_the_clients_own_errors(tmp_path):
    """A local file or argument the client cannot use raises a LocalInputError (a ClientError,
    and still a ValueError / FileNotFoundError) with a local_* code, before any request: the
    URL here has no service, so a request would raise Unreachable instead."""
    (tmp_path / "only_view1" / "view1").mkdir(parents=True)
    with Client("http://127.0.0.1:1", token="t") as c:
        cases = [(lambda: c.pose(tmp_path / "missing.png", RIGHT), E.LocalFileNotFound, "missing.png"),
                 (lambda: c.pose(tmp_path, RIGHT), E.LocalFileUnreadable, "is a folder"),
                 (lambda: c.pose(LEFT, RIGHT, box1=(1, 2, 3)), E.InvalidArgument, "4 numbers"),
                 (lambda: c.pose_many([Pair(LEFT, RIGHT, box2=("a", 1, 2, 3))]), E.InvalidArgument, "4 numbers"),
                 (lambda: c.adapt("rig2", pairs=tmp_path / "pairs"), E.LocalFileNotFound, "view1/ and view2/"),
                 (lambda: c.adapt("rig2", pairs=tmp_path / "only_view1"), E.NotAFolderOfPairs, "no view2/"),
                 (lambda: c.adapt("rig2", dataset="d", settings="epochs=1"), E.InvalidArgument, "settings"),
                 (lambda: c.upload_bundle(tmp_path / "b.tar.gz"), E.LocalFileNotFound, "bundle archive")]
        for call, cls, text in cases:
            with pytest.raises(cls, match=re.escape(text)) as info:
                call()
            err = info.value
            assert isinstance(err, E.LocalInputError) and isinstance(err, E.ClientError) and isinstance(err, ValueError)
            assert err.code.startswith("local_") and str(err).startswith(err.code + ": ")
    assert issubclass(E.LocalFileNotFound, FileNotFoundError)
    assert not set(E.CODES) & {cls.code for cls in (E.LocalInputError, E.LocalFileNotFound, E.LocalFileUnreadable,
                                                     E.NotAFolderOfPairs, E.InvalidArgument)}


def test_cli_local_input_errors_exit_2_before_any_request(tmp_path):
    (tmp_path / "not_pairs").mkdir()
    for args, text in ((["adapt", "--pairs", str(tmp_path / "not_pairs")], "local_not_pairs"),
                       (["adapt", "--pairs", str(tmp_path / "nowhere")], "local_file_not_found"),
                       (["adapt", "--dataset", "d", "--settings", "[1]"], "local_invalid_argument"),
                       (["layout", "--set", "rig2", "--intrinsics", str(tmp_path / "K.json")], "local_file_not_found"),
                       (["pose", str(tmp_path / "missing.png"), str(RIGHT)], "local_file_not_found")):
        r = _cli(*args, url="http://127.0.0.1:1")
        assert r.returncode == 2 and text in r.stderr, (args, r.stderr)


# --------------------------------------------------------------------------- every method, sync
def test_health_and_pose_match_the_raw_answer(client, server):
    assert client.health() == M.Health(status="ok")
    ready = client.ready()
    r = client.pose(LEFT, RIGHT, box1=BOX1, box2=BOX2, hand="left")
    assert isinstance(r, M.PoseResult) and r.bundle_id == ready.bundle_id and r.hand == "left"
    assert len(r.view1.uv_px) == len(r.view2.uv_px) == len(r.fused.view1_mm) == 21
    assert r.view1.box_source == "request" and r.view1.box == pytest.approx(BOX1)
    files = {"view1": LEFT.read_bytes(), "view2": RIGHT.read_bytes()}
    raw = httpx.post(f"{server.url}/v1/pose", files=files, timeout=60,
                     data={"box1": ",".join(map(repr, BOX1)), "box2": ",".join(map(repr, BOX2)), "hand": "left"}).json()
    # same engine, same bytes
    assert r.fused.view1_mm == raw["fused"]["view1_mm"] and r.view2.uv_px == raw["view2"]["uv_px"]
    # bytes instead of paths, no boxes: the full-image rule
    whole = client.pose(LEFT.read_bytes(), RIGHT.read_bytes())
    assert whole.view1.box_source == "full_image"


def test_pose_many_answers_in_order(client):
    one = client.pose(LEFT, RIGHT, box1=BOX1, box2=BOX2, hand="left")
    batch = client.pose_many([Pair(LEFT, RIGHT, BOX1, BOX2, "left"), Pair(RIGHT, LEFT, hand="right")])
    assert isinstance(batch, M.PoseBatch) and len(batch.results) == 2
    assert _flat(batch.results[0].fused.view1_mm) == pytest.approx(_flat(one.fused.view1_mm), abs=1e-3)
    assert batch.results[1].hand == "right" and batch.results[1].view1.box_source == "full_image"


def test_bundle_methods_round_trip(client, tmp_path):
    from tests.support.bundles import variant

    listing = client.bundles()
    active = listing.active
    assert isinstance(listing, M.BundleList) and [b.bundle_id for b in listing.bundles if b.active] == [active]
    info = client.bundle(active)
    assert isinstance(info, M.BundleInfo) and info.active and len(info.rotation) == 3
    data = client.download_bundle(active)
    assert gzip.decompress(data)[:1]  # a gzip stream
    path = client.download_bundle(active, tmp_path)
    assert path == tmp_path / f"{active}.tar.gz" and path.read_bytes()[:2] == b"\x1f\x8b"

    archive = tmp_path / "v.tar.gz"
    archive.write_bytes(variant(tmp_path, "client-variant"))
    stored = client.upload_bundle(archive)
    assert stored.bundle_id == "client-variant" and not stored.active
    assert client.activate_bundle("client-variant") == M.ActiveBundle(active="client-variant", previous=active)
    assert client.pose(LEFT, RIGHT, box1=BOX1, box2=BOX2).bundle_id == "client-variant"
    assert client.rollback() == M.ActiveBundle(active=active, previous="client-variant")
    assert client.delete_bundle("client-variant") is None
    assert [b.bundle_id for b in client.bundles().bundles] == [active]


def test_layout_and_jobs(client, tmp_path):
    layout = client.layout()
    assert isinstance(layout, M.Layout) and isinstance(layout.alarm, M.Alarm) and layout.alarm.changed is False
    K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
    set_ = client.set_layout("stb", {"K1": K, "K2": K, "image_size1": [640, 480], "image_size2": [640, 480]})
    assert set_.name == "stb" and set_.intrinsics["K1"] == K and client.layout().intrinsics["K2"] == K
    assert isinstance(client.jobs(), M.JobList)


# --------------------------------------------------------------------------- async
def test_async_client_same_answers(server, tmp_path):
    async def run():
        async with AsyncClient(server.url, ADMIN_TOKEN, timeout=120) as c:
            health, listing, layout, jobs = await asyncio.gather(c.health(), c.bundles(), c.layout(), c.jobs())
            r = await c.pose(LEFT, RIGHT, box1=BOX1, box2=BOX2, hand="left")
            batch = await c.pose_many([Pair(LEFT, RIGHT, BOX1, BOX2, "left")])
            info = await c.bundle(listing.active)
            data = await c.download_bundle(listing.active)
            with pytest.raises(E.BundleNotFound):
                await c.activate_bundle("no-such-bundle")
            with pytest.raises(E.JobNotFound):
                await c.wait("no-such-job")
            return health, listing, layout, jobs, r, batch, info, data

    health, listing, layout, jobs, r, batch, info, data = asyncio.run(run())
    with Client(server.url, ADMIN_TOKEN, timeout=120) as c:
        assert health == c.health() and info == c.bundle(listing.active) and isinstance(jobs, M.JobList)
        assert r.fused == c.pose(LEFT, RIGHT, box1=BOX1, box2=BOX2, hand="left").fused
    assert _flat(batch.results[0].fused.view1_mm) == pytest.approx(_flat(r.fused.view1_mm), abs=1e-3)
    assert data[:2] == b"\x1f\x8b"


# --------------------------------------------------------------------------- errors
def _codes_in_service() -> set[str]:
    """Every error code the service can answer with: every domain code service/errors.py gives a
    status (the job store's among them), the HTTP codes, and the literal codes of the service's
    own raises."""
    from service import errors as SE

    codes = set(SE.STATUS) | set(SE.HTTP_CODES.values()) | {"internal", "field_missing", "invalid_request"}
    pattern = re.compile(r'(?:ServiceError|IntakeError|RegistryError|ImageError)\(\s*(?:\d+,\s*)?"([a-z_]+)"'
                         r'|^\s+code = "([a-z_]+)"', re.M)
    for path in (ROOT / "service").rglob("*.py"):
        for m in pattern.finditer(path.read_text()):
            codes.add(m.group(1) or m.group(2))
    return codes


def test_every_service_code_has_its_own_exception():
    codes = _codes_in_service()
    assert len(codes) > 30
    missing = sorted(codes - set(E.CODES))
    assert not missing, f"codes of the service without an exception in clients/errors.py: {missing}"
    assert len({cls for cls in E.ERROR_TYPES.values()}) == len(E.ERROR_TYPES)
    assert len({cls.__name__ for cls in E.ERROR_TYPES.values()}) == len(E.ERROR_TYPES)
    for code, cls in E.ERROR_TYPES.items():
        assert cls.code == code and getattr(E, cls.__name__) is cls and issubclass(cls, E.ServiceError)


def _expect(cls: type, fn, *args, **kw) -> E.ServiceError:
    with pytest.raises(cls) as info:
        fn(*args, **kw)
    exc = info.value
    assert type(exc) is cls and exc.code == cls.code and exc.message and 400 <= exc.status < 600, exc
    return exc


def test_error_codes_of_the_live_service_map_to_their_exceptions(client, server, tmp_path):
    png = LEFT.read_bytes()
    assert _expect(E.ImageUndecodable, client.pose, b"not an image", png).field == "view1"
    assert _expect(E.ImageEmpty, client.pose, png, b"").field == "view2"
    assert _expect(E.ImageTooLarge, client.pose, png + b"\0" * 1_500_000, png).status == 413
    assert _expect(E.BoxInvalid, client.pose, png, png, box1=(100, 100, 50, 50)).field == "box1"
    assert _expect(E.BoxOutsideImage, client.pose, png, png, box2=(5000, 5000, 5100, 5100)).field == "box2"
    _expect(E.TooManyPairs, client.pose_many, [Pair(png, png)] * 4)
    _expect(E.BundleNotFound, client.bundle, "no-such-bundle")
    _expect(E.BundleActive, client.delete_bundle, client.bundles().active)
    _expect(E.ArchiveInvalid, client.upload_bundle, b"not a tar.gz")
    _expect(E.JobNotFound, client.job, "no-such-job")
    _expect(E.JobNotFound, client.cancel, "no-such-job")
    _expect(E.InvalidLayout, client.set_layout, "bad name!")
    assert _expect(E.InvalidIntrinsics, client.set_layout, "ok", {"K1": [[1, 2]]}).field == "intrinsics.K1"
    _expect(E.InvalidSource, client.adapt, "stb", source="elsewhere")
    _expect(E.DatasetNotFound, client.adapt, "stb", dataset="no-such-set")
    _expect(E.InvalidSettings, client.adapt, "stb", source="recent", settings={"epochs": "many"})
    few = tmp_path / "few"
    for v in ("view1", "view2"):
        (few / v).mkdir(parents=True)
        (few / v / "0.png").write_bytes(png)
    _expect(E.TooFewPairs, client.adapt, "stb", pairs=few)
    with Client(server.url, token="", timeout=30) as anon:
        anon.token = None
        assert _expect(E.Unauthorized, anon.rollback).status == 401
    with Client(server.url, token="wrong", timeout=30) as bad:
        assert _expect(E.Forbidden, bad.jobs).status == 403
    # codes the client's own calls cannot provoke: raw requests, the answer parsed by error_for
    raw = [(httpx.post(f"{server.url}/v1/pose", files={"view1": png}), E.FieldMissing),
           (httpx.post(f"{server.url}/v1/pose", content=b"x", headers={"Content-Type": "text/plain"}),
            E.UnsupportedMediaType),
           (httpx.put(f"{server.url}/v1/layout", content=b"{", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}),
            E.InvalidJSON),
           (httpx.get(f"{server.url}/v1/nothing-here"), E.RouteNotFound),
           (httpx.post(f"{server.url}/v1/pose/json", json={"view1": 3}), E.InvalidRequest)]
    for r, cls in raw:
        exc = E.error_for(r.status_code, r.json())
        assert type(exc) is cls and exc.status == r.status_code, (r.status_code, r.text)


@pytest.mark.slow
def test_an_empty_store_and_a_service_without_token(tmp_path):
    empty = tmp_path / "no-shipped-bundles"
    empty.mkdir()
    s = start_server(tmp_path / "data", ready=False, shipped_bundles_dir=empty, max_batch=1)
    try:
        with Client(s.url, ADMIN_TOKEN, timeout=60) as c:
            assert _expect(E.NoActiveBundle, c.ready).status == 503
            assert _expect(E.NoActiveBundle, c.pose, LEFT, RIGHT).retry_after_s is None  # no hint: not retried
            _expect(E.NoPreviousBundle, c.rollback)
            assert c.bundles() == M.BundleList(active=None, previous=None, bundles=[])
        r = _cli("status", url=s.url)
        assert r.returncode == 0 and "not ready" in r.stdout, r.stderr
        r = _cli("pose", str(LEFT), str(RIGHT), url=s.url)
        assert r.returncode == 5 and "unavailable" in r.stderr
    finally:
        s.stop()
    s = start_server(tmp_path / "data2", token=None, ready=False, shipped_bundles_dir=empty, max_batch=1)
    try:
        with Client(s.url, token="anything", timeout=60) as c:
            assert _expect(E.AdminDisabled, c.rollback).status == 403
        r = _cli("bundles", "--rollback", url=s.url, token="anything")
        assert r.returncode == 4 and "without S2DHAND_ADMIN_TOKEN" in r.stderr
    finally:
        s.stop()


class _Flaky(BaseHTTPRequestHandler):
    """Answers 503 + Retry-After `fails` times, then 200 /healthz."""

    def do_GET(self):  # noqa: N802 (http.server's name)
        srv = self.server
        srv.hits += 1
        if srv.hits <= srv.fails:
            body = json.dumps({"error": {"code": "overloaded", "message": "busy", "field": None}}).encode()
            self.send_response(503)
            self.send_header("Retry-After", "0")
        else:
            body = b'{"status": "ok"}'
            self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


@pytest.fixture
def flaky():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Flaky)
    srv.hits, srv.fails = 0, 2
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def test_503_with_retry_after_is_retried(flaky):
    url = f"http://127.0.0.1:{flaky.server_address[1]}"
    with Client(url, retries=3) as c:
        assert c.health().status == "ok" and flaky.hits == 3
    flaky.hits, flaky.fails = 0, 5
    with Client(url, retries=2) as c:
        exc = _expect(E.Overloaded, c.health)
        assert exc.retry_after_s == 0 and flaky.hits == 3 and isinstance(exc, E.Unavailable)
    flaky.hits, flaky.fails = 0, 1

    async def run():
        async with AsyncClient(url, retries=1) as c:
            return await c.health()

    assert asyncio.run(run()).status == "ok" and flaky.hits == 2


def test_unreachable_service():
    url = _free_port_url()
    with Client(url, timeout=5, connect_timeout=2) as c, pytest.raises(E.Unreachable, match="not reachable"):
        c.health()
    import socket

    with socket.socket() as silent:  # listens, never answers: the read timeout ends the call
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        with Client(f"http://127.0.0.1:{silent.getsockname()[1]}", timeout=0.5, retries=0) as c:
            with pytest.raises(E.Unreachable, match="no answer within the timeout"):
                c.health()
    r = _cli("status", url=url, timeout=60)
    assert r.returncode == 3 and "not reachable" in r.stderr and "python -m service" in r.stderr


# --------------------------------------------------------------------------- the command line
def test_cli_pose_table_and_json(server):
    boxes = ["--box1", ",".join(map(str, BOX1)), "--box2", ",".join(map(str, BOX2)), "--hand", "left"]
    r = _cli("pose", str(LEFT), str(RIGHT), *boxes, url=server.url)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("bundle ") and len(lines) == 2 + 21 and lines[2].split()[1] == "wrist"
    j = _cli("pose", str(LEFT), str(RIGHT), *boxes, "--json", url=server.url)
    body = json.loads(j.stdout)
    assert j.returncode == 0 and len(body["fused"]["view1_mm"]) == 21 and body["hand"] == "left"
    x, y, z = (float(v) for v in lines[2 + 5].split()[2:5])  # index MCP, fused, view 1's frame
    assert [x, y, z] == pytest.approx(body["fused"]["view1_mm"][5], abs=0.051)


def test_cli_messages_and_exit_codes(server, tmp_path):
    r = _cli("pose", str(tmp_path / "missing.png"), str(RIGHT), url=server.url)
    assert r.returncode == 2 and "missing.png" in r.stderr
    r = _cli("pose", str(LEFT), str(RIGHT), "--box1", "1,2,3", url=server.url)
    assert r.returncode == 2 and "box" in r.stderr
    r = _cli("bundles", "--rollback", url=server.url, token=None)
    assert r.returncode == 4 and "--token or S2DHAND_ADMIN_TOKEN" in r.stderr
    r = _cli("bundles", "--rollback", url=server.url, token="wrong")
    assert r.returncode == 4 and "wrong" in r.stderr
    r = _cli("bundles", "--activate", "no-such", url=server.url)
    assert r.returncode == 1 and "bundle_not_found" in r.stderr
    r = _cli("status", url=server.url)
    assert r.returncode == 0 and "ready: bundle" in r.stdout
    r = _cli("bundles", url=server.url)
    assert r.returncode == 0 and r.stdout.startswith("* ")
    r = _cli("layout", "--json", url=server.url)
    assert r.returncode == 0 and set(json.loads(r.stdout)) == {"name", "intrinsics", "alarm"}


# --------------------------------------------------------------------------- adapt --wait
@pytest.fixture(scope="module")
def rig_pairs(tmp_path_factory) -> Path:
    from tests.support.jobs import render_pairs

    return render_pairs(tmp_path_factory.mktemp("rig2"), frames=6)[0]


def _adapt_cli(server, pairs: Path, layout: str) -> subprocess.Popen:
    from tests.support.jobs import TINY

    cmd = [sys.executable, "-m", "clients", "--url", server.url, "--token", ADMIN_TOKEN, "adapt", "--layout", layout,
           "--pairs", str(pairs), "--settings", json.dumps(TINY), "--wait", "--poll", "0.2", "--json"]
    return subprocess.Popen(cmd, cwd=ROOT, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_cli_adapt_wait_follows_the_job_until_it_is_cancelled(server, client, rig_pairs):
    proc = _adapt_cli(server, rig_pairs, "rig2-cancel")
    try:
        end = time.monotonic() + 120
        jobs = []
        while time.monotonic() < end and not jobs:
            jobs = [j for j in client.jobs(layout="rig2-cancel").jobs]
            time.sleep(0.2)
        assert jobs, "the CLI submitted no job"
        assert client.job(jobs[0].id).layout == "rig2-cancel"
        cancelled = client.cancel(jobs[0].id)
        assert cancelled.cancel_requested or cancelled.state == "cancelled"
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 6, err  # finished, but not done
    job = json.loads(out)
    assert job["id"] == jobs[0].id and job["state"] == "cancelled"
    assert "[" in err and "cancelled" in err  # the progress bar line, to its last state
    assert isinstance(client.job_logs(job["id"]), str)


@pytest.mark.slow
def test_cli_adapt_wait_to_a_new_active_bundle(server, client, rig_pairs):
    before = client.bundles().active
    proc = _adapt_cli(server, rig_pairs, "rig2")
    out, err = proc.communicate(timeout=1800)
    job = json.loads(out)
    assert proc.returncode == (0 if job["state"] == "done" else 6), err
    assert job["progress"]["step"] == job["progress"]["total"] and "#" in err
    if job["state"] == "done":  # the check accepted the tiny run's bundle: it is serving now
        assert job["activated"] and client.bundles().active == job["bundle"] != before
        client.rollback()


def test_cli_stream_two_videos(server, tmp_path):
    import cv2

    videos = []
    for name in ("BB_left_0.png", "BB_right_0.png"):
        frame = cv2.imread(str(STB / name))
        path = tmp_path / f"{name}.avi"
        out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (frame.shape[1], frame.shape[0]))
        for _ in range(3):
            out.write(frame)
        out.release()
        videos.append(path)
    r = _cli("stream", "--video1", str(videos[0]), "--video2", str(videos[1]), "--box1", ",".join(map(str, BOX1)),
             "--box2", ",".join(map(str, BOX2)), "--hand", "left", "--json", url=server.url)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    assert [x["frame"] for x in lines] == [1, 2, 3] and all(len(x["fused_view1_mm"]) == 21 for x in lines)
    assert [x["box_source"] for x in lines] == ["request", "stream", "stream"]
    assert "fps" in r.stderr and "latency" in r.stderr and "3 pairs" in r.stdout
    r = _cli("stream", "--video1", str(tmp_path / "none.avi"), "--video2", str(videos[1]), url=server.url)
    assert r.returncode == 2 and "none.avi" in r.stderr


def test_the_viewer_routes_serve_the_page_and_nothing_else(server):
    with httpx.Client(base_url=server.url, timeout=30) as h:
        page = h.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert '<script src="/static/viewer.js">' in page.text
        assert h.get("/static/viewer.js").headers["content-type"].startswith("text/javascript")
        assert h.get("/static/stb/boxes.json").json()["hand"] == "left"
        assert h.get("/static/stb/BB_left_0.png").content == LEFT.read_bytes()
        for path in ("/static/index.html", "/static/stb/camera_params.json", "/static/..%2Fapp.py",
                     "/static/stb/..%2F..%2FREADME.md"):
            r = h.get(path)
            assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", path
        assert "/" not in h.get("/openapi.json").json()["paths"]  # a page, not the API


@pytest.mark.skipif(__import__("shutil").which("node") is None, reason="needs node for a syntax check of viewer.js")
def test_viewer_js_parses():
    r = subprocess.run(["node", "--check", str(ROOT / "service" / "static" / "viewer.js")], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
