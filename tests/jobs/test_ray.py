"""The ray runner against a real local Ray head (started on 127.0.0.1 and stopped by the
test): the worker entrypoint is submitted as a Ray job and runs a tiny adaptation to a
checked bundle; a second job is cancelled through Ray's stop."""

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import jobstore as J
from jobstore import JobStore
from tests.support.jobs import job_spec, render_pairs, wait_for

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e .[ray])")
pytestmark = pytest.mark.slow


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """A Ray head on loopback with token authentication, in its own process group."""
    tmp = tmp_path_factory.mktemp("ray")
    gcs, dash, client, agent = _free_ports(4)
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    ray_bin = str(Path(sys.executable).with_name("ray"))
    proc = subprocess.Popen([ray_bin, "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={gcs}",
                             "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
                             f"--ray-client-server-port={client}", f"--dashboard-agent-listen-port={agent}",
                             "--num-cpus=2", "--include-dashboard=true", "--disable-usage-stats",
                             f"--temp-dir={tmp}"], env=env, stdout=open(tmp / "head.log", "wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    address = f"http://127.0.0.1:{dash}"
    from ray.job_submission import JobSubmissionClient

    old = {k: os.environ.get(k) for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")}
    os.environ.update({k: env[k] for k in old})
    try:
        end = time.monotonic() + 180
        while True:
            try:
                JobSubmissionClient(address).list_jobs()
                break
            except Exception as err:
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError("the Ray head did not come up: "
                                       f"{(tmp / 'head.log').read_text()[-2000:]}") from err
                time.sleep(2)
        yield address
    finally:
        for sig, wait in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
            try:
                os.killpg(proc.pid, sig)
                proc.wait(timeout=wait)
                break
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    return render_pairs(tmp_path_factory.mktemp("rig2"), frames=20)


def test_ray_runner_runs_a_job_to_a_checked_bundle_and_cancels_another(tmp_path, ray_head, pairs):
    from service.runners import RayRunner

    folder, intr = pairs
    store = JobStore(tmp_path / "jobs.sqlite")
    runner = RayRunner(store, ray_head, deadline_s=3.0)
    try:
        job = store.create("headset2-top", job_spec(tmp_path, folder, intrinsics=intr))
        sid = runner.submit(job)
        assert store.get(job.id).runner_ref == f"ray:{sid}"
        job = wait_for(store, job.id, lambda j: j.state in J.TERMINAL)
        assert job.state in (J.DONE, J.REJECTED), job.error
        assert (tmp_path / "bundles" / job.result["bundle_id"] / "check.json").is_file()
        assert f"job {job.id}: {job.state}" in runner.logs(job)

        other = store.create("headset2-b", job_spec(tmp_path, folder, layout="headset2-b", job_dir="k",
                                                    settings={**job_spec(tmp_path, folder)["settings"], "epochs": 5}))
        runner.submit(other)
        wait_for(store, other.id, lambda j: j.progress.get("step", 0) >= 1)
        store.request_cancel(other.id)
        runner.cancel(store.get(other.id))
        other = wait_for(store, other.id, lambda j: j.state in J.TERMINAL, timeout_s=60)
        assert other.state == J.CANCELLED and not (tmp_path / "bundles" / "headset2-b").exists()
    finally:
        runner.close()


def test_http_job_with_the_ray_runner_is_checked_activated_and_rolled_back(tmp_path, ray_head, pairs,
                                                                           synthetic_bundles):
    """The end-to-end story over HTTP with S2DHAND_RUNNER=ray: the job runs as a Ray job."""
    from tests.support.jobs import start_layout_job, wait_until_settled
    from tests.support.server import ADMIN_TOKEN, start_server, stb_request

    folder, intr = pairs
    server = start_server(tmp_path / "data", max_batch=2, min_pairs=8, runner="ray", ray_address=ray_head,
                          shipped_bundles_dir=synthetic_bundles)
    h = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    files, form = stb_request()
    try:
        with server.client() as c:
            old = c.get("/v1/bundles").json()["active"]
            job = wait_until_settled(c, start_layout_job(c, folder, intr))
            assert job["state"] == "done", job
            assert c.get("/v1/bundles").json()["active"] == job["bundle"]
            assert c.post("/v1/pose", files=files, data=form).json()["bundle_id"] == job["bundle"]
            assert "job " in c.get(f"/v1/adaptations/{job['id']}/logs", headers=h).text
            assert c.post("/v1/bundles/rollback", headers=h).json()["active"] == old
            assert c.post("/v1/pose", files=files, data=form).json()["bundle_id"] == old
    finally:
        server.stop()
