"""Scored beside the capture, for the same checkpoints: the real STB pair (independent
labels) and the synthetic test splits (does real-image training cost synthetic accuracy?)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from adapter.paths import REPO_ROOT
from adapter.real_eval.models import PREDICTIONS_DIR
from adapter.real_eval.sets import RealSet

SYNTH_TEST = REPO_ROOT / "data"  # headset test splits h1, h2 (or source/test), when generated


def stb_row(path: str | Path) -> dict:
    """One checkpoint on the real STB pair (assets/stb, frame 0, STB's own labels; adapter.demo's
    crops and scoring): mean joint error of the left view, the right view and their fusion, mm."""
    from adapter.checkpoint import load_checkpoint
    from adapter.demo import predict_stb, stb_crops
    from adapter.paths import STB_DIR
    from handpose.metrics import joint_errors
    from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM

    model, payload = load_checkpoint(path)
    crops, truth = stb_crops(STB_DIR)
    pred, fused = predict_stb(model, crops, float(payload.get("reference_bone_mm", DEFAULT_REFERENCE_BONE_MM)))
    return {k: float(joint_errors(j, truth).mean()) for k, j in
            (("left", pred.joints[0]), ("right", pred.joints[1]), ("fused", fused))}


def synthetic_splits(limit: int, data: Path = SYNTH_TEST) -> list[tuple[str, str]]:
    """The synthetic test splits there are: (root, split) of the headsets h1, h2, else the
    source domain's test split; none when `limit` is 0."""
    from adapter.data.datasets import DataError, load_annotations

    def ready(root: Path) -> bool:
        try:
            return len(load_annotations(root, "test")["image"]) > 0
        except (DataError, OSError, KeyError):
            return False

    found = [(str(data / h), "test") for h in ("h1", "h2") if ready(data / h)]
    if not found and ready(data / "source"):
        found = [(str(data / "source"), "test")]
    return found if limit else []


def synthetic_row(path: str | Path, root: str, split: str, limit: int,
                  cache_dir: Path = PREDICTIONS_DIR) -> dict:
    """One checkpoint's Mono (mean joint error, mm, scale-aligned) on the first `limit` crops
    of a synthetic test split (every camera pooled; left hands mirrored, as in pre-training).
    Cached in `cache_dir` by the checkpoint's SHA-256, the split and the count."""
    from adapter.checkpoint import file_sha256, load_checkpoint
    from adapter.data.datasets import SingleViewDataset
    from adapter.predict import predict_crops
    from handpose.metrics import joint_errors

    ds = SingleViewDataset(root, split, mirror_left=True)
    n = min(limit, len(ds))
    key = hashlib.sha256(f"{file_sha256(path)} {Path(root).resolve()} {split} {n} {len(ds)}".encode()).hexdigest()[:20]
    cache = Path(cache_dir) / f"synthetic_{key}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    items = [ds[i] for i in range(n)]
    crops = np.stack([np.round((np.asarray(it["image"]).transpose(1, 2, 0) + 0.5) * 255.0).astype(np.uint8)
                      for it in items])
    gt = np.stack([np.asarray(it["joints"], dtype=np.float64) for it in items])
    model, payload = load_checkpoint(path)
    bone = float(payload.get("reference_bone_mm", 80.0))
    joints = np.concatenate([predict_crops(model, crops[i:i + 64], bone_mm=bone).joints for i in range(0, n, 64)])
    row = {"crops": int(n), "mono": float(joint_errors(joints, gt).mean())}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(row))
    return row


def stb_set(stb: Path | None = None) -> RealSet:
    """The real STB pair (assets/stb, frame 0, a left hand) as a RealSet: views left / right of
    the rectified Bumblebee2 pair (R = identity, the right camera `baseline` mm along x), STB's
    own 3D labels as the reference (mm, each camera's frame), their projections as the 2D
    labels, crops by registry.label_crops' rule (the capture's margin around the 2D labels),
    left flags set."""
    import cv2

    from adapter.demo import STB_IMAGES, stb_frame0
    from adapter.paths import STB_DIR
    from adapter.real_eval.registry import label_crops

    stb = Path(stb) if stb is not None else STB_DIR
    cam = json.loads((stb / "camera_params.json").read_text())["BB2Stereo"]
    K = np.array([[cam["fx"], 0.0, cam["tx"]], [0.0, cam["fy"], cam["ty"]], [0.0, 0.0, 1.0]])
    truth = stb_frame0(stb)[1]
    reference = {0: truth[None], 1: (truth - np.array([cam["baseline"], 0.0, 0.0]))[None]}
    crops, uv = {}, {}
    for c, name in enumerate(STB_IMAGES):
        image = cv2.imread(str(stb / name), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read {stb / name}")
        proj = reference[c] @ K.T
        uv[c] = proj[..., :2] / proj[..., 2:]
        crops[c] = label_crops([cv2.cvtColor(image, cv2.COLOR_BGR2RGB)], uv[c])
    return RealSet(name="stb", views=("left", "right"), frames={0: np.array([0]), 1: np.array([0])}, crops=crops,
                   reference=reference, K=np.stack([K, K]), pair_rotations={(0, 1): np.eye(3)}, uv=uv,
                   left={0: np.array([True]), 1: np.array([True])})
