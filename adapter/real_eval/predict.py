"""One checkpoint's predictions on a set's crops, in the form every row reads:
{"cams": {c: {frames (F_c,), joints (F_c, 21, 3) mm wrist-aligned, conf (F_c, 21) or None,
uv (F_c, 21, 2) full-image px}}, "rotation": (3, 3) learned R or None}.

A left hand of the set (RealSet.left) is mirrored before the network and its output mirrored
back; a checkpoint trained on ray-frame joints (adapter.checkpoint.trained_frame 'ray') has
its joints rotated to the camera frame with each crop's box and the view's K."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from adapter.paths import REPO_ROOT
from adapter.real_eval.models import PREDICTIONS_DIR
from adapter.real_eval.sets import RealSet

_KEYS = ("frames", "joints", "conf", "uv")


def model_predictions(path: str | Path, s: RealSet, views: Iterable[int] | None = None,
                      cache_dir: Path = PREDICTIONS_DIR) -> dict:
    """One checkpoint on the crops of `views` (default: all) of a set, plus its learned R if it
    has one. Cached in `cache_dir` by the checkpoint's and the crops' SHA-256 (and the set's
    left flags and the ray frame where they apply); a relative path is taken from the
    repository root."""
    import torch

    from adapter.checkpoint import file_sha256, load_checkpoint, trained_frame
    from adapter.predict import predict_crops
    from handpose.crop import crop_ray_rotation, crop_to_full, ray_to_camera

    views = list(s.frames) if views is None else list(views)
    path = REPO_ROOT / path if not Path(path).is_absolute() else Path(path)
    model, payload = load_checkpoint(path)
    ray = trained_frame(payload) == "ray"
    left = {c: s.left_at(c) for c in views}
    h = hashlib.sha256(file_sha256(path).encode())
    for c in sorted(views):
        h.update(s.crops[c][0].tobytes())
        if left[c].any():
            h.update(b"left" + left[c].tobytes())
    if ray:
        h.update(b"ray" + s.K.tobytes())
    cache = Path(cache_dir) / f"{h.hexdigest()[:20]}.npz"
    r = payload.get("rotation")
    rotation = None if r is None else np.asarray(r, dtype=np.float64)
    if cache.is_file():
        with np.load(cache) as z:
            return {"cams": {c: {k: z[f"{c}_{k}"] for k in _KEYS} for c in views}, "rotation": rotation}
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    bone = float(payload.get("reference_bone_mm", 80.0))
    out = {}
    for c in views:
        im, aff = s.crops[c]
        preds = [predict_crops(model, im[i:i + 64], left[c][i:i + 64], bone_mm=bone) for i in range(0, len(im), 64)]
        joints = np.concatenate([q.joints for q in preds])
        if ray and np.isfinite(s.K[c]).all():  # a view without intrinsics (2D-only set) stays in the ray frame
            joints = ray_to_camera(joints, crop_ray_rotation(s.K[c], crop_boxes(aff)))
        conf = np.concatenate([q.confidence for q in preds])
        uv = crop_to_full(np.concatenate([q.uv for q in preds]), aff)
        out[c] = {"frames": s.frames[c], "joints": joints, "conf": conf, "uv": uv}
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **{f"{c}_{k}": v for c, d in out.items() for k, v in d.items()})
    return {"cams": out, "rotation": rotation}


def crop_boxes(affines: np.ndarray, size: int = 128) -> np.ndarray:
    """The boxes (N, 4) x0, y0, x1, y1 full-image px that affines (N, 2, 3) full -> crop px
    crop (handpose.crop.box_to_affine inverted: the crop's edges -0.5, size - 0.5)."""
    from handpose.crop import crop_to_full

    corners = crop_to_full(np.broadcast_to(np.array([[-0.5, -0.5], [size - 0.5, size - 0.5]]),
                                           (len(affines), 2, 2)), affines)
    return corners.reshape(len(affines), 4)


def select(pred: dict, frames: np.ndarray) -> dict:
    """One view's prediction ({frames, joints, conf, uv}) at some of its frames (N,)."""
    idx = np.searchsorted(pred["frames"], frames)
    return {k: (v if v is None or k == "frames" else v[idx]) for k, v in pred.items()} | {"frames": frames}
