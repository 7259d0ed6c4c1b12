"""The SQLite job store: states, one live job per layout, events, recovery after a crash."""

import multiprocessing as mp
import socket
import sqlite3
import subprocess
import sys

import pytest

import jobstore as jobs
from jobstore import JobStore


def test_lifecycle_records_every_state_and_step(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("rig2", {"source": {"kind": "upload"}, "settings": {"epochs": 1}})
    assert job.state == jobs.QUEUED and job.live
    claimed = store.claim("w:1")
    assert claimed.id == job.id and claimed.state == jobs.RUNNING and claimed.attempts == 1
    assert store.claim("w:2") is None
    store.record_step(job.id, 1, 5, {"loss": 0.5})
    for state in (jobs.EXPORTING, jobs.CHECKING, jobs.DONE):
        store.transition(job.id, state)
    done = store.get(job.id)
    assert done.state == jobs.DONE and done.progress == {"step": 1, "total": 5, "losses": {"loss": 0.5}}
    kinds = [(e["kind"], e["data"].get("state")) for e in store.events(job.id)]
    assert kinds == [("state", "queued"), ("state", "running"), ("step", None), ("state", "exporting"),
                     ("state", "checking"), ("state", "done")]
    with pytest.raises(jobs.TransitionError):
        store.transition(job.id, jobs.RUNNING)


def test_one_live_job_per_layout(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    first = store.create("rig2", {})
    with pytest.raises(jobs.LayoutBusy) as err:
        store.create("rig2", {})
    assert err.value.code == "layout_busy" and err.value.job_id == first.id
    store.create("rig3", {})  # another layout is free
    store.request_cancel(first.id)
    assert store.get(first.id).state == jobs.CANCELLED
    store.create("rig2", {})  # free again once the first ended
    # The index holds even against a writer that skips the check.
    with pytest.raises(sqlite3.IntegrityError):
        with sqlite3.connect(tmp_path / "jobs.sqlite") as db:
            db.execute("INSERT INTO jobs (id, layout, state, created, updated, spec, progress, result) "
                       "VALUES ('x', 'rig2', 'queued', '', '', '{}', '{}', '{}')")


def _claim_one(path, out):
    job = JobStore(path).claim()
    out.put(job.id if job else None)


def test_claim_is_atomic_between_processes(tmp_path):
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    ids = {store.create(f"l{i}", {}).id for i in range(3)}
    q = mp.get_context("spawn").Queue()
    procs = [mp.get_context("spawn").Process(target=_claim_one, args=(path, q)) for _ in range(5)]
    for p in procs:
        p.start()
    got = [q.get(timeout=60) for _ in procs]
    for p in procs:
        p.join()
    claimed = [g for g in got if g]
    assert sorted(claimed) == sorted(ids)  # each job once, the other two workers got nothing


def test_recover_marks_a_dead_workers_job_interrupted_then_requeues(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("rig2", {})
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    store.claim(f"{socket.gethostname()}:{int(dead.stdout)}")
    alive = store.create("rig3", {})
    store.claim(jobs.worker_name())  # this process: alive, left alone
    assert store.recover(resume=False) == [job.id]
    assert store.get(job.id).state == jobs.FAILED and store.get(alive.id).state == jobs.RUNNING
    states = [e["data"]["state"] for e in store.events(job.id, kinds=("state",))]
    assert states == ["queued", "running", "interrupted", "failed"]

    again = store.create("rig2", {})
    store.claim(f"otherhost:{1}")  # another host: judged by heartbeat only
    assert store.recover(stale_after_s=3600) == []
    assert store.recover(stale_after_s=0) == [again.id]
    assert store.get(again.id).state == jobs.QUEUED and store.get(again.id).worker is None


def test_cancel_of_a_running_job_sets_the_flag_and_terminal_jobs_refuse(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("rig2", {})
    store.claim()
    assert store.request_cancel(job.id).cancel_requested
    assert store.get(job.id).state == jobs.RUNNING  # the runner/worker ends it
    store.transition(job.id, jobs.CANCELLED)
    with pytest.raises(jobs.TransitionError):
        store.request_cancel(job.id)
    with pytest.raises(jobs.JobNotFound):
        store.get("nope")


def test_records_survive_reopening_and_schema_is_checked(tmp_path):
    path = tmp_path / "jobs.sqlite"
    job = JobStore(path).create("rig2", {"settings": {"epochs": 2}})
    store = JobStore(path)
    assert store.get(job.id).spec == {"settings": {"epochs": 2}} and store.schema_version() == jobs.SCHEMA_VERSION
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        db.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    with pytest.raises(jobs.SchemaError, match="schema 99"):
        JobStore(path)
