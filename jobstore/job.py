"""One job row and the states it moves through (see jobstore/__init__.py for the diagram)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

QUEUED, RUNNING, EXPORTING, CHECKING = "queued", "running", "exporting", "checking"
INTERRUPTED, DONE, REJECTED, FAILED, CANCELLED = "interrupted", "done", "rejected", "failed", "cancelled"
STATES = (QUEUED, RUNNING, EXPORTING, CHECKING, INTERRUPTED, DONE, REJECTED, FAILED, CANCELLED)
LIVE = (QUEUED, RUNNING, EXPORTING, CHECKING, INTERRUPTED)
WORKING = (RUNNING, EXPORTING, CHECKING)  # a worker holds the job
TERMINAL = (DONE, REJECTED, FAILED, CANCELLED)

# Allowed moves; anything else is a bug in the caller and raises TransitionError.
NEXT = {
    QUEUED: {RUNNING, FAILED, CANCELLED},
    RUNNING: {EXPORTING, INTERRUPTED, FAILED, CANCELLED},
    EXPORTING: {CHECKING, INTERRUPTED, FAILED, CANCELLED},
    CHECKING: {DONE, REJECTED, INTERRUPTED, FAILED, CANCELLED},
    INTERRUPTED: {QUEUED, FAILED, CANCELLED},
}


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
