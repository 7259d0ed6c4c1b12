"""The worker and the local runner on real adaptations at a tiny size: a job runs to a
checked bundle, a kill -9 mid-job leaves it interrupted and a restart finishes it, a cancel
ends it within the deadline, too few pairs fail it with a code."""

import os
import shutil
import signal
import time

import pytest

import jobstore as J
from handpose.bundle import read_check, verify_bundle
from jobstore import JobStore
from service.runners import LocalRunner
from tests.support.jobs import job_spec, render_pairs, wait_for


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    return render_pairs(tmp_path_factory.mktemp("rig2"), frames=20)


@pytest.mark.slow
def test_kill9_mid_job_interrupts_and_a_restart_finishes(tmp_path, pairs):
    folder, intr = pairs
    store = JobStore(tmp_path / "jobs.sqlite")
    runner = LocalRunner(store, deadline_s=5.0)
    job = store.create("headset2-top", job_spec(tmp_path, folder, intrinsics=intr))
    runner.submit(job)
    wait_for(store, job.id, lambda j: j.progress.get("step", 0) >= 1)
    os.killpg(int(store.get(job.id).runner_ref.split(":")[1]), signal.SIGKILL)
    job = wait_for(store, job.id, lambda j: j.state == J.INTERRUPTED, timeout_s=30)
    assert "SIGKILL" in job.error and not (tmp_path / "bundles").exists()
    # "Restart": a new store object and runner over the same file, as after a service restart.
    store2 = JobStore(tmp_path / "jobs.sqlite")
    assert store2.recover() == [job.id] and store2.get(job.id).state == J.QUEUED
    LocalRunner(store2).submit(store2.get(job.id))
    job = wait_for(store2, job.id, lambda j: j.state in J.TERMINAL)
    assert job.state in (J.DONE, J.REJECTED), job.error
    assert job.attempts == 2 and job.progress["step"] == job.progress["total"] == 2
    bundle = tmp_path / "bundles" / job.result["bundle_id"]
    manifest = verify_bundle(bundle)
    assert manifest.layout == "headset2-top" and manifest.provenance["job"] == job.id
    check = read_check(bundle)
    assert check["accepted"] == (job.state == J.DONE) and check["new"]["epipolar_px"] is not None
    assert job.result["check"]["baseline"]["agreement_mm"] == check["baseline"]["agreement_mm"]
    states = [e["data"]["state"] for e in store2.events(job.id, kinds=("state",))]
    assert states[:4] == ["queued", "running", "interrupted", "queued"]
    assert states[-3:] == ["exporting", "checking", job.state]
    assert f"job {job.id}: {job.state}" in runner.logs(job)  # the worker's output is kept


@pytest.mark.slow
def test_cancel_stops_the_worker_within_the_deadline(tmp_path, pairs):
    folder, _ = pairs
    store = JobStore(tmp_path / "jobs.sqlite")
    runner = LocalRunner(store, deadline_s=2.0)
    job = store.create("headset2-top", job_spec(tmp_path, folder, settings={**job_spec(tmp_path, folder)["settings"],
                                                                            "epochs": 5}))
    runner.submit(job)
    wait_for(store, job.id, lambda j: j.state == J.RUNNING and j.progress.get("step", 0) >= 1)
    store.request_cancel(job.id)
    t0 = time.monotonic()
    runner.cancel(store.get(job.id))
    job = wait_for(store, job.id, lambda j: j.state in J.TERMINAL, timeout_s=30)
    assert job.state == J.CANCELLED and time.monotonic() - t0 < 2.0 + 15.0
    assert not (tmp_path / "bundles").exists()


def test_too_few_pairs_fails_with_a_code(tmp_path, pairs):
    folder, _ = pairs
    few = tmp_path / "few"
    for v in ("view1", "view2"):
        (few / v).mkdir(parents=True)
        for p in sorted((folder / v).iterdir())[:5]:
            shutil.copy(p, few / v / p.name)
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("headset2-top", job_spec(tmp_path, few))
    from adapter.worker import run_job

    assert run_job(store, store.claim(job_id=job.id)) == J.FAILED
    job = store.get(job.id)
    assert job.error.startswith("too_few_pairs:") and "5 usable pairs" in job.error


@pytest.mark.slow
def test_queue_mode_a_separate_worker_claims_runs_and_obeys_a_cancel(tmp_path, pairs):
    import subprocess

    from service.runners import REPO_ROOT, QueueRunner, worker_command

    folder, _ = pairs
    store = JobStore(tmp_path / "jobs.sqlite")
    runner = QueueRunner(store)
    job = store.create("headset2-top", job_spec(tmp_path, folder))
    assert runner.submit(job) == "queue" and store.get(job.id).state == J.QUEUED  # only enqueued
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    done = subprocess.run(worker_command(store.path, None) + ["--once"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert store.get(job.id).state in (J.DONE, J.REJECTED)
    # A cancel reaches a long-lived worker through the store alone (no signal from the service).
    other = store.create("headset2-b", job_spec(tmp_path, folder, layout="headset2-b", job_dir="k",
                                                settings={**job_spec(tmp_path, folder)["settings"], "epochs": 5}))
    worker = subprocess.Popen(worker_command(store.path, None), cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(store, other.id, lambda j: j.progress.get("step", 0) >= 1)
        store.request_cancel(other.id)
        assert wait_for(store, other.id, lambda j: j.state in J.TERMINAL, timeout_s=600).state == J.CANCELLED
    finally:
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()
