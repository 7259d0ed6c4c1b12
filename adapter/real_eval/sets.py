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
    Optional: uv {c: (F_c, 21, 2) full-image px} the set's 2D labels (NaN where a joint has
    none), None for a set without 2D; left {c: (F_c,) bool} a left hand (the networks see it
    mirrored and mirror their output back), None for right hands only."""

    name: str
    views: tuple[str, ...]
    frames: dict[int, np.ndarray]
    crops: dict[int, tuple[np.ndarray, np.ndarray]]
    reference: dict[int, np.ndarray]
    K: np.ndarray
    pair_rotations: dict[tuple[int, int], np.ndarray]
    uv: dict[int, np.ndarray] | None = None
    left: dict[int, np.ndarray] | None = None

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        return tuple(self.pair_rotations)

    def common_frames(self, a: int, b: int) -> np.ndarray:
        """The frames both views hold, ascending. (N,) int"""
        return np.intersect1d(self.frames[a], self.frames[b])

    def reference_at(self, c: int, frames: np.ndarray) -> np.ndarray:
        """View c's reference at some of its frames. (N, 21, 3) mm"""
        return self.reference[c][np.searchsorted(self.frames[c], frames)]


def frames_subsets(train_frames: tuple[int, int], frames: np.ndarray) -> dict[str, np.ndarray]:
    """frames (N,) split by a training block [first, end): all, held_out (outside), trained."""
    inside = (frames >= train_frames[0]) & (frames < train_frames[1])
    return {"all": frames, "held_out": frames[~inside], "trained": frames[inside]}
