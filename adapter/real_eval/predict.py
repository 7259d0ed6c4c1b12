"""One checkpoint's predictions on a set's crops, in the form every row reads:
{"cams": {c: {frames (F_c,), joints (F_c, 21, 3) mm wrist-aligned, conf (F_c, 21) or None,
uv (F_c, 21, 2) full-image px}}, "rotation": (3, 3) learned R or None}."""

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
    has one. A set's left hands (`RealSet.left`) are mirrored before the network and back. Cached
    in `cache_dir` by the checkpoint's and the crops' SHA-256; a relative path is taken from the
    repository root."""
    import torch

    from adapter.checkpoint import file_sha256, load_checkpoint
    from adapter.predict import predict_crops
    from handpose.crop import crop_to_full

    views = list(s.frames) if views is None else list(views)
    path = REPO_ROOT / path if not Path(path).is_absolute() else Path(path)
    h = hashlib.sha256(file_sha256(path).encode())
    for c in sorted(views):
        h.update(s.crops[c][0].tobytes())
        if s.left is not None:  # left hands are mirrored by predict_crops: part of what is predicted
            h.update(s.left_at(c).tobytes())
    cache = Path(cache_dir) / f"{h.hexdigest()[:20]}.npz"
    model, payload = load_checkpoint(path)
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
        left = s.left_at(c)
        preds = [predict_crops(model, im[i:i + 64], left=left[i:i + 64], bone_mm=bone) for i in range(0, len(im), 64)]
        joints = np.concatenate([q.joints for q in preds])
        conf = np.concatenate([q.confidence for q in preds])
        uv = crop_to_full(np.concatenate([q.uv for q in preds]), aff)
        out[c] = {"frames": s.frames[c], "joints": joints, "conf": conf, "uv": uv}
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **{f"{c}_{k}": v for c, d in out.items() for k, v in d.items()})
    return {"cams": out, "rotation": rotation}


def select(pred: dict, frames: np.ndarray) -> dict:
    """One view's prediction ({frames, joints, conf, uv}) at some of its frames (N,)."""
    idx = np.searchsorted(pred["frames"], frames)
    return {k: (v if v is None or k == "frames" else v[idx]) for k, v in pred.items()} | {"frames": frames}
