"""Request and response models of the HTTP API (pydantic). Joints in mm, camera frame of the
view named, wrist-aligned (wrist at the origin); 2D joints in that view's image pixels."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Vec3 = list[float]
Hand = Literal["right", "left"]
BoxSource = Literal["request", "stream", "full_image"]
# A box in request JSON: [x0, y0, x1, y1] px in that view's image.
BoxList = list[float]


class ErrorDetail(BaseModel):
    code: str = Field(description="machine-readable, e.g. image_undecodable, box_outside_image")
    message: str
    field: str | None = Field(None, description="the request field it is about")


class ErrorBody(BaseModel):
    error: ErrorDetail


class ViewPose(BaseModel):
    joints_mm: list[Vec3] = Field(description="(21, 3) mm, wrist-aligned, this camera's frame")
    uv_px: list[list[float]] = Field(description="(21, 2) px in this view's image")
    confidence: list[float] = Field(description="(21,) heatmap maxima in [0, 1]")
    box: list[float] = Field(description="(x0, y0, x1, y1) px: the crop used")
    box_source: BoxSource = Field(description="where the box came from")
    hand_found: bool = Field(description="the crop shows a hand: quality >= the bundle's threshold (manifest "
                                         "hand_presence); false: these joints are the network's guess on background")
    quality: float = Field(description="the bundle's hand-presence statistic, log-odds of a hand (handpose.presence: "
                                       "from the mean heatmap maximum and the mean bone length); hand_found is "
                                       "quality >= the bundle's threshold")


class FusedPose(BaseModel):
    view1_mm: list[Vec3] = Field(description="(21, 3) mm, both views merged, view 1's frame")
    view2_mm: list[Vec3] = Field(description="(21, 3) mm, both views merged, view 2's frame")


class Timings(BaseModel):
    decode_ms: float
    queue_ms: float
    inference_ms: float = Field(description="the engine call of this pair's batch")
    batch_size: int
    total_ms: float


class PoseResponse(BaseModel):
    bundle_id: str = Field(description="the bundle that computed this answer")
    layout: str
    hand: Hand
    view1: ViewPose
    view2: ViewPose
    hand_found: bool = Field(description="both views show a hand; when false, fused and disagreement_deg are still "
                                         "computed but describe no hand")
    fused: FusedPose
    disagreement_deg: float | None = Field(description="rotation between the two views' joints after the bundle's R, degrees (null when undefined: degenerate joints; computed even when a view has no hand: see hand_found)")
    stream: str | None = None
    timings: Timings


class PosePairJSON(BaseModel):
    """One pair with base64-encoded PNG/JPEG images."""

    model_config = ConfigDict(extra="forbid")

    view1: str = Field(description="base64 PNG or JPEG")
    view2: str = Field(description="base64 PNG or JPEG")
    box1: BoxList | None = Field(None, description="[x0, y0, x1, y1] px in view 1; none: the whole image")
    box2: BoxList | None = None
    hand: Hand = "right"
    hand_scale_mm: float | None = Field(None, gt=0, le=1000, description="wrist -> middle MCP in mm; none: the bundle's reference")


class PoseJSONRequest(PosePairJSON):
    stream: str | None = Field(None, max_length=128, description="stream id: boxes from this stream's last answer")


class PoseBatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pairs: list[PosePairJSON] = Field(min_length=1)


class PoseBatchResponse(BaseModel):
    bundle_id: str
    results: list[PoseResponse]


class BundleInfo(BaseModel):
    bundle_id: str
    active: bool
    previous: bool
    added: str = Field(description="when this store received it, ISO 8601 UTC")
    manifest_sha256: str
    created: str
    layout: str
    trunk: str
    precision: str
    reference_bone_mm: float
    rotation: list[Vec3]
    provenance: dict
    parity: dict
    check: dict | None = None


class BundleList(BaseModel):
    active: str | None
    previous: str | None
    bundles: list[BundleInfo]


class ActiveBundle(BaseModel):
    active: str
    previous: str | None


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    bundle_id: str
    layout: str
