"""The job store: a SQLite database (standard-library sqlite3, WAL) with one row per job and an
append-only event log. Every call opens its own short connection, so the service and any
number of workers (other processes, other hosts sharing the data folder) use one file.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from handpose.clock import utc_now
from jobstore.errors import JobNotFound, LayoutBusy, SchemaError, TransitionError
from jobstore.job import CANCELLED, FAILED, INTERRUPTED, LIVE, NEXT, QUEUED, RUNNING, TERMINAL, WORKING, Job

SCHEMA_VERSION = 1

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    layout TEXT NOT NULL,
    state TEXT NOT NULL,
    created TEXT NOT NULL,
    updated TEXT NOT NULL,
    spec TEXT NOT NULL,            -- JSON: source, settings, paths, base bundle (fixed at creation)
    progress TEXT NOT NULL,        -- JSON: step, total, latest losses
    result TEXT NOT NULL,          -- JSON: bundle_id, bundle_dir, check figures, activated
    error TEXT,
    worker TEXT,                   -- host:pid of the worker holding it
    heartbeat REAL,                -- unix time of the worker's last sign of life
    attempts INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    runner_ref TEXT                -- the runner's handle (pid, Ray submission id)
);
CREATE UNIQUE INDEX IF NOT EXISTS one_live_job_per_layout ON jobs(layout)
    WHERE state IN ({", ".join(repr(s) for s in LIVE)});
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(id),
    time TEXT NOT NULL,
    kind TEXT NOT NULL,            -- "state", "step", "log", "cancel", ...
    data TEXT NOT NULL             -- JSON
);
CREATE INDEX IF NOT EXISTS events_by_job ON events(job_id, seq);
"""


def worker_name() -> str:
    """This process as a worker: host:pid."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _row_to_job(row: sqlite3.Row) -> Job:
    return Job(id=row["id"], layout=row["layout"], state=row["state"], created=row["created"],
               updated=row["updated"], spec=json.loads(row["spec"]), progress=json.loads(row["progress"]),
               result=json.loads(row["result"]), error=row["error"], worker=row["worker"],
               heartbeat=row["heartbeat"], attempts=row["attempts"],
               cancel_requested=bool(row["cancel_requested"]), runner_ref=row["runner_ref"])


class JobStore:
    """The jobs database at ``path`` (created with its schema on first use).

    Every call opens its own short connection, so one store object is safe to share between
    threads and any number of processes may use the same file; writes that read-then-write
    (create, claim, transition) run inside ``BEGIN IMMEDIATE`` so they are atomic."""

    def __init__(self, path: str | Path, timeout_s: float = 30.0):
        self.path = Path(path)
        self.timeout_s = timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)
            row = db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row[0]) != SCHEMA_VERSION:
                raise SchemaError(f"{self.path}: job store schema {row[0]}, this code reads {SCHEMA_VERSION}; "
                                  "use a matching release or move the file aside")

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        db.row_factory = sqlite3.Row
        try:
            yield db
        finally:
            db.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    @staticmethod
    def _event(db: sqlite3.Connection, job_id: str, kind: str, data: dict) -> None:
        db.execute("INSERT INTO events (job_id, time, kind, data) VALUES (?, ?, ?, ?)",
                   (job_id, utc_now(), kind, json.dumps(data)))

    def schema_version(self) -> int:
        with self._connect() as db:
            return int(db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0])

    # --- the service's side -------------------------------------------------------------
    def create(self, layout: str, spec: dict[str, Any], job_id: str | None = None) -> Job:
        """A new queued job for ``layout``; LayoutBusy when the layout has a live job."""
        job_id = job_id or uuid.uuid4().hex[:12]
        t = utc_now()
        with self._write() as db:
            busy = db.execute(f"SELECT id FROM jobs WHERE layout=? AND state IN ({','.join('?' * len(LIVE))})",
                              (layout, *LIVE)).fetchone()
            if busy is not None:
                raise LayoutBusy(layout, busy["id"])
            db.execute("INSERT INTO jobs (id, layout, state, created, updated, spec, progress, result) "
                       "VALUES (?, ?, ?, ?, ?, ?, '{}', '{}')", (job_id, layout, QUEUED, t, t, json.dumps(spec)))
            self._event(db, job_id, "state", {"state": QUEUED})
        return self.get(job_id)

    def get(self, job_id: str) -> Job:
        with self._connect() as db:
            row = db.execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no adaptation job {job_id!r}")
        return _row_to_job(row)

    def list(self, limit: int = 100, layout: str | None = None) -> list[Job]:
        """Newest first."""
        q, args = "SELECT * FROM jobs", []
        if layout is not None:
            q, args = q + " WHERE layout=?", [layout]
        with self._connect() as db:
            rows = db.execute(q + " ORDER BY created DESC, rowid DESC LIMIT ?", (*args, limit)).fetchall()
        return [_row_to_job(r) for r in rows]

    def events(self, job_id: str, after: int = 0, kinds: tuple[str, ...] | None = None) -> list[dict]:
        """The job's event log in order: dicts of seq, time, kind, data."""
        q, args = "SELECT * FROM events WHERE job_id=? AND seq>?", [job_id, after]
        if kinds:
            q += f" AND kind IN ({','.join('?' * len(kinds))})"
            args += list(kinds)
        with self._connect() as db:
            rows = db.execute(q + " ORDER BY seq", args).fetchall()
        return [{"seq": r["seq"], "time": r["time"], "kind": r["kind"], "data": json.loads(r["data"])} for r in rows]

    def request_cancel(self, job_id: str) -> Job:
        """Cancel: a queued or interrupted job ends ``cancelled`` at once; a working one gets
        the flag (its runner signals the worker, which ends it). Terminal jobs: TransitionError."""
        with self._write() as db:
            job = self._get(db, job_id)
            if job.state in TERMINAL:
                raise TransitionError(f"job {job_id} already ended ({job.state})")
            db.execute("UPDATE jobs SET cancel_requested=1, updated=? WHERE id=?", (utc_now(), job_id))
            self._event(db, job_id, "cancel", {"state": job.state})
            if job.state in (QUEUED, INTERRUPTED):
                self._set_state(db, job, CANCELLED, error="cancelled before it ran")
        return self.get(job_id)

    def set_runner_ref(self, job_id: str, ref: str) -> None:
        with self._write() as db:
            db.execute("UPDATE jobs SET runner_ref=? WHERE id=?", (ref, job_id))
            self._event(db, job_id, "runner", {"ref": ref})

    def set_result(self, job_id: str, **fields: Any) -> Job:
        """Merge ``fields`` into the job's result (bundle_id, check, activated...)."""
        with self._write() as db:
            job = self._get(db, job_id)
            result = {**job.result, **fields}
            db.execute("UPDATE jobs SET result=?, updated=? WHERE id=?", (json.dumps(result), utc_now(), job_id))
            self._event(db, job_id, "result", fields)
        return self.get(job_id)

    def recover(self, stale_after_s: float = 60.0, resume: bool = True) -> list[str]:
        """After a restart: every working job whose worker is gone (its pid dead on this host,
        or no heartbeat for ``stale_after_s``) becomes ``interrupted``; then, with ``resume``,
        every interrupted job is re-queued (else it is failed). Returns the ids touched."""
        touched = []
        host = socket.gethostname()
        for job in self.list(limit=10_000):
            if job.state in WORKING and not _worker_alive(job, host, stale_after_s):
                self.transition(job.id, INTERRUPTED, error=f"worker {job.worker} is gone", expect=job.state)
                touched.append(job.id)
        for job in self.list(limit=10_000):
            if job.state == INTERRUPTED:
                if job.cancel_requested:
                    self.transition(job.id, CANCELLED, expect=INTERRUPTED)
                elif resume:
                    self.transition(job.id, QUEUED, expect=INTERRUPTED)
                else:
                    self.transition(job.id, FAILED, error="interrupted; not resumed (resume disabled)",
                                    expect=INTERRUPTED)
                touched.append(job.id)
        return list(dict.fromkeys(touched))

    # --- the worker's side --------------------------------------------------------------
    def claim(self, worker: str | None = None, job_id: str | None = None) -> Job | None:
        """Atomically take the oldest queued job (or ``job_id`` if it is queued) for
        ``worker``: it becomes ``running``. None when there is nothing to take."""
        worker = worker or worker_name()
        with self._write() as db:
            if job_id is None:
                row = db.execute("SELECT * FROM jobs WHERE state=? ORDER BY created, rowid LIMIT 1",
                                 (QUEUED,)).fetchone()
            else:
                row = db.execute("SELECT * FROM jobs WHERE id=? AND state=?", (job_id, QUEUED)).fetchone()
            if row is None:
                return None
            job = _row_to_job(row)
            db.execute("UPDATE jobs SET worker=?, heartbeat=?, attempts=attempts+1 WHERE id=?",
                       (worker, time.time(), job.id))
            self._set_state(db, job, RUNNING, worker=worker)
        return self.get(job.id)

    def transition(self, job_id: str, state: str, error: str | None = None, expect: str | None = None,
                   **data: Any) -> Job:
        """Move a job to ``state`` (allowed moves only), logging an event with ``data``.
        ``expect``: refuse (TransitionError) unless the job is in that state now."""
        with self._write() as db:
            job = self._get(db, job_id)
            if expect is not None and job.state != expect:
                raise TransitionError(f"job {job_id} is {job.state}, not {expect}")
            self._set_state(db, job, state, error=error, **data)
        return self.get(job_id)

    def record_step(self, job_id: str, step: int, total: int, losses: dict[str, Any],
                    worker: str | None = None) -> None:
        """One adaptation step: progress (and heartbeat) updated, a ``step`` event appended."""
        progress = {"step": step, "total": total, "losses": losses}
        with self._write() as db:
            db.execute("UPDATE jobs SET progress=?, heartbeat=?, updated=? WHERE id=?",
                       (json.dumps(progress), time.time(), utc_now(), job_id))
            self._event(db, job_id, "step", {**progress, **({"worker": worker} if worker else {})})

    def log(self, job_id: str, message: str, **data: Any) -> None:
        """A free-form line in the event log (what the worker is doing)."""
        with self._write() as db:
            db.execute("UPDATE jobs SET heartbeat=? WHERE id=?", (time.time(), job_id))
            self._event(db, job_id, "log", {"message": message, **data})

    def heartbeat(self, job_id: str) -> None:
        with self._write() as db:
            db.execute("UPDATE jobs SET heartbeat=? WHERE id=?", (time.time(), job_id))

    # --- internals ----------------------------------------------------------------------
    def _get(self, db: sqlite3.Connection, job_id: str) -> Job:
        row = db.execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no adaptation job {job_id!r}")
        return _row_to_job(row)

    def _set_state(self, db: sqlite3.Connection, job: Job, state: str, error: str | None = None,
                   worker: str | None = None, **data: Any) -> None:
        if state not in NEXT.get(job.state, set()):
            raise TransitionError(f"job {job.id}: {job.state} -> {state} is not allowed")
        sets, args = ["state=?", "updated=?"], [state, utc_now()]
        if error is not None:
            sets.append("error=?")
            args.append(error)
        if state == QUEUED:  # a resumed job is nobody's until claimed again
            sets.append("worker=NULL")
        db.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id=?", (*args, job.id))
        self._event(db, job.id, "state", {"state": state, "from": job.state,
                                          **({"error": error} if error else {}),
                                          **({"worker": worker} if worker else {}), **data})


def _worker_alive(job: Job, host: str, stale_after_s: float) -> bool:
    """Whether the worker holding ``job`` still lives: by pid on this host, else by heartbeat."""
    if job.worker and job.worker.rsplit(":", 1)[0] == host:
        try:
            pid = int(job.worker.rsplit(":", 1)[1])
        except ValueError:
            return False
        return _pid_alive(pid)
    return job.heartbeat is not None and time.time() - job.heartbeat < stale_after_s


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (exited, not yet reaped by its parent) answers kill(0): read its state.
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True
