"""Request and response models of the HTTP API (pydantic). Joints in mm, camera frame of the
view named, wrist-aligned (wrist at the origin); 2D joints in that view's image pixels."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

Vec3 = list[float]
Hand = Literal["right", "left"]
BoxSource = Literal["request", "stream", "full_image"]
# A box in request JSON: [x0, y0, x1, y1] px in that view's image. That x1 > x0, y1 > y0 and
# that it overlaps its image no JSON Schema can say: the service answers 422 box_invalid /
# box_outside_image, and the contract test's generators draw boxes inside their images.
BoxList = Annotated[list[float], Field(min_length=4, max_length=4)]
# The schema's format name of a base64 image: that the bytes decode as a PNG or JPEG is beyond
# JSON Schema too (400 image_undecodable); tests/support/schemathesis_hooks.py generates such values.
IMAGE_BASE64 = {"format": "image-base64"}
# Wrist -> middle MCP: no human hand's is under 10 mm (a newborn's is about 25), so a smaller
# number is a unit mistake, refused rather than answered with joints a million times too small.
HAND_SCALE_MM = {"ge": 10.0, "le": 1000.0}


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
    disagreement_deg: float | None = Field(description="rotation between the two views' joints after the bundle's R, "
                                                       "degrees (null when undefined: degenerate joints; computed even "
                                                       "when a view has no hand: see hand_found)")
    stream: str | None = None
    timings: Timings


class PosePairJSON(BaseModel):
    """One pair with base64-encoded PNG/JPEG images."""

    model_config = ConfigDict(extra="forbid")

    view1: str = Field(min_length=1, description="base64 PNG or JPEG", json_schema_extra=IMAGE_BASE64)
    view2: str = Field(min_length=1, description="base64 PNG or JPEG", json_schema_extra=IMAGE_BASE64)
    box1: BoxList | None = Field(None, description="[x0, y0, x1, y1] px in view 1 (x1 > x0, y1 > y0, overlapping "
                                                   "the image); none: the whole image")
    box2: BoxList | None = Field(None, description="[x0, y0, x1, y1] px in view 2")
    hand: Hand = "right"
    hand_scale_mm: float | None = Field(None, **HAND_SCALE_MM,
                                        description="wrist -> middle MCP in mm; none: the bundle's reference")


class PoseJSONRequest(PosePairJSON):
    stream: str | None = Field(None, min_length=1, max_length=128,
                               description="stream id: boxes from this stream's last answer")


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


# ----- request bodies of the routes that read the body themselves ---------------------------
# (/v1/adaptations takes multipart or JSON, /v1/layout any JSON object, /v1/bundles the archive
# itself), written out so the schema carries every rule the intake enforces (service/intake.py, service/layout.py,
# jobstore/adapt_settings.py): names, enums, ranges, shapes. What no JSON Schema can say (an archive that
# unpacks into pairs, a bundle that verifies) is named by its media type.

# A layout's or a data set's name (service/intake.py's NAME): the first character is no
# '.', so no name is '.', '..' or hidden.
NAME = {"type": "string", "pattern": "^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"}
_INT = lambda lo: {"type": "integer", "minimum": lo}  # noqa: E731
_FRACTION = {"type": "number", "minimum": 0, "maximum": 1}
# The adapt options a job takes, one per entry of jobstore.SETTINGS (a test keeps the two
# the same key for key).
JOB_SETTINGS = {
    "type": "object", "additionalProperties": False,
    "description": "adapt options by name (python -m adapter adapt --help); absent: the defaults",
    "properties": {
        "epochs": _INT(1), "limit": _INT(0), "batch_size": _INT(1), "n_init": _INT(1),
        "lr": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "alpha": _FRACTION,
        "beta": {"anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"const": "inf"}]},
        "use_abm": {"type": "boolean"}, "use_rgr": {"type": "boolean"}, "rgr_iters": _INT(1),
        "scale": {"enum": ["rms", "lsq", "bone"]}, "weight_3d": {"enum": ["teacher", "peak", "label"]},
        "precision": {"enum": ["fp32", "bf16", "auto"]}, "bf16": {"type": "boolean"},
        "seed": _INT(0), "save_every": _INT(0), "teacher_momentum": _FRACTION, "rotation_momentum": _FRACTION,
        "loss_readout": {"type": "number", "minimum": 0, "maximum": 1000},
    },
}
# The pairs archive's media types: a .tar (any compression: a .tar.gz is taken too) or a .zip.
PAIRS_ARCHIVE_TYPES = "application/x-tar, application/zip"
ADAPTATION_BODY = {"required": True, "content": {
    "multipart/form-data": {
        "schema": {"type": "object", "required": ["layout", "pairs"], "properties": {
            "layout": {**NAME, "description": "the new layout's name"},
            "pairs": {"type": "string", "format": "binary",
                      "description": "a .tar or .zip of view1/ and view2/ images with matching names"},
            "settings": JOB_SETTINGS,
            "activate": {"type": "boolean", "default": True,
                         "description": "activate the bundle if it passes the check"}}},
        "encoding": {"pairs": {"contentType": PAIRS_ARCHIVE_TYPES}, "settings": {"contentType": "application/json"}}},
    "application/json": {"schema": {"oneOf": [
        {"type": "object", "required": ["layout", "source"], "properties": {
            "layout": NAME, "source": {"const": "recent", "description": "the request pairs the service kept"},
            "settings": JOB_SETTINGS, "activate": {"type": "boolean", "default": True}}},
        {"type": "object", "required": ["layout", "source", "name"], "properties": {
            "layout": NAME, "source": {"const": "dataset", "description": "a folder under the data folder's datasets/"},
            "name": NAME, "settings": JOB_SETTINGS, "activate": {"type": "boolean", "default": True}}}]}}}}

# A camera's numbers, px (service/layout.py's K_FOCAL_PX): focal lengths 1 to 1e6, the rest within 1e6.
_FOCAL = {"type": "number", "minimum": 1, "maximum": 1e6}
_PX = {"type": "number", "minimum": -1e6, "maximum": 1e6}
_ROW = lambda *cells: {"type": "array", "prefixItems": list(cells), "items": False, "minItems": 3}  # noqa: E731
_K = {"type": "array", "minItems": 3, "items": False,
      "description": "3x3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] px",
      "prefixItems": [_ROW(_FOCAL, _PX, _PX), _ROW({"const": 0}, _FOCAL, _PX),
                      _ROW({"const": 0}, {"const": 0}, {"const": 1})]}
_SIZE = {"anyOf": [{"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 2,
                    "description": "[width, height] px"}, {"type": "null"}]}
LAYOUT_BODY = {"required": True, "content": {"application/json": {"schema": {
    "type": "object", "required": ["name"], "properties": {
        "name": NAME,
        "intrinsics": {"anyOf": [{"type": "null"}, {"type": "object", "required": ["K1", "K2"], "properties": {
            "K1": _K, "K2": _K, "image_size1": _SIZE, "image_size2": _SIZE}}]}}}}}}

# A bundle upload: the .tar.gz of its folder, verified before it is stored.
BUNDLE_ARCHIVE_BODY = {"required": True, "content": {
    "application/gzip": {"schema": {"type": "string", "format": "binary",
                                    "description": "the .tar.gz of a bundle folder (python -m adapter export)"}}}}
