"""The job store's errors: each carries a machine-readable ``code`` and, where a request field
is to blame, its ``field``; the service maps codes to HTTP statuses (service/errors.py)."""

from __future__ import annotations


class JobError(Exception):
    """Base of the store's errors; ``code`` is the machine-readable reason."""

    code = "job_error"
    field: str | None = None


class JobNotFound(JobError, KeyError):
    code = "job_not_found"

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "job not found"


class LayoutBusy(JobError):
    """A second live job for a layout that already has one."""

    code = "layout_busy"
    field = "layout"

    def __init__(self, layout: str, job_id: str):
        super().__init__(f"layout {layout!r} already has a live job {job_id}; cancel it or wait for it to end")
        self.layout, self.job_id = layout, job_id


class TransitionError(JobError):
    code = "job_state_conflict"


class SchemaError(JobError):
    code = "job_store_schema"


class SettingsError(JobError):
    """A job's adapt settings refused; ``field`` names where (``settings``)."""

    code = "invalid_settings"

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field
