"""POST /v1/pose (multipart), /v1/pose/json (base64), /v1/pose/batch (several pairs)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, UploadFile
from pydantic import WithJsonSchema

from service.api.deps import media_type, pose_service, require_json, require_multipart, settings
from service.config import Settings
from service.errors import ServiceError
from service.pose import PoseRequest, PoseService, decode_base64, parse_box
from service.schemas import (
    HAND_SCALE_MM,
    ErrorBody,
    Hand,
    PoseBatchRequest,
    PoseBatchResponse,
    PoseJSONRequest,
    PoseResponse,
)

router = APIRouter(prefix="/v1", tags=["pose"])
ERRORS = {status: {"model": ErrorBody} for status in (400, 413, 415, 422, 503)}
IMAGE_TYPES = {"image/png", "image/jpeg", "image/jpg", "application/octet-stream", ""}
# A form field is text or absent, never null: the schema says so (FastAPI would write
# anyOf [string, null], and a generator sends the text 'null'). A box's order and its overlap
# with the image are beyond JSON Schema (format "box": tests/support/schemathesis_hooks.py draws them).
BOX_FIELD = WithJsonSchema({"type": "string", "format": "box",
                            "description": "hand box: 'x0,y0,x1,y1' px (or a JSON list), x1 > x0, y1 > y0, "
                                           "overlapping the image; empty: none"})
SCALE_FIELD = WithJsonSchema({"type": "number", "minimum": HAND_SCALE_MM["ge"], "maximum": HAND_SCALE_MM["le"],
                              "description": "wrist -> middle MCP in mm; none: the bundle's reference"})
STREAM_FIELD = WithJsonSchema({"type": "string", "minLength": 1, "maxLength": 128,
                               "description": "stream id: a request without boxes takes them from this stream's "
                                              "last answer"})
# The parts' media types, so a generator knows to send an image (the route also takes
# application/octet-stream, as the Python client sends).
IMAGE_PARTS = {"requestBody": {"content": {"multipart/form-data": {"encoding": {
    "view1": {"contentType": "image/png, image/jpeg"}, "view2": {"contentType": "image/png, image/jpeg"}}}}}}


async def _read_upload(upload: UploadFile, field: str, limit: int) -> bytes:
    content_type = media_type(upload.content_type)
    if content_type not in IMAGE_TYPES:
        raise ServiceError(415, "unsupported_media_type", f"{field}: expected a PNG or JPEG file, got {content_type!r}",
                           field)
    if upload.size is not None and upload.size > limit:
        raise ServiceError(413, "image_too_large", f"{field}: {upload.size} bytes, over the {limit} limit", field)
    return await upload.read(limit + 1)


@router.post("/pose", response_model=PoseResponse, responses=ERRORS, dependencies=[Depends(require_multipart)],
             summary="3D hand pose of one pair of images (multipart upload)", openapi_extra=IMAGE_PARTS)
async def pose(
    view1: Annotated[UploadFile, File(description="view 1's image, PNG or JPEG")],
    view2: Annotated[UploadFile, File(description="view 2's image, PNG or JPEG")],
    box1: Annotated[str | None,
                    Form(description="hand box in view 1: 'x0,y0,x1,y1' px or a JSON list; none: the whole image "
                                     "(or the stream's)"),
                    BOX_FIELD] = None,
    box2: Annotated[str | None, Form(description="hand box in view 2"), BOX_FIELD] = None,
    hand: Annotated[Hand, Form()] = "right",
    hand_scale_mm: Annotated[float | None, Form(**HAND_SCALE_MM), SCALE_FIELD] = None,
    stream: Annotated[str | None, Form(min_length=1, max_length=128), STREAM_FIELD] = None,
    svc: PoseService = Depends(pose_service),
    cfg: Settings = Depends(settings),
) -> PoseResponse:
    req = PoseRequest(view1=await _read_upload(view1, "view1", cfg.max_image_bytes),
                      view2=await _read_upload(view2, "view2", cfg.max_image_bytes),
                      box1=parse_box(box1, "box1"), box2=parse_box(box2, "box2"),
                      hand=hand, hand_scale_mm=hand_scale_mm, stream=stream)
    return (await svc.pose([req]))[0]


@router.post("/pose/json", response_model=PoseResponse, responses=ERRORS, dependencies=[Depends(require_json)],
             summary="3D hand pose of one pair of base64-encoded images")
async def pose_json(body: PoseJSONRequest, svc: PoseService = Depends(pose_service),
                    cfg: Settings = Depends(settings)) -> PoseResponse:
    req = PoseRequest(view1=decode_base64(body.view1, "view1", cfg.max_image_bytes),
                      view2=decode_base64(body.view2, "view2", cfg.max_image_bytes),
                      box1=parse_box(body.box1, "box1"), box2=parse_box(body.box2, "box2"),
                      hand=body.hand, hand_scale_mm=body.hand_scale_mm, stream=body.stream)
    return (await svc.pose([req]))[0]


@router.post("/pose/batch", response_model=PoseBatchResponse, responses=ERRORS, dependencies=[Depends(require_json)],
             summary="3D hand pose of several pairs in one call (base64 images)")
async def pose_batch(body: PoseBatchRequest, svc: PoseService = Depends(pose_service),
                     cfg: Settings = Depends(settings)) -> PoseBatchResponse:
    if len(body.pairs) > cfg.max_batch_pairs:
        raise ServiceError(413, "too_many_pairs", f"pairs: {len(body.pairs)}, over the {cfg.max_batch_pairs} limit",
                           "pairs")
    reqs = []
    for i, pair in enumerate(body.pairs):
        p = f"pairs.{i}."
        reqs.append(PoseRequest(view1=decode_base64(pair.view1, p + "view1", cfg.max_image_bytes),
                                view2=decode_base64(pair.view2, p + "view2", cfg.max_image_bytes),
                                box1=parse_box(pair.box1, p + "box1"), box2=parse_box(pair.box2, p + "box2"),
                                hand=pair.hand, hand_scale_mm=pair.hand_scale_mm, prefix=p))
    results = await svc.pose(reqs)
    return PoseBatchResponse(bundle_id=results[0].bundle_id, results=results)
