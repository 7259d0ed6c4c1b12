"""/v1/adaptations and /v1/layout over HTTP against a real `python -m service` (local runner:
real worker subprocesses). Quick: every refusal's status and code, a second job for a busy
layout, a cancel within the deadline, the layout registration and alarm status. Slow: the
whole story: upload pairs of a second rig, kill -9 the worker mid-job (the old bundle keeps
serving), restart the service (records kept, the job resumes and finishes), the checked
bundle is activated, /v1/pose answers with it, rollback returns to the old one."""

import io
import signal
import sqlite3
import tarfile
import time
import zipfile
from pathlib import Path

import pytest

import jobstore as J
from tests.support.jobs import TINY, archive, render_pairs, start_layout_job, upload, wait_for_job, wait_until_settled
from tests.support.server import ADMIN_TOKEN, assert_error, start_server, stb_request

MIN_PAIRS = 8
MAX_PAIRS_BYTES = 3_000_000


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    return render_pairs(tmp_path_factory.mktemp("rig2"), frames=20)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("jobs") / "data", max_batch=2, min_pairs=MIN_PAIRS,
                     max_pairs_bytes=MAX_PAIRS_BYTES, cancel_deadline_s=2, keep_recent=30)
    yield s
    s.stop()


@pytest.fixture
def client(server):
    with server.client() as c:
        yield c


def _tar(entries: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        for info, data in entries:
            t.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def test_bad_archives_are_refused_with_codes_and_nothing_is_kept(client, server, pairs):
    folder, _ = pairs
    good = archive(folder)
    assert_error(upload(client, good[: len(good) // 2]), 400, "archive_invalid")  # truncated
    assert_error(upload(client, b"this is not an archive at all"), 400, "archive_invalid")
    evil = tarfile.TarInfo("../escape.png")
    evil.size = 3
    assert_error(upload(client, _tar([(evil, b"abc")])), 400, "archive_unsafe")
    link = tarfile.TarInfo("pairs/view1/a.png")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    assert_error(upload(client, _tar([(link, None)])), 400, "archive_unsafe")
    big = tarfile.TarInfo("pairs/view1/big.png")
    big.size = MAX_PAIRS_BYTES + 1
    assert_error(upload(client, _tar([(big, bytes(big.size))])), 413, "archive_too_large")
    # Too few usable pairs: 5 good, one undecodable and one unpaired file are skipped and counted.
    few = io.BytesIO()
    with zipfile.ZipFile(few, "w") as z:
        for p in sorted((folder / "view1").iterdir())[:5]:
            z.write(p, f"view1/{p.name}")
            z.write(folder / "view2" / p.name, f"view2/{p.name}")
        z.writestr("view1/bad.png", b"not a png")
        z.writestr("view2/bad.png", b"not a png")
        z.writestr("view1/alone.png", (folder / "view1" / p.name).read_bytes())
    r = upload(client, few.getvalue(), name="few.zip")
    assert_error(r, 422, "too_few_pairs")
    assert "5 usable pairs (1 unpaired and 1 undecodable" in r.json()["error"]["message"]
    assert_error(upload(client, archive(folder), settings={"epochs": 0}), 422, "invalid_settings")
    assert_error(upload(client, archive(folder), settings={"nope": 1}), 422, "invalid_settings")
    assert_error(upload(client, archive(folder), layout="../x"), 422, "invalid_layout")
    assert_error(upload(client, good, token=None), 401, "unauthorized")
    assert_error(upload(client, good, token="wrong"), 403, "forbidden")
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    assert_error(client.post("/v1/adaptations", headers=h,
                             json={"layout": "x", "source": "dataset", "name": "../../etc"}),
                 400, "path_outside_data")
    assert_error(client.post("/v1/adaptations", headers=h, json={"layout": "x", "source": "dataset", "name": "none"}),
                 404, "dataset_not_found")
    assert_error(client.get("/v1/adaptations/nope", headers=h), 404, "job_not_found")
    assert client.get("/v1/adaptations", headers=h).json()["jobs"] == []
    assert not any((server.data_dir / "jobs").iterdir()) if (server.data_dir / "jobs").exists() else True


def test_a_second_job_for_a_layout_is_refused_and_a_cancel_ends_the_first(client, server, pairs):
    folder, _ = pairs
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = upload(client, archive(folder, fmt="zip"), layout="rig-busy", settings={**TINY, "epochs": 50})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] == "queued" and job["source"]["pairs"] == 20
    assert_error(upload(client, archive(folder, fmt="tar"), layout="rig-busy"), 409, "layout_busy")
    deadline = time.monotonic() + 600
    while client.get(f"/v1/adaptations/{job['id']}", headers=h).json()["state"] == "queued":
        assert time.monotonic() < deadline
        time.sleep(0.5)
    t0 = time.monotonic()
    assert client.delete(f"/v1/adaptations/{job['id']}", headers=h).status_code == 202
    while (state := client.get(f"/v1/adaptations/{job['id']}", headers=h).json()["state"]) not in J.TERMINAL:
        assert time.monotonic() - t0 < 2 + 20, state  # SIGTERM, SIGKILL after 2 s, then settled
        time.sleep(0.2)
    assert state == "cancelled"
    assert_error(client.delete(f"/v1/adaptations/{job['id']}", headers=h), 409, "job_state_conflict")
    assert client.get("/v1/bundles").json()["active"] == client.get("/v1/bundles").json()["bundles"][0]["bundle_id"]


def test_layout_registration_and_alarm_status(client, pairs):
    _, intr = pairs
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    assert_error(client.put("/v1/layout", json={"name": "rig2"}), 401, "unauthorized")
    assert_error(client.put("/v1/layout", headers=h, json={"name": "rig2", "intrinsics": {"K1": [[1, 2]]}}),
                 422, "invalid_intrinsics")
    r = client.put("/v1/layout", headers=h, json={"name": "rig2", "intrinsics": intr})
    assert r.status_code == 200 and r.json()["intrinsics"]["K1"] == intr["K1"]
    files, data = stb_request()
    for _ in range(3):
        assert client.post("/v1/pose", files=files, data=data).status_code == 200
    deadline = time.monotonic() + 30
    while (s := client.get("/v1/layout").json())["alarm"]["requests"] < 3:
        assert time.monotonic() < deadline, s
        time.sleep(0.1)
    assert s["name"] == "rig2" and s["alarm"]["changed"] is False and s["alarm"]["intrinsics"] is True
    assert "s2dhand_layout_changed 0.0" in client.get("/metrics").text


def _worker_pid(data_dir: Path, job_id: str) -> int:
    with sqlite3.connect(data_dir / "jobs.sqlite") as db:
        ref = db.execute("SELECT runner_ref FROM jobs WHERE id=?", (job_id,)).fetchone()[0]
    return int(ref.split(":")[1])



@pytest.mark.slow
def test_end_to_end_upload_kill_restart_activate_pose_rollback(tmp_path, pairs, synthetic_bundles):
    import os

    folder, intr = pairs
    data = tmp_path / "data"
    server = start_server(data, max_batch=2, min_pairs=MIN_PAIRS, cancel_deadline_s=2,
                          shipped_bundles_dir=synthetic_bundles)
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    files, form = stb_request()
    try:
        with server.client() as c:
            old = c.get("/v1/bundles").json()["active"]
            job_id = start_layout_job(c, folder, intr)
            wait_for_job(c, job_id, lambda j: j["progress"].get("step", 0) >= 1)
            os.killpg(_worker_pid(data, job_id), signal.SIGKILL)
            job = wait_for_job(c, job_id, lambda j: j["state"] == "interrupted", timeout_s=30)
            assert c.post("/v1/pose", files=files, data=form).json()["bundle_id"] == old  # still serving
    finally:
        server.stop()
    server = start_server(data, max_batch=2, min_pairs=MIN_PAIRS, cancel_deadline_s=2,
                          shipped_bundles_dir=synthetic_bundles)
    try:
        with server.client() as c:
            job = wait_until_settled(c, job_id)
            # the check accepted it (tiny run: see bench_check for the figures)
            assert job["state"] == "done", (job.get("check") or {}).get("reasons", job)
            assert job["attempts"] == 2 and job["progress"]["step"] == job["progress"]["total"]
            new = job["bundle"]
            assert job["check"]["accepted"] and job["check"]["new"]["epipolar_px"] is not None
            assert c.get("/v1/bundles").json()["active"] == new
            assert c.get(f"/v1/bundles/{new}").json()["check"]["job"] == job_id
            assert c.post("/v1/pose", files=files, data=form).json()["bundle_id"] == new
            events = c.get(f"/v1/adaptations/{job_id}/events", headers=h).json()["events"]
            states = [e["data"]["state"] for e in events if e["kind"] == "state"]
            assert states == ["queued", "running", "interrupted", "queued", "running", "exporting", "checking", "done"]
            assert c.post("/v1/bundles/rollback", headers=h).json()["active"] == old
            assert c.post("/v1/pose", files=files, data=form).json()["bundle_id"] == old
            assert len(c.get("/v1/adaptations", headers=h).json()["jobs"]) == 1
    finally:
        server.stop()
