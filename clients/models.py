"""Typed results of the HTTP API: frozen dataclasses built from the service's JSON.

The field names and types mirror service/schemas.py (pose, bundles, health) and the JSON the
adaptation and layout routes answer with; tests/clients/test_contract.py checks them against
the service's OpenAPI schema and live answers, so the two cannot drift. Plain lists (no numpy):
`joints_mm` is (21, 3) mm, wrist-aligned, the named camera's frame; `uv_px` is (21, 2) px."""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")


def from_json(cls: type[T], data: Any) -> T:
    """Build dataclass `cls` from the JSON object `data`, nested dataclasses and lists of them
    included; keys the dataclass does not know are ignored (a newer service may add fields)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name])
    return cls(**kwargs)


def _convert(tp: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(inner[0], value) if len(inner) == 1 else value
    if dataclasses.is_dataclass(tp):
        return from_json(tp, value)
    if origin is list:
        (item,) = typing.get_args(tp)
        return [_convert(item, v) for v in value]
    return value


# --------------------------------------------------------------------------- health
@dataclass(frozen=True)
class Health:
    status: str


@dataclass(frozen=True)
class Ready:
    status: str
    bundle_id: str
    layout: str


# --------------------------------------------------------------------------- pose
@dataclass(frozen=True)
class ViewPose:
    joints_mm: list[list[float]]   # (21, 3) mm, wrist-aligned, this camera's frame
    uv_px: list[list[float]]       # (21, 2) px in this view's image
    confidence: list[float]        # (21,) heatmap maxima in [0, 1]
    box: list[float]               # (x0, y0, x1, y1) px: the crop used
    box_source: str                # "request" | "stream" | "full_image"
    hand_found: bool               # the crop shows a hand (quality >= the bundle's threshold)
    quality: float                 # the bundle's hand-presence statistic, log-odds of a hand


@dataclass(frozen=True)
class FusedPose:
    view1_mm: list[list[float]]    # (21, 3) mm, both views merged, view 1's frame
    view2_mm: list[list[float]]    # (21, 3) mm, view 2's frame


@dataclass(frozen=True)
class Timings:
    decode_ms: float
    queue_ms: float
    inference_ms: float
    batch_size: int
    total_ms: float


@dataclass(frozen=True)
class PoseResult:
    bundle_id: str
    layout: str
    hand: str
    view1: ViewPose
    view2: ViewPose
    hand_found: bool                    # both views show a hand; else fused / disagreement describe none
    fused: FusedPose
    disagreement_deg: float | None      # degrees; None when undefined (degenerate joints)
    timings: Timings
    stream: str | None = None


@dataclass(frozen=True)
class PoseBatch:
    bundle_id: str
    results: list[PoseResult]


# --------------------------------------------------------------------------- bundles
@dataclass(frozen=True)
class BundleInfo:
    bundle_id: str
    active: bool
    previous: bool
    added: str                      # ISO 8601 UTC, when this store received it
    manifest_sha256: str
    created: str
    layout: str
    trunk: str
    precision: str
    reference_bone_mm: float
    rotation: list[list[float]]     # 3x3, x2 = R @ x1
    provenance: dict
    parity: dict
    check: dict | None = None


@dataclass(frozen=True)
class BundleList:
    active: str | None
    previous: str | None
    bundles: list[BundleInfo]


@dataclass(frozen=True)
class ActiveBundle:
    active: str
    previous: str | None


# --------------------------------------------------------------------------- adaptations
TERMINAL_STATES = ("done", "rejected", "failed", "cancelled")


# The service's job record as it answers it (jobstore/job.py): the client imports nothing of the
# service, and tests/clients/test_contract.py checks the two agree, so the duplicate-code check
# leaves this copy be.
# pylint: disable=duplicate-code
@dataclass(frozen=True)
class Job:
    id: str
    layout: str
    state: str                      # queued running exporting checking interrupted | done rejected failed cancelled
    created: str
    updated: str
    source: dict | None
    settings: dict
    base_bundle: str | None
    progress: dict                  # {"step", "total", "losses"} once running
    bundle: str | None              # the bundle it made, once exported
    activated: bool
    check: dict | None
    error: str | None
    attempts: int
    cancel_requested: bool
    # What became of activating its bundle: None (nothing to await: not done, activate=false, or
    # a service from before this field), "pending" (done, not yet activated), "activated", "failed".
    activation: str | None = None
    activation_error: str | None = None

    @property
    def finished(self) -> bool:
        return self.state in TERMINAL_STATES

    @property
    def settled(self) -> bool:
        """Finished, and where its bundle is to be activated, activated or failed to be:
        nothing about this job changes any more."""
        return self.finished and self.activation != "pending"

    @property
    def fraction(self) -> float | None:
        """Steps done / total in [0, 1], None before the first step."""
        step, total = self.progress.get("step"), self.progress.get("total")
        return min(1.0, step / total) if step is not None and total else None

# pylint: enable=duplicate-code


@dataclass(frozen=True)
class JobList:
    jobs: list[Job]


# --------------------------------------------------------------------------- layout
@dataclass(frozen=True)
class Alarm:
    changed: bool
    requests: int
    reference_ready: bool
    bundle_id: str | None = None
    since: str | None = None
    since_request: int | None = None
    route: str | None = None
    confident_requests: int | None = None
    reset_at: str | None = None
    rotation_shift_deg: float | None = None
    rotation_threshold_deg: float | None = None
    median_disagreement_deg: float | None = None
    epipolar_px: float | None = None
    epipolar_reference_px: float | None = None
    epipolar_threshold_px: float | None = None
    intrinsics: bool | None = None
    window: int | None = None


@dataclass(frozen=True)
class Layout:
    name: str | None
    intrinsics: dict | None
    alarm: Alarm
