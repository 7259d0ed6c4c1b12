"""The ONNX Runtime engine: runs a model bundle (handpose/bundle.py) on image pairs.

numpy + OpenCV + onnxruntime only: no torch, no FastAPI (tests/project/test_boundaries.py).

    engine = Engine.load("models/bundles/<id>")
    [out] = engine.predict([PairInput(image1, image2, box1, box2, left=False)])
    out.fused1          # (21, 3) mm, wrist-aligned, view 1's camera frame

Pre-processing: decode (PNG/JPEG bytes -> RGB uint8), an optional box per view in the
original image (none: the centred square around the whole image, handpose.crop.full_image_box),
the project's crop transform to 128x128, gray to 3 channels, a left hand mirrored, pixel /
255 - 0.5. One batched ONNX Runtime call for all pairs. Post-processing is handpose.pose's
(the torch path's too): mm from the hand scale, un-mirroring, 2D peaks back to original
image pixels. Each view also gets `quality` / `hand_found`, the bundle's hand-presence rule
(handpose.presence, from the manifest) on the graph's own outputs.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handpose.bundle import BundleError, Manifest, verify_bundle
from handpose.crop import INPUT_SIZE, crop_image, full_image_box, normalise_image
from handpose.pose import disagreement_deg, postprocess_fused, postprocess_view
from service.domain import DomainError

IMAGE_CODES = ("image_undecodable", "image_empty", "image_too_large", "image_too_small", "box_invalid",
               "box_outside_image", "box_too_small")
# Below these the crop is an upsampled blur the network answers anyway (a 1x1 PNG got 21
# joints): refused. Sides in px of the image as sent / of the box in that image.
MIN_IMAGE_SIDE = 32
MIN_BOX_SIDE = 16


class ImageError(DomainError, ValueError):
    """Bad input image or box. `code` is machine-readable (IMAGE_CODES); `field` names the
    request field (view1 / view2 / box1 / box2) when known."""


def _header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding, None if not found. Lets an
    oversized image be refused before its pixels are allocated."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = struct.unpack(">H", data[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return int(w), int(h)
            i += 2 + length
    return None


def decode_image(data: bytes, max_pixels: int = 4096 * 4096, field: str | None = None) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB (gray decoded as 3 channels, alpha dropped,
    16-bit reduced to 8). Raises ImageError: image_empty, image_too_large, image_undecodable."""
    import cv2

    what = field or "image"
    if not data:
        raise ImageError("image_empty", f"{what}: empty upload (0 bytes)", field)
    size = _header_size(bytes(data[:65536]))
    if size is not None and size[0] * size[1] > max_pixels:
        raise ImageError("image_too_large", f"{what}: {size[0]}x{size[1]} px is more than {max_pixels} pixels; "
                         "send a smaller image or a crop", field)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise ImageError("image_undecodable", f"{what}: not a decodable PNG or JPEG image", field)
    if image.shape[0] * image.shape[1] > max_pixels:
        raise ImageError("image_too_large", f"{what}: {image.shape[1]}x{image.shape[0]} px is more than "
                         f"{max_pixels} pixels", field)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ImageError("image_undecodable", f"{what}: unsupported pixel type {image.dtype}", field)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=-1)
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=-1)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class EngineOptions:
    """ONNX Runtime session settings, chosen by bench/bench_inference.py (figures in
    bench/results/inference_quiet.json and, with other work on the cores,
    inference_light_rerun.json; docs/bundles.md): full graph optimisation (ORT_ENABLE_ALL),
    sequential execution (the graph is one chain of convolutions, inter-op parallelism only adds
    hand-offs), ORT's default thread count (one per core) on quiet cores. On cores shared with
    other work fewer threads can be faster: set intra_op_threads to the cores the engine really
    has."""

    intra_op_threads: int | None = None
    inter_op_threads: int | None = None
    graph_optimization: str = "all"        # "disable" | "basic" | "extended" | "all"
    execution_mode: str = "sequential"     # "sequential" | "parallel"

    def session_options(self):
        import onnxruntime as ort

        so = ort.SessionOptions()
        levels = {"disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                  "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
        modes = {"sequential": ort.ExecutionMode.ORT_SEQUENTIAL, "parallel": ort.ExecutionMode.ORT_PARALLEL}
        if self.graph_optimization not in levels:
            raise ValueError(f"graph_optimization must be one of {list(levels)}, got {self.graph_optimization!r}")
        if self.execution_mode not in modes:
            raise ValueError(f"execution_mode must be one of {list(modes)}, got {self.execution_mode!r}")
        so.graph_optimization_level = levels[self.graph_optimization]
        so.execution_mode = modes[self.execution_mode]
        if self.intra_op_threads is not None:
            so.intra_op_num_threads = int(self.intra_op_threads)
        if self.inter_op_threads is not None:
            so.inter_op_num_threads = int(self.inter_op_threads)
        return so


@dataclass(frozen=True)
class PairInput:
    """One pair to predict. image1, image2: (H, W, 3) uint8 RGB or (H, W) gray, a full image
    or a crop; box1, box2: (x0, y0, x1, y1) px in that image (None: the whole image); left:
    a left hand (mirrored before the net, outputs un-mirrored); hand_scale_mm: the wrist ->
    middle-MCP bone in mm (None: the bundle's reference_bone_mm)."""

    image1: np.ndarray
    image2: np.ndarray
    box1: np.ndarray | None = None
    box2: np.ndarray | None = None
    left: bool = False
    hand_scale_mm: float | None = None


@dataclass(frozen=True)
class ViewOutput:
    """joints_mm (21, 3) mm, wrist-aligned, this camera's frame; uv (21, 2) px in this view's
    original image; confidence (21,) heatmap maxima in [0, 1]; box (4,) the box used, image
    px; crop_affine (2, 3) full image px -> crop px; quality: the bundle's hand-presence
    statistic (handpose.presence, log-odds of a hand); hand_found: quality >= its threshold."""

    joints_mm: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    box: np.ndarray
    crop_affine: np.ndarray
    quality: float
    hand_found: bool


@dataclass(frozen=True)
class PairOutput:
    """view1, view2; fused1, fused2 (21, 3) mm in view 1's / view 2's frame (the graph's fused
    output, un-mirrored, scaled); disagreement_deg: the angle between Kabsch(view 1 joints,
    view 2 joints) and the bundle's R; bundle_id."""

    view1: ViewOutput
    view2: ViewOutput
    fused1: np.ndarray
    fused2: np.ndarray
    disagreement_deg: float
    bundle_id: str

    @property
    def hand_found(self) -> bool:
        """Both views show a hand: only then are the fused joints and the disagreement about
        one (they are computed either way)."""
        return self.view1.hand_found and self.view2.hand_found


def check_image_side(height: int, width: int, field: str) -> None:
    """Raise ImageError image_too_small for an image under MIN_IMAGE_SIDE px on a side (the
    pose path's rule; decode_image itself decodes any size)."""
    if min(height, width) < MIN_IMAGE_SIDE:
        raise ImageError("image_too_small", f"{field}: {width}x{height} px; at least {MIN_IMAGE_SIDE} px a side "
                         "is needed to show a hand", field)


def _check_image(image: np.ndarray, field: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ImageError("image_undecodable", f"{field}: expected a numpy image, got {type(image).__name__}", field)
    if image.size == 0:
        raise ImageError("image_empty", f"{field}: empty image {image.shape}", field)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        raise ImageError("image_undecodable", f"{field}: expected (H, W) or (H, W, 3) uint8, "
                         f"got {image.shape} {image.dtype}", field)
    check_image_side(image.shape[0], image.shape[1], field)
    return image[..., 0] if image.ndim == 3 and image.shape[2] == 1 else image


def check_box(box: Sequence[float] | np.ndarray | None, height: int, width: int, field: str) -> np.ndarray:
    """A box (x0, y0, x1, y1) px as float64 (4,); None -> the whole image's square. Raises
    ImageError box_invalid (not 4 finite numbers, or x1 <= x0 / y1 <= y0), box_too_small
    (the crop's side, max(x1 - x0, y1 - y0), under MIN_BOX_SIDE px) or box_outside_image
    (no overlap with the image)."""
    if box is None:
        return full_image_box(height, width)
    try:
        b = np.asarray(box, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ImageError("box_invalid", f"{field}: expected 4 numbers x0, y0, x1, y1", field) from None
    if b.shape != (4,) or not np.isfinite(b).all():
        raise ImageError("box_invalid", f"{field}: expected 4 finite numbers x0, y0, x1, y1, got {b.tolist()}", field)
    x0, y0, x1, y1 = b
    if not (x1 > x0 and y1 > y0):
        raise ImageError("box_invalid", f"{field}: x1 > x0 and y1 > y0 required, got {b.tolist()}", field)
    if max(x1 - x0, y1 - y0) < MIN_BOX_SIDE:
        raise ImageError("box_too_small", f"{field}: {b.tolist()} is {x1 - x0:.1f}x{y1 - y0:.1f} px; the crop needs "
                         f"at least {MIN_BOX_SIDE} px a side", field)
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        raise ImageError("box_outside_image", f"{field}: {b.tolist()} does not overlap the {width}x{height} image",
                         field)
    return b


class Engine:
    """A loaded, verified bundle and its ONNX Runtime session. `predict` and `run` may be
    called from several threads (InferenceSession.run is thread-safe); nothing is mutated
    after load."""

    def __init__(self, bundle_dir: Path, manifest: Manifest, session, options: EngineOptions):
        self.bundle_dir = bundle_dir
        self.manifest = manifest
        self.bundle_id = manifest.bundle_id
        self.options = options
        self._session = session
        self._outputs = list(manifest.outputs)
        self.rotation = np.asarray(manifest.rotation, dtype=np.float64)
        self.presence = manifest.presence()  # FALLBACK for a schema-1 bundle (handpose.bundle)

    @classmethod
    def load(cls, bundle_dir: str | Path, options: EngineOptions | None = None) -> Engine:
        """Verify the bundle (schema, every sha256) and open its graph; the graph's input and
        output names must be the manifest's. Raises BundleError naming the file."""
        import onnxruntime as ort

        bundle_dir = Path(bundle_dir)
        options = options or EngineOptions()
        manifest = verify_bundle(bundle_dir)
        model_path = bundle_dir / manifest.model
        data = model_path.read_bytes()
        # The session is built from the bytes just hashed, so a file swapped after
        # verify_bundle's pass cannot slip in.
        import hashlib

        if hashlib.sha256(data).hexdigest() != manifest.files[manifest.model]:
            raise BundleError(f"{model_path}: changed while loading (sha256 differs from the manifest)", model_path)
        try:
            session = ort.InferenceSession(data, sess_options=options.session_options(),
                                           providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own types for a bad graph
            raise BundleError(f"{model_path}: ONNX Runtime cannot load the graph ({str(exc).splitlines()[0]})",
                              model_path) from None
        names_in = [i.name for i in session.get_inputs()]
        names_out = [o.name for o in session.get_outputs()]
        if sorted(names_in) != sorted(manifest.inputs):
            raise BundleError(f"{model_path}: graph inputs {names_in} are not the manifest's {manifest.inputs}",
                              model_path)
        if not set(manifest.outputs) <= set(names_out):
            raise BundleError(f"{model_path}: graph outputs {names_out} lack the manifest's {manifest.outputs}",
                              model_path)
        if manifest.input.get("size", INPUT_SIZE) != INPUT_SIZE:
            raise BundleError(f"{bundle_dir / 'manifest.json'}: input size {manifest.input.get('size')} "
                              f"is not {INPUT_SIZE}", bundle_dir / "manifest.json")
        return cls(bundle_dir, manifest, session, options)

    def run(self, view1: np.ndarray, view2: np.ndarray, mirrored: np.ndarray) -> dict[str, np.ndarray]:
        """ONE ORT call: view1, view2 (N, 3, 128, 128) float32 network crops, mirrored (N,)
        (1 for a mirrored pair) -> {output name: array} in the graph's units (bone units,
        crop px, the frame of the crop the network saw)."""
        v1 = np.ascontiguousarray(view1, dtype=np.float32)
        v2 = np.ascontiguousarray(view2, dtype=np.float32)
        m = np.ascontiguousarray(np.asarray(mirrored).reshape(-1), dtype=np.float32)
        shape = (3, INPUT_SIZE, INPUT_SIZE)
        if v1.ndim != 4 or v1.shape[1:] != shape or v2.shape != v1.shape or m.shape != (v1.shape[0],):
            raise ValueError(f"expected view1, view2 (N, 3, {INPUT_SIZE}, {INPUT_SIZE}) and mirrored (N,), got "
                             f"{v1.shape}, {v2.shape}, {m.shape}")
        values = self._session.run(self._outputs, {"view1": v1, "view2": v2, "mirrored": m})
        return dict(zip(self._outputs, values))

    def preprocess(self, pair: PairInput) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray, np.ndarray]:
        """One pair -> (x1, x2 (3, 128, 128) float32, box1, box2 (4,), affine1, affine2 (2, 3))."""
        out = []
        for k, (image, box) in enumerate(((pair.image1, pair.box1), (pair.image2, pair.box2)), start=1):
            image = _check_image(image, f"view{k}")
            b = check_box(box, image.shape[0], image.shape[1], f"box{k}")
            crop, affine = crop_image(image, b)
            if pair.left:
                crop = crop[:, ::-1]
            out.append((normalise_image(crop), b, affine))
        (x1, b1, a1), (x2, b2, a2) = out
        return x1, x2, b1, b2, a1, a2

    def _scale(self, pair: PairInput) -> float:
        s = self.manifest.reference_bone_mm if pair.hand_scale_mm is None else pair.hand_scale_mm
        if not (isinstance(s, (int, float)) and math.isfinite(s) and s > 0):
            raise ValueError(f"hand_scale_mm must be a positive number of mm, got {pair.hand_scale_mm!r}")
        return float(s)

    def predict(self, pairs: Sequence[PairInput]) -> list[PairOutput]:
        """Crop every pair, one batched run, post-process. Bad input raises ImageError (or
        ValueError for hand_scale_mm) before anything runs."""
        if not pairs:
            return []
        prepped = [self.preprocess(p) for p in pairs]
        scales = np.array([self._scale(p) for p in pairs])
        left = np.array([bool(p.left) for p in pairs])
        x1 = np.stack([p[0] for p in prepped])
        x2 = np.stack([p[1] for p in prepped])
        raw = self.run(x1, x2, left.astype(np.float32))
        return self.postprocess(raw, left, scales, [p[2:] for p in prepped])

    def postprocess(self, raw: dict[str, np.ndarray], left: np.ndarray, scales: np.ndarray,
                    boxes_affines: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> list[PairOutput]:
        """Graph outputs of N pairs -> PairOutputs (handpose.pose, shared with the torch path)."""
        a1 = np.stack([b[2] for b in boxes_affines])
        a2 = np.stack([b[3] for b in boxes_affines])
        v1 = postprocess_view(raw["joints1"], raw["confidence1"], raw["peaks1"], left, scales, a1)
        v2 = postprocess_view(raw["joints2"], raw["confidence2"], raw["peaks2"], left, scales, a2)
        f1 = postprocess_fused(raw["fused1"], left, scales)
        f2 = postprocess_fused(raw["fused2"], left, scales)
        dis = disagreement_deg(v1.joints, v2.joints, self.rotation)
        # Presence from the graph's own units (bone units, before any hand scale).
        q1 = self.presence.quality(raw["confidence1"], raw["joints1"])
        q2 = self.presence.quality(raw["confidence2"], raw["joints2"])
        h1, h2 = self.presence.found(q1), self.presence.found(q2)
        return [PairOutput(ViewOutput(v1.joints[i], v1.uv_full[i], v1.confidence[i], boxes_affines[i][0], a1[i],
                                      float(q1[i]), bool(h1[i])),
                           ViewOutput(v2.joints[i], v2.uv_full[i], v2.confidence[i], boxes_affines[i][1], a2[i],
                                      float(q2[i]), bool(h2[i])),
                           f1[i], f2[i], float(dis[i]), self.bundle_id)
                for i in range(len(boxes_affines))]

    def warmup(self, batch: int = 1) -> None:
        """One run on zero crops, so the first request does not pay ORT's lazy set-up."""
        z = np.zeros((batch, 3, INPUT_SIZE, INPUT_SIZE), np.float32)
        self.run(z, z.copy(), np.zeros(batch, np.float32))
