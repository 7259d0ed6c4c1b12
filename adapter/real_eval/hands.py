"""What the independent real evaluation sets carried in assets/real_eval share: labelled hands
-> a RealSet, cut by the one box rule of every set (registry.label_crops). Their loaders
(interhand.py, coco2d.py) are registered, with their roles, in registry.py.

A labelled hand (`Hand`) is one hand in one image: its 2D labels in full-image px (NaN where a
joint is not labelled), its 3D labels in that image's camera frame in mm (or none), the
camera's intrinsics (or none) and its side. Each image is one view of the set (each image of
these sets comes from another camera, or its camera is not known); the hands of one image are
that view's frames 0, 1, ...

Crops: square, `BOX_MARGIN` (1.375) x the larger extent of the hand's labelled 2D, cut to
128 x 128 RGB (registry.label_crops, registry.hand_box), the rule adapter.data.real_pairs
applies to the capture. Left hands are kept as they are (RealSet.left says which); the
predictor mirrors them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapter.data.loading import DataError, read_image
from adapter.data.real_pairs import BOX_MARGIN
from adapter.paths import ASSETS_DIR
from adapter.real_eval.registry import label_crops
from adapter.real_eval.sets import RealSet
from handpose.skeleton import NUM_JOINTS

REAL_EVAL_DIR = ASSETS_DIR / "real_eval"
MIN_LABELLED = 11  # a hand with fewer labelled joints is left out (no extent to box, nothing to score)


@dataclass(frozen=True)
class Hand:
    """One labelled hand. image: its file; view: the view's name (one image, one view);
    uv (21, 2) full-image px, NaN where not labelled; joints (21, 3) mm in the image's camera
    frame, or None (2D labels only); K (3, 3) px or None; left: a left hand."""

    image: Path
    view: str
    uv: np.ndarray
    joints: np.ndarray | None
    K: np.ndarray | None
    left: bool


def build_set(name: str, hands: list[Hand], people: int, margin: float = BOX_MARGIN) -> RealSet:
    """A RealSet of single views from labelled hands: one view per image (in the order the
    images first appear), that image's hands its frames 0..; crops cut by registry.label_crops
    around the labels' 2D; the reference the hands' 3D (all NaN when no hand has 3D: `has_3d`
    False), the labels' 2D in `uv`, the sides in `left`; K per view (NaN where not known); no
    pairs."""
    if not hands:
        raise DataError(f"{name}: no labelled hand")
    views: list[str] = []
    for h in hands:
        if h.view not in views:
            views.append(h.view)
    has_3d = all(h.joints is not None for h in hands)
    if not has_3d and any(h.joints is not None for h in hands):
        raise ValueError(f"{name}: some hands have 3D labels and some not")
    frames, crops, reference, uv, left = {}, {}, {}, {}, {}
    K = np.full((len(views), 3, 3), np.nan)
    for c, v in enumerate(views):
        mine = [h for h in hands if h.view == v]
        image = read_image(mine[0].image, gray_ok=False)
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        frames[c] = np.arange(len(mine), dtype=np.int64)
        uv[c] = np.stack([np.asarray(h.uv, dtype=np.float64) for h in mine])
        crops[c] = label_crops([image] * len(mine), uv[c], margin)
        reference[c] = (np.stack([np.asarray(h.joints, dtype=np.float64) for h in mine]) if has_3d
                        else np.full((len(mine), NUM_JOINTS, 3), np.nan))
        left[c] = np.array([h.left for h in mine], dtype=bool)
        if mine[0].K is not None:
            K[c] = mine[0].K
    return RealSet(name=name, views=tuple(views), frames=frames, crops=crops, reference=reference, K=K,
                   pair_rotations={}, left=left, uv=uv, people=people)


def coco_keypoints(flat: list[float]) -> np.ndarray:
    """COCO-style keypoints [x, y, v] x 21 -> (21, 2) px, NaN where v == 0 (not labelled)."""
    k = np.asarray(flat, dtype=np.float64).reshape(NUM_JOINTS, 3)
    uv = k[:, :2].copy()
    uv[k[:, 2] <= 0] = np.nan
    return uv


def enough_labels(uv: np.ndarray) -> bool:
    """At least MIN_LABELLED joints of (21, 2) px are labelled."""
    return int(np.isfinite(np.asarray(uv)).all(1).sum()) >= MIN_LABELLED
