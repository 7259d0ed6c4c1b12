"""Runners: how the service gets a queued job worked on, without importing torch itself.

One small interface (submit, status, cancel, logs), three modes:

- ``local`` (default): the worker (`python -m adapter worker --job ID`) as a subprocess of
  the same Python environment, in its own process group; a watcher thread notices its exit
  and, if the job was left mid-way (kill -9, a crash), marks it ``interrupted`` (or
  ``cancelled`` when a cancel was asked for).
- ``queue``: the service only enqueues; separate long-lived workers sharing the data folder
  (`python -m adapter worker --db ...`) claim jobs and watch the store's cancel flag.
- ``ray``: the same worker entrypoint submitted with Ray's job submission client to a cluster
  address; the nodes share the data folder (and the code, at ``repo_root``).

Cancel is SIGTERM (adapt saves its state after the current step), then SIGKILL once
``deadline_s`` has passed: a training step can take minutes on a slow CPU.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import jobstore as J
from jobstore import Job, JobStore

REPO_ROOT = Path(__file__).resolve().parent.parent


class Runner(Protocol):
    """What the service needs of a runner."""

    mode: str

    def submit(self, job: Job) -> str:
        """Start (or enqueue) a queued job; returns the runner's reference for it."""

    def status(self, job: Job) -> str:
        """The runner's view: "running", "exited", "queued" or "unknown"."""

    def cancel(self, job: Job, deadline_s: float | None = None) -> None:
        """Stop the job's worker (SIGTERM, then SIGKILL after the deadline); the store's
        cancel flag must already be set (JobStore.request_cancel)."""

    def logs(self, job: Job, tail: int = 200) -> str:
        """The worker's output, last `tail` lines."""

    def close(self) -> None:
        """Stop watching (workers of the local runner are left to finish)."""


def worker_command(db: Path, job_id: str | None, python: str = sys.executable) -> list[str]:
    """The worker entrypoint for one job (or the queue when job_id is None)."""
    cmd = [python, "-m", "adapter", "worker", "--db", str(db)]
    return cmd + (["--job", job_id] if job_id else [])


def settle_after_exit(store: JobStore, job_id: str, how: str) -> None:
    """A worker is gone: a job it left working becomes ``cancelled`` (a cancel was asked for)
    or ``interrupted`` (resumable). A job that already ended is left alone."""
    job = store.get(job_id)
    if job.state in J.WORKING:
        if job.cancel_requested:
            store.transition(job_id, J.CANCELLED, error=f"cancelled ({how})", expect=job.state)
        else:
            store.transition(job_id, J.INTERRUPTED, error=f"worker ended mid-job ({how}); resumable",
                             expect=job.state)
    elif job.state == J.QUEUED and job.cancel_requested:
        store.transition(job_id, J.CANCELLED, expect=J.QUEUED)


def _log_path(job: Job) -> Path:
    return Path(job.spec["work_dir"]) / "worker.log"


def _tail(path: Path, tail: int) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-tail:])


@dataclass
class LocalRunner:
    """Workers as subprocesses of this environment (``python -m adapter worker --job ID``)."""

    store: JobStore
    deadline_s: float = 10.0
    python: str = sys.executable
    env: dict[str, str] = field(default_factory=dict)
    mode: str = "local"

    def __post_init__(self) -> None:
        self._procs: dict[str, subprocess.Popen] = {}
        self._lock = threading.Lock()

    def submit(self, job: Job) -> str:
        log = _log_path(job)
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, **self.env}
        # The worker imports this checkout's adapter, whatever the service's cwd.
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
        with open(log, "ab") as out:
            proc = subprocess.Popen(worker_command(self.store.path, job.id, self.python), stdout=out,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO_ROOT, env=env,
                                    start_new_session=True)  # its own group: signals reach the whole worker
        with self._lock:
            self._procs[job.id] = proc
        ref = f"pid:{proc.pid}"
        self.store.set_runner_ref(job.id, ref)
        threading.Thread(target=self._watch, args=(job.id, proc), daemon=True, name=f"job-{job.id}").start()
        return ref

    def _watch(self, job_id: str, proc: subprocess.Popen) -> None:
        rc = proc.wait()
        with self._lock:
            self._procs.pop(job_id, None)
        how = f"exit {rc}" if rc >= 0 else f"signal {signal.Signals(-rc).name}"
        try:
            settle_after_exit(self.store, job_id, how)
        except J.JobError:  # another process settled it meanwhile
            pass

    def status(self, job: Job) -> str:
        with self._lock:
            proc = self._procs.get(job.id)
        if proc is None:
            return "exited" if job.runner_ref else "unknown"
        return "running" if proc.poll() is None else "exited"

    def cancel(self, job: Job, deadline_s: float | None = None) -> None:
        with self._lock:
            proc = self._procs.get(job.id)
        if proc is None:
            settle_after_exit(self.store, job.id, "no worker")
            return
        _terminate(proc, self.deadline_s if deadline_s is None else deadline_s)

    def logs(self, job: Job, tail: int = 200) -> str:
        return _tail(_log_path(job), tail)

    def close(self) -> None:
        pass


def _terminate(proc: subprocess.Popen, deadline_s: float) -> None:
    """SIGTERM the worker's process group, SIGKILL it if it is still there after deadline_s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=deadline_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


@dataclass
class QueueRunner:
    """Only enqueue: long-lived workers elsewhere claim jobs and obey the store's cancel flag."""

    store: JobStore
    deadline_s: float = 10.0
    mode: str = "queue"

    def submit(self, job: Job) -> str:
        return "queue"

    def status(self, job: Job) -> str:
        return "queued" if job.state == J.QUEUED else ("running" if job.state in J.WORKING else "exited")

    def cancel(self, job: Job, deadline_s: float | None = None) -> None:
        # The flag is set; the worker's cancel watch turns it into SIGTERM to itself. A worker
        # that stops answering (no heartbeat) is settled by JobStore.recover.
        pass

    def logs(self, job: Job, tail: int = 200) -> str:
        return _tail(_log_path(job), tail)

    def close(self) -> None:
        pass


@dataclass
class RayRunner:
    """The worker entrypoint as a Ray job (``ray.job_submission.JobSubmissionClient``)."""

    store: JobStore
    address: str
    deadline_s: float = 10.0
    repo_root: Path = REPO_ROOT
    python: str = sys.executable
    poll_s: float = 1.0
    mode: str = "ray"

    def __post_init__(self) -> None:
        from ray.job_submission import JobSubmissionClient  # the `ray` extra; only this mode needs it

        self._client = JobSubmissionClient(self.address)
        self._stop = threading.Event()
        self._watched: dict[str, str] = {}
        self._lock = threading.Lock()
        threading.Thread(target=self._watch, daemon=True, name="ray-jobs").start()

    def submit(self, job: Job) -> str:
        cmd = " ".join(shlex.quote(c) for c in worker_command(self.store.path, job.id, self.python))
        # Nodes share the code and the data folder: run from the checkout, its adapter on the path.
        entry = f"cd {shlex.quote(str(self.repo_root))} && PYTHONPATH={shlex.quote(str(self.repo_root))} {cmd}"
        sid = self._client.submit_job(entrypoint=entry,
                                      submission_id=f"s2dhand-{job.id}-{job.attempts + 1}-{int(time.time())}",
                                      metadata={"job": job.id, "layout": job.layout})
        with self._lock:
            self._watched[job.id] = sid
        self.store.set_runner_ref(job.id, f"ray:{sid}")
        return sid

    def _sid(self, job: Job) -> str | None:
        with self._lock:
            sid = self._watched.get(job.id)
        if sid is None and job.runner_ref and job.runner_ref.startswith("ray:"):
            sid = job.runner_ref[4:]
        return sid

    def _watch(self) -> None:
        while not self._stop.wait(self.poll_s):
            with self._lock:
                items = list(self._watched.items())
            for job_id, sid in items:
                try:
                    status = str(self._client.get_job_status(sid)).rsplit(".", 1)[-1]
                except Exception:  # the head briefly unreachable: ask again later
                    continue
                if status in ("SUCCEEDED", "FAILED", "STOPPED"):
                    with self._lock:
                        self._watched.pop(job_id, None)
                    try:
                        settle_after_exit(self.store, job_id, f"ray {status.lower()}")
                    except J.JobError:
                        pass

    def status(self, job: Job) -> str:
        sid = self._sid(job)
        if sid is None:
            return "unknown"
        status = str(self._client.get_job_status(sid)).rsplit(".", 1)[-1]
        return {"PENDING": "queued", "RUNNING": "running"}.get(status, "exited")

    def cancel(self, job: Job, deadline_s: float | None = None) -> None:
        sid = self._sid(job)
        if sid is None:
            settle_after_exit(self.store, job.id, "no ray job")
            return
        # Ray's stop sends SIGTERM, then SIGKILL after its own grace period; wait for our deadline.
        self._client.stop_job(sid)
        end = time.monotonic() + (self.deadline_s if deadline_s is None else deadline_s) + 5.0
        while time.monotonic() < end:
            if str(self._client.get_job_status(sid)).rsplit(".", 1)[-1] in ("SUCCEEDED", "FAILED", "STOPPED"):
                break
            time.sleep(0.2)
        settle_after_exit(self.store, job.id, "ray stop")

    def logs(self, job: Job, tail: int = 200) -> str:
        sid = self._sid(job)
        if sid is None:
            return ""
        return "\n".join(self._client.get_job_logs(sid).splitlines()[-tail:])

    def close(self) -> None:
        self._stop.set()


def make_runner(mode: str, store: JobStore, ray_address: str | None = None, deadline_s: float = 10.0) -> Runner:
    """The runner of a mode ("local", "queue", "ray"); ValueError for another."""
    if mode == "local":
        return LocalRunner(store, deadline_s)
    if mode == "queue":
        return QueueRunner(store, deadline_s)
    if mode == "ray":
        if not ray_address:
            raise ValueError("runner 'ray' needs a cluster address (S2DHAND_RAY_ADDRESS, e.g. http://127.0.0.1:8265)")
        return RayRunner(store, ray_address, deadline_s)
    raise ValueError(f"unknown runner {mode!r}; choose local, queue or ray")
