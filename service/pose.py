"""Pose requests end to end: decode, choose boxes (request, stream or whole image), queue on
the active engine through the micro-batcher, and shape the answer. Routes only parse."""

from __future__ import annotations

import base64
import binascii
import json
import math
import time
from dataclasses import dataclass

import numpy as np
from starlette.concurrency import run_in_threadpool

from service.batching import MicroBatcher, Overloaded
from service.engine import PairInput, PairOutput, ViewOutput, check_box, check_image_side, decode_image
from service.errors import ServiceError
from service.registry import Registry
from service.schemas import FusedPose, PoseResponse, Timings, ViewPose
from service.streams import StreamTracker


@dataclass(frozen=True)
class PoseRequest:
    """One pair as the routes parsed it: encoded images, optional boxes (x0, y0, x1, y1) px."""

    view1: bytes
    view2: bytes
    box1: np.ndarray | None = None
    box2: np.ndarray | None = None
    hand: str = "right"
    hand_scale_mm: float | None = None
    stream: str | None = None
    prefix: str = ""  # field prefix in errors, e.g. "pairs.2." for a batch


def parse_box(value: str | list | None, field: str) -> np.ndarray | None:
    """'x0,y0,x1,y1', a JSON list of four numbers, or a list -> (4,) float px; '' / None -> None."""
    if value is None:
        return None
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return None
        try:
            items = json.loads(text) if text.startswith("[") else [float(v) for v in text.split(",")]
        except ValueError as exc:
            raise ServiceError(422, "box_invalid", f"{field}: expected 'x0,y0,x1,y1' px, got {text[:40]!r}",
                               field) from exc
    else:
        items = value
    try:
        box = np.asarray(items, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ServiceError(422, "box_invalid", f"{field}: expected four numbers x0, y0, x1, y1", field) from exc
    if box.shape != (4,) or not np.isfinite(box).all():
        raise ServiceError(422, "box_invalid", f"{field}: expected four finite numbers x0, y0, x1, y1", field)
    if not (box[2] > box[0] and box[3] > box[1]):
        raise ServiceError(422, "box_invalid", f"{field}: need x1 > x0 and y1 > y0, got {box.tolist()}", field)
    return box


def decode_base64(text: str, field: str, max_bytes: int) -> bytes:
    """Base64 text -> bytes, refusing more than max_bytes before decoding."""
    if len(text) * 3 // 4 > max_bytes + 3:
        raise ServiceError(413, "image_too_large", f"{field}: over {max_bytes} bytes encoded", field)
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ServiceError(400, "image_undecodable", f"{field}: not valid base64 ({exc})", field) from exc


def _view(out: ViewOutput, source: str) -> ViewPose:
    return ViewPose(joints_mm=out.joints_mm.tolist(), uv_px=out.uv.tolist(), confidence=out.confidence.tolist(),
                    box=np.asarray(out.box, dtype=np.float64).tolist(), box_source=source,
                    hand_found=bool(out.hand_found), quality=float(out.quality))


class PoseService:
    """The domain layer of /v1/pose*: one per app."""

    def __init__(self, registry: Registry, batcher: MicroBatcher, streams: StreamTracker,
                 max_image_bytes: int, max_image_pixels: int, retry_after_s: int = 1):
        self.registry, self.batcher, self.streams = registry, batcher, streams
        self.retry_after_s = retry_after_s
        self.max_image_bytes, self.max_image_pixels = max_image_bytes, max_image_pixels
        # callables (PairInput, PairOutput) told of every answered pair with a hand in both views; must not block
        self.observers: list = []

    def _decode(self, data: bytes, field: str) -> np.ndarray:
        if len(data) > self.max_image_bytes:
            raise ServiceError(413, "image_too_large",
                               f"{field}: {len(data)} bytes, over the {self.max_image_bytes} limit", field)
        image = decode_image(data, max_pixels=self.max_image_pixels, field=field)
        check_image_side(image.shape[0], image.shape[1], field)
        return image

    def _prepare(self, req: PoseRequest) -> tuple[PairInput, tuple[str, str], tuple, tuple]:
        """Decode and pick the boxes (runs in a worker thread: decoding is CPU work)."""
        p = req.prefix
        image1, image2 = self._decode(req.view1, p + "view1"), self._decode(req.view2, p + "view2")
        box1, box2 = req.box1, req.box2
        sources = ["request" if box1 is not None else "full_image", "request" if box2 is not None else "full_image"]
        if req.stream is not None and (box1 is None or box2 is None):
            tracked = self.streams.boxes(req.stream)
            if tracked is not None:
                if box1 is None:
                    box1, sources[0] = tracked[0], "stream"
                if box2 is None:
                    box2, sources[1] = tracked[1], "stream"
        # The engine's own box rule, checked here so a bad box is refused before it is queued.
        box1 = check_box(box1, *image1.shape[:2], p + "box1")
        box2 = check_box(box2, *image2.shape[:2], p + "box2")
        pair = PairInput(image1=image1, image2=image2, box1=box1, box2=box2, left=req.hand == "left",
                         hand_scale_mm=req.hand_scale_mm)
        return pair, (sources[0], sources[1]), image1.shape[:2], image2.shape[:2]

    async def pose(self, requests: list[PoseRequest]) -> list[PoseResponse]:
        """Answer pairs (all or none: a bad pair refuses the call before any is queued)."""
        t0 = time.perf_counter()
        engine = self.registry.engine  # this request's engine, whatever is activated meanwhile
        if engine is None:
            raise ServiceError(503, "no_active_bundle",
                               "no bundle is active; upload and activate one (POST /v1/bundles)")
        with self.batcher.arriving(len(requests)):  # a batch forming now waits for these
            prepared = [await run_in_threadpool(self._prepare, r) for r in requests]
        decode_ms = (time.perf_counter() - t0) * 1000.0 / len(requests)
        try:
            results = await self.batcher.submit_many(engine.predict, [p[0] for p in prepared])
        except Overloaded as exc:
            raise ServiceError(503, "overloaded", f"busy: {exc}; retry after the Retry-After seconds",
                               headers={"Retry-After": str(self.retry_after_s)}) from exc
        answers = []
        layout = engine.manifest.layout
        for req, (pair, sources, shape1, shape2), (out, info) in zip(requests, prepared, results):
            out: PairOutput
            # A pair without a hand in both views says nothing of the cameras (the layout alarm)
            # and is no pair to adapt on (recent pairs); a stream that lost the hand is forgotten,
            # so its next request falls back to its own boxes or the whole image.
            if out.hand_found:
                for observe in self.observers:
                    observe(pair, out)
            if req.stream is not None:
                if out.hand_found:
                    self.streams.record(req.stream, out.view1.uv, out.view2.uv, shape1, shape2)
                else:
                    self.streams.forget(req.stream)
            disagreement = float(out.disagreement_deg)
            answers.append(PoseResponse(
                bundle_id=out.bundle_id, layout=layout, hand=req.hand,
                view1=_view(out.view1, sources[0]), view2=_view(out.view2, sources[1]), hand_found=out.hand_found,
                fused=FusedPose(view1_mm=out.fused1.tolist(), view2_mm=out.fused2.tolist()),
                disagreement_deg=disagreement if math.isfinite(disagreement) else None,
                stream=req.stream,
                timings=Timings(decode_ms=decode_ms, queue_ms=info.queue_ms, inference_ms=info.inference_ms,
                                batch_size=info.batch_size, total_ms=(time.perf_counter() - t0) * 1000.0)))
        return answers
