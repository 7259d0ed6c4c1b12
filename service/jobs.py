"""Re-adaptation jobs: a SQLite store (standard-library sqlite3, WAL) with one row per job and
an append-only event log, shared by the service (which creates and cancels jobs) and the
workers (which claim and run them), possibly in other processes or on other hosts that share
the data folder. Torch-free: the service imports it.

States (a job moves left to right; ``interrupted`` goes back to ``queued`` on resume):

    queued -> running -> exporting -> checking -> done | rejected
        any live state -> failed | cancelled;  running/exporting/checking -> interrupted

``interrupted``: the worker died (kill -9, power) with the job mid-way; ``resume`` re-queues it
and the worker continues from the adaptation's last checkpoint in the job's work folder. At
most one live job (queued, running, exporting, checking, interrupted) per layout: a partial
unique index makes the refusal atomic even between processes.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

SCHEMA_VERSION = 1

QUEUED, RUNNING, EXPORTING, CHECKING = "queued", "running", "exporting", "checking"
INTERRUPTED, DONE, REJECTED, FAILED, CANCELLED = "interrupted", "done", "rejected", "failed", "cancelled"
STATES = (QUEUED, RUNNING, EXPORTING, CHECKING, INTERRUPTED, DONE, REJECTED, FAILED, CANCELLED)
LIVE = (QUEUED, RUNNING, EXPORTING, CHECKING, INTERRUPTED)
WORKING = (RUNNING, EXPORTING, CHECKING)  # a worker holds the job
TERMINAL = (DONE, REJECTED, FAILED, CANCELLED)

# Allowed moves; anything else is a bug in the caller and raises TransitionError.
_NEXT = {
    QUEUED: {RUNNING, FAILED, CANCELLED},
    RUNNING: {EXPORTING, INTERRUPTED, FAILED, CANCELLED},
    EXPORTING: {CHECKING, INTERRUPTED, FAILED, CANCELLED},
    CHECKING: {DONE, REJECTED, INTERRUPTED, FAILED, CANCELLED},
    INTERRUPTED: {QUEUED, FAILED, CANCELLED},
}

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


class JobError(Exception):
    """Base of the store's errors; ``code`` is the machine-readable reason."""

    code = "job_error"


class JobNotFound(JobError, KeyError):
    code = "job_not_found"

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "job not found"


class LayoutBusy(JobError):
    """A second live job for a layout that already has one."""

    code = "layout_busy"

    def __init__(self, layout: str, job_id: str):
        super().__init__(f"layout {layout!r} already has a live job {job_id}; cancel it or wait for it to end")
        self.layout, self.job_id = layout, job_id


class TransitionError(JobError):
    code = "job_state_conflict"


class SchemaError(JobError):
    code = "job_store_schema"


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def worker_name() -> str:
    """This process as a worker: host:pid."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class Job:
    """One job row. ``spec`` is fixed at creation (layout source, settings, folders); progress
    and result change as it runs."""

    id: str
    layout: str
    state: str
    created: str
    updated: str
    spec: dict[str, Any]
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    worker: str | None = None
    heartbeat: float | None = None
    attempts: int = 0
    cancel_requested: bool = False
    runner_ref: str | None = None

    @property
    def live(self) -> bool:
        return self.state in LIVE

    @property
    def activation(self) -> str | None:
        """What became of activating the job's bundle: None where there is none to await (not
        done, or activate=false), "pending" (done; the service has not activated it yet),
        "activated", or "failed" (result's activation_error says why)."""
        if self.state != DONE or not self.spec.get("activate"):  # as Adaptations.tick reads it
            return None
        if "activated" not in self.result:
            return "pending"
        return "activated" if self.result["activated"] else "failed"

    def to_dict(self) -> dict[str, Any]:
        """The JSON form the API answers with."""
        return {"id": self.id, "layout": self.layout, "state": self.state, "created": self.created,
                "updated": self.updated, "source": self.spec.get("source"),
                "settings": self.spec.get("settings", {}), "base_bundle": self.spec.get("base_bundle_id"),
                "progress": self.progress, "bundle": self.result.get("bundle_id"),
                "activated": bool(self.result.get("activated", False)), "activation": self.activation,
                "activation_error": self.result.get("activation_error"), "check": self.result.get("check"),
                "error": self.error, "attempts": self.attempts, "cancel_requested": self.cancel_requested}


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
                   (job_id, now_iso(), kind, json.dumps(data)))

    def schema_version(self) -> int:
        with self._connect() as db:
            return int(db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0])

    # --- the service's side -------------------------------------------------------------
    def create(self, layout: str, spec: dict[str, Any], job_id: str | None = None) -> Job:
        """A new queued job for ``layout``; LayoutBusy when the layout has a live job."""
        job_id = job_id or uuid.uuid4().hex[:12]
        t = now_iso()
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
            db.execute("UPDATE jobs SET cancel_requested=1, updated=? WHERE id=?", (now_iso(), job_id))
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
            db.execute("UPDATE jobs SET result=?, updated=? WHERE id=?", (json.dumps(result), now_iso(), job_id))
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
                       (json.dumps(progress), time.time(), now_iso(), job_id))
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
        if state not in _NEXT.get(job.state, set()):
            raise TransitionError(f"job {job.id}: {job.state} -> {state} is not allowed")
        sets, args = ["state=?", "updated=?"], [state, now_iso()]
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


# The `adapt` command's options a job may set, with their checks (the service validates a
# request with these before anything is stored; the worker passes them to AdaptConfig).
def _int(lo: int):
    # JSON Schema's "integer" (the schema's JOB_SETTINGS) takes 32.0 as well as 32, so the
    # intake does too; validate_settings stores it as the int.
    def check(v: Any) -> bool:
        return (isinstance(v, int) or (isinstance(v, float) and v.is_integer())) and not isinstance(v, bool) and v >= lo

    check.integer = True  # type: ignore[attr-defined]
    return check


def _num(lo: float, hi: float = float("inf"), open_lo: bool = False):
    return lambda v: (isinstance(v, (int, float)) and not isinstance(v, bool)
                      and (v > lo if open_lo else v >= lo) and v <= hi)


SETTINGS = {
    "epochs": _int(1), "limit": _int(0), "batch_size": _int(1), "n_init": _int(1), "lr": _num(0.0, 1.0, True),
    "alpha": _num(0.0, 1.0), "beta": _num(0.0, float("inf"), True), "use_abm": lambda v: isinstance(v, bool),
    "use_rgr": lambda v: isinstance(v, bool), "rgr_iters": _int(1), "scale": lambda v: v in ("rms", "lsq", "bone"),
    "weight_3d": lambda v: v in ("teacher", "peak", "label"), "precision": lambda v: v in ("fp32", "bf16", "auto"),
    "bf16": lambda v: isinstance(v, bool),  # the old form of precision (true: bf16, false: fp32)
    "seed": _int(0), "save_every": _int(0), "teacher_momentum": _num(0.0, 1.0), "rotation_momentum": _num(0.0, 1.0),
    # 0 by default, the paper's loss: 30 (the shipped model's distillation weight) adapted
    # worse on 5 of 6 real pairs (bench/results/real_adapt.json, docs/jobs.md)
    "loss_readout": _num(0.0, 1000.0),
}
HOLDOUT_EVERY = 5  # the worker holds out every 5th pair for the check (adapter.check.split_holdout)


def adaptation_pairs(usable: int, settings: dict[str, Any], holdout_every: int = HOLDOUT_EVERY) -> int:
    """How many of a job's `usable` pairs the worker adapts on: all but every
    `holdout_every`-th (held out for the check; adapter.check.split_holdout's rule), then at
    most settings["limit"] when set."""
    n = usable - usable // holdout_every if holdout_every > 1 else usable
    limit = settings.get("limit") or 0
    return min(n, limit) if limit else n


def batch_refusal(settings: dict[str, Any], adapting: int, usable: int, holdout_every: int = HOLDOUT_EVERY) -> str | None:
    """Why a job's own `batch_size` cannot run on the pairs it adapts on (more than one batch
    is needed for a step), naming the settings key; None when it can or the job sets none (the
    worker then fits the batch to the pairs)."""
    batch = settings.get("batch_size")
    if batch is None or batch <= adapting:
        return None
    limit = f", then settings.limit {settings['limit']}" if settings.get("limit") else ""
    return (f"settings.batch_size {batch} is more than the {adapting} pairs this job adapts on ({usable} usable, "
            f"every {holdout_every}th held out for the check{limit}): send a batch_size of {adapting} or less, "
            "leave it out (the batch is then fitted to the pairs), or send more pairs")


class SettingsError(JobError):
    code = "invalid_settings"

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


def validate_settings(settings: Any) -> dict[str, Any]:
    """A job's adaptation settings (a JSON object of `adapt` options by name) checked;
    SettingsError names the first bad key."""
    if settings is None:
        return {}
    if not isinstance(settings, dict):
        raise SettingsError("settings must be a JSON object of adapt options by name", "settings")
    for key, value in settings.items():
        if key not in SETTINGS:
            raise SettingsError(f"unknown setting {key!r}; known: {', '.join(sorted(SETTINGS))}", "settings")
        if key == "beta" and value == "inf":
            continue
        if not SETTINGS[key](value):
            raise SettingsError(f"setting {key!r} has a bad value {value!r}", "settings")
    return {k: int(v) if getattr(SETTINGS[k], "integer", False) else v for k, v in settings.items()}
