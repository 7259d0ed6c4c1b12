"""Re-adaptation jobs, shared by the service (which creates, cancels and activates them) and
the workers (which claim and run them): standard library only, so neither side pulls the
other's stack in (no torch, no FastAPI, no numpy).

    jobstore.job             the states and the Job row
    jobstore.store           JobStore, the SQLite store (one row per job, an event log)
    jobstore.adapt_settings  the adapt settings a job may set, checked; how many pairs it adapts on
    jobstore.errors          JobError and its kinds, each with a code (and a field)

States (a job moves left to right; ``interrupted`` goes back to ``queued`` on resume):

    queued -> running -> exporting -> checking -> done | rejected
        any live state -> failed | cancelled;  running/exporting/checking -> interrupted

``interrupted``: the worker died (kill -9, power) with the job mid-way; ``resume`` re-queues it
and the worker continues from the adaptation's last checkpoint in the job's work folder. At
most one live job (queued, running, exporting, checking, interrupted) per layout: a partial
unique index makes the refusal atomic even between processes.

The package's names are gathered here, so both sides read ``import jobstore as J``, ``J.QUEUED``,
``J.JobStore``.
"""

from jobstore.adapt_settings import HOLDOUT_EVERY, SETTINGS, adaptation_pairs, batch_refusal, validate_settings
from jobstore.errors import JobError, JobNotFound, LayoutBusy, SchemaError, SettingsError, TransitionError
from jobstore.job import (
                          CANCELLED,
                          CHECKING,
                          DONE,
                          EXPORTING,
                          FAILED,
                          INTERRUPTED,
                          LIVE,
                          NEXT,
                          QUEUED,
                          REJECTED,
                          RUNNING,
                          STATES,
                          TERMINAL,
                          WORKING,
                          Job,
)
from jobstore.store import SCHEMA_VERSION, JobStore, worker_name

__all__ = ["HOLDOUT_EVERY", "SETTINGS", "adaptation_pairs", "batch_refusal", "validate_settings", "JobError",
           "JobNotFound", "LayoutBusy", "SchemaError", "SettingsError", "TransitionError", "CANCELLED", "CHECKING",
           "DONE", "EXPORTING", "FAILED", "INTERRUPTED", "LIVE", "NEXT", "QUEUED", "REJECTED", "RUNNING", "STATES",
           "TERMINAL", "WORKING", "Job", "SCHEMA_VERSION", "JobStore", "worker_name"]
