"""A job the service accepts is a job that can run, and waiting on it ends once its outcome
is known (issue 27, item 6). Quick: the intake's count of the pairs a job adapts on is the
worker's split; a job's own batch_size larger than those pairs is refused at intake naming
the settings key (422 invalid_settings, field settings.batch_size), nothing kept; the job's
activation states; Client.wait and AsyncClient.wait on a real service return after the
activation, not at `done`. Slow: a 33-pair job with no batch_size of its own (adapt's default
is 32; 27 pairs are adapted on) runs through the service, and `python -m clients adapt --wait`
ends with its outcome, "(active)" when the check accepted it."""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import subprocess
import sys
import time

import pytest

import jobstore as J
from clients import AsyncClient, Client
from jobstore import Job, JobStore
from tests.support.jobs import archive, render_pairs, shipped_bundle, stb_pairs, upload
from tests.support.server import ADMIN_TOKEN, ROOT, assert_error, start_server

# Tiny but without a batch_size: the worker fits adapt's default batch (32) to the pairs.
SMALL = {"epochs": 1, "precision": "fp32", "rgr_iters": 5}


def test_the_intakes_count_of_pairs_adapted_on_is_the_workers_split():
    from adapter.check import split_holdout

    for n in range(0, 90):
        for limit in (0, 1, 7, 40):
            adapt = split_holdout(n)[0]
            assert J.adaptation_pairs(n, {"limit": limit}) == len(adapt[:limit] if limit else adapt), (n, limit)


def test_a_batch_larger_than_the_pairs_is_refused_naming_the_settings_key():
    why = J.batch_refusal({"batch_size": 32}, J.adaptation_pairs(33, {}), 33)
    assert why.startswith("settings.batch_size 32 is more than the 27 pairs this job adapts on (33 usable")
    assert "--batch-size" not in why and "batch_size of 27 or less" in why
    assert "settings.limit 10" in J.batch_refusal({"batch_size": 16, "limit": 10}, 10, 33)
    assert J.batch_refusal({"batch_size": 27}, 27, 33) is None
    assert J.batch_refusal({}, 1, 2) is None  # no batch of its own: the worker fits one


def test_a_jobs_activation_is_pending_until_the_service_records_its_outcome():
    def job(state: str, activate: bool = True, **result) -> Job:
        return Job(id="j", layout="l", state=state, created="t", updated="t", spec={"activate": activate},
                   result=result)

    assert job(J.CHECKING).activation is None and job(J.REJECTED, bundle_id="b").activation is None
    assert job(J.DONE, activate=False, bundle_id="b").activation is None
    assert job(J.DONE, bundle_id="b").activation == "pending"
    assert job(J.DONE, bundle_id="b", activated=True).to_dict()["activation"] == "activated"
    failed = job(J.DONE, bundle_id="b", activated=False, activation_error="disk full").to_dict()
    assert failed["activation"] == "failed" and failed["activation_error"] == "disk full"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A service whose supervisor looks for done jobs every 3 s, so a job is done and not yet
    activated for a while (as on a busy device)."""
    s = start_server(tmp_path_factory.mktemp("runnable") / "data", max_batch=2, poll_s=3, cancel_deadline_s=5)
    yield s
    s.stop()


def test_intake_refuses_a_job_whose_own_batch_cannot_run(server, tmp_path):
    folder = stb_pairs(tmp_path / "pairs", n=33)
    with server.client() as c:
        r = upload(c, archive(folder), layout="rig33", settings={"batch_size": 32})
        assert_error(r, 422, "invalid_settings")
        err = r.json()["error"]
        assert err["field"] == "settings.batch_size" and "27 pairs" in err["message"], err
        assert c.get("/v1/adaptations", headers=server.admin()).json()["jobs"] == []
    assert not any((server.data_dir / "jobs").iterdir())


def _finish_as_a_worker(store: JobStore, job_id: str, bundle_id: str) -> None:
    """What the worker records for a job whose check accepted its bundle (the bundle here is
    the shipped one, already stored: the service's activation of it is immediate)."""
    store.claim(job_id=job_id)
    store.transition(job_id, J.EXPORTING)
    store.set_result(job_id, bundle_id=bundle_id)
    store.transition(job_id, J.CHECKING)
    store.set_result(job_id, check={"accepted": True})
    store.transition(job_id, J.DONE)


def test_wait_returns_after_the_activation_not_at_done(server, tmp_path):
    store = JobStore(server.data_dir / "jobs.sqlite")
    bundle = shipped_bundle()
    out = tmp_path / "out"
    shutil.copytree(bundle, out / bundle.name)
    for layout, wait in (("rig-sync", None), ("rig-async", "async")):
        job = store.create(layout, {"layout": layout, "source": {"kind": "dataset"}, "settings": {},
                                    "bundles_dir": str(out), "base_bundle_id": bundle.name, "activate": True})
        _finish_as_a_worker(store, job.id, bundle.name)
        seen = []
        if wait is None:
            with Client(server.url, token=ADMIN_TOKEN) as c:
                final = c.wait(job.id, timeout_s=60, poll_s=0.1,
                               on_progress=lambda j, seen=seen: seen.append(j.activation))
        else:
            async def follow(job=job, seen=seen):
                async with AsyncClient(server.url, token=ADMIN_TOKEN) as c:
                    return await c.wait(job.id, timeout_s=60, poll_s=0.1,
                                        on_progress=lambda j: seen.append(j.activation))
            final = asyncio.run(follow())
        assert final.state == "done" and final.activation == "activated" and final.activated, final
        assert final.settled and seen[-1] == "activated" and set(seen) <= {"pending", "activated"}, seen


def _cli(server, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "clients", "--url", server.url, "--token", ADMIN_TOKEN, *args]
    return subprocess.run(cmd, cwd=ROOT, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_a_33_pair_job_without_a_batch_of_its_own_runs(tmp_path, synthetic_bundles):
    folder, intr = render_pairs(tmp_path / "rig", frames=33)
    s = start_server(tmp_path / "data", max_batch=2, poll_s=3, shipped_bundles_dir=synthetic_bundles)
    try:
        with Client(s.url, token=ADMIN_TOKEN) as c:
            c.set_layout("headset2-top", intr)
            old = c.bundles().active
        t0 = time.monotonic()
        r = _cli(s, "adapt", "--layout", "headset2-top", "--pairs", str(folder), "--settings", json.dumps(SMALL),
                 "--wait", "--poll", "0.5")
        seconds = time.monotonic() - t0
        last = r.stdout.strip().splitlines()[-1]
        job_id = last.split()[1]
        with Client(s.url, token=ADMIN_TOKEN) as c:
            job = c.job(job_id)
            active = c.bundles().active
        assert job.state in ("done", "rejected"), (job.state, job.error, r.stderr[-2000:])  # it ran
        config = next(e["data"]["config"] for e in JobStore(s.data_dir / "jobs.sqlite").events(job_id, kinds=("log",))
                      if "config" in e["data"])
        assert config["batch_size"] == 27 and job.progress["total"] == 1, (config, job.progress)
        if job.state == "done":  # the check accepted it: --wait returned after it was activated
            assert r.returncode == 0 and re.fullmatch(rf"job {job_id} done: bundle {job.bundle} \(active\)", last), last
            assert job.activation == "activated" and active == job.bundle != old
        else:
            assert r.returncode == 6 and " rejected: bundle " in last and active == old, last
        print(f"33-pair job: {job.state} in {seconds:.0f} s")
    finally:
        s.stop()
