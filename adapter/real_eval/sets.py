"""What a real evaluation set yields: the one seam a new set plugs into.

A set has views (cameras) c = 0 .. C-1; each view has the frames it holds a crop of, those
crops cut as every method gets them (one box rule for all), their affines and the 3D
reference of each of those frames in that view's camera frame; the set has the views'
intrinsics and the pairs of views it scores as pairs, each with its calibrated R. The
predictions (`predict`) are made on `crops`, the rows (`rows`) score them against `reference`.

A new set plugs in beside the capture (capture.py) with a loader of its own that returns a
RealSet; everything after it is shared:

    s = my_set()                                    # -> RealSet
    methods = {"shipped real": predict.model_predictions(path, s)}
    rows.camera_table(s, methods)                   # Mono per view
    rows.pair_table(s, a, b, methods)               # Mono-M / Dual-M per pair, where it has pairs
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RealSet:
    """One real evaluation set.

    name: what the tables call it; views (C,) camera names; frames {c: (F_c,) int, ascending};
    crops {c: ((F_c, 128, 128, 3) uint8 RGB, (F_c, 2, 3) affines full-image px -> crop px)};
    reference {c: (F_c, 21, 3) mm in camera c's frame}; K (C, 3, 3) px; pair_rotations
    {(a, b): (3, 3) calibrated, x_b = R @ x_a} (empty for a set of single views).

    Optional (their defaults keep the capture's RealSet as it was):
    uv {c: (F_c, 21, 2) full-image px}: the set's 2D labels, NaN where a joint is not labelled.
    None: the set's 2D is its 3D reference projected with K (`uv_at`).
    left {c: (F_c,) bool}: the frames showing a left hand. Crops, affines and reference are never
    mirrored here; the networks see a left hand mirrored and mirror their output back
    (predict.model_predictions, adapter.predict.predict_crops). None: every hand is a right hand.
    people: how many different people the set shows (0: not known).
    A set labelled in 2D only has a reference of NaN (and K NaN where its source gives no
    intrinsics): `has_3d` is False, and the scorer gives its 2D error only (no Mono-M, Dual-M)."""

    name: str
    views: tuple[str, ...]
    frames: dict[int, np.ndarray]
    crops: dict[int, tuple[np.ndarray, np.ndarray]]
    reference: dict[int, np.ndarray]
    K: np.ndarray
    pair_rotations: dict[tuple[int, int], np.ndarray]
    uv: dict[int, np.ndarray] | None = None
    left: dict[int, np.ndarray] | None = None
    people: int = 0

    @property
    def has_3d(self) -> bool:
        """The set has 3D labels: some reference joint is finite (a 2D-only set's is all NaN)."""
        return any(np.isfinite(r).any() for r in self.reference.values())

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        return tuple(self.pair_rotations)

    def common_frames(self, a: int, b: int) -> np.ndarray:
        """The frames both views hold, ascending. (N,) int"""
        return np.intersect1d(self.frames[a], self.frames[b])

    def reference_at(self, c: int, frames: np.ndarray) -> np.ndarray:
        """View c's reference at some of its frames. (N, 21, 3) mm"""
        return self.reference[c][np.searchsorted(self.frames[c], frames)]

    def left_at(self, c: int, frames: np.ndarray | None = None) -> np.ndarray:
        """View c's left-hand flags at some of its frames (default all). (N,) bool"""
        frames = self.frames[c] if frames is None else np.asarray(frames)
        if self.left is None:
            return np.zeros(len(frames), dtype=bool)
        return self.left[c][np.searchsorted(self.frames[c], frames)]

    def uv_at(self, c: int, frames: np.ndarray | None = None) -> np.ndarray:
        """View c's 2D reference at some of its frames (default all): the labels' 2D where the set
        has them, else the 3D reference projected with K[c]. (N, 21, 2) full-image px"""
        frames = self.frames[c] if frames is None else np.asarray(frames)
        if self.uv is not None:
            return self.uv[c][np.searchsorted(self.frames[c], frames)]
        proj = self.reference_at(c, frames) @ np.asarray(self.K[c], dtype=np.float64).T
        return proj[..., :2] / proj[..., 2:]


def frames_subsets(train_frames: tuple[int, int], frames: np.ndarray) -> dict[str, np.ndarray]:
    """frames (N,) split by a training block [first, end): all, held_out (outside), trained."""
    inside = (frames >= train_frames[0]) & (frames < train_frames[1])
    return {"all": frames, "held_out": frames[~inside], "trained": frames[inside]}
