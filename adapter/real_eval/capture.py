"""The real 4-camera capture of ../shared (adapter.data.real_pairs) as a `RealSet`, and
MediaPipe Hands' own predictions on it.

Every view's frames are those with a detector box (MediaPipe's 2D), a JPEG and a valid
triangulated reference; the crops are cut around those boxes (adapter.data.real_pairs.
crop_frame) for every method alike. The reference is MediaPipe's 2D triangulated over the
four calibrated cameras: it flatters MediaPipe.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adapter.data.real_pairs import (
    Capture,
    Reference,
    available_frames,
    crop_frame,
    images_dir,
    load_capture,
    mediapipe_world,
    triangulated_reference,
)
from adapter.real_eval.sets import RealSet

PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
TRAIN_FRAMES = (0, 60)  # the distillation's default block; the rest of frames 0-99 is held out


def capture_set(capture: Capture, ref: Reference, root: str | Path) -> RealSet:
    """The capture's views as a RealSet: per camera c the frames with a detector box, an image
    under `root` and a valid reference, their crops and affines, the reference there and, as
    its 2D labels (uv), the reference reprojected into the camera; the six pairs with their
    calibrated R."""
    frames = {c: np.array([f for f in available_frames(capture, root, c) if ref.valid[f]])
              for c in range(len(capture.cams))}
    crops = {}
    for c, fr in frames.items():
        cut = [crop_frame(capture, root, c, int(f)) for f in fr]
        crops[c] = (np.stack([x[0] for x in cut]), np.stack([x[1] for x in cut]))
    reference = {c: ref.joints[c, fr] for c, fr in frames.items()}
    proj = {c: r @ capture.K[c].T for c, r in reference.items()}
    return RealSet(name="capture", views=tuple(capture.cams), frames=frames, crops=crops,
                   reference=reference, K=capture.K,
                   pair_rotations={(a, b): capture.pair_rotation(a, b) for a, b in PAIRS},
                   uv={c: p[..., :2] / p[..., 2:] for c, p in proj.items()})


def load_capture_set() -> tuple[Capture, Reference, RealSet]:
    """The shared capture, its triangulated reference and its RealSet (DataError when absent)."""
    capture = load_capture()
    ref = triangulated_reference(capture)
    return capture, ref, capture_set(capture, ref, images_dir())


def mediapipe_predictions(capture: Capture, frames: dict[int, np.ndarray]) -> dict:
    """MediaPipe Hands' world landmarks (its 3D) and 2D landmarks on the same frames, in the
    form of predict.model_predictions (no confidence, no rotation)."""
    out = {}
    for c, fr in frames.items():
        mf, world = mediapipe_world(capture.path, c)
        idx = np.searchsorted(mf, fr)
        if not np.array_equal(mf[np.minimum(idx, len(mf) - 1)], fr):
            raise ValueError(f"MediaPipe has no world landmarks for some frames of camera {c}")
        out[c] = {"frames": fr, "joints": world[idx], "conf": None, "uv": capture.uv[c, fr]}
    return {"cams": out, "rotation": None}


def mediapipe_fused_predictions(capture: Capture, frames: dict[int, np.ndarray],
                                train_frames: tuple[int, int]) -> dict:
    """The distillation's 'fused' 3D labels as a prediction (adapter.distill): each camera's
    MediaPipe world landmarks averaged with the other cameras' rotated by R estimated from
    MediaPipe's predictions on the training frames (no calibration), on every frame."""
    from adapter.distill import fuse_views, rotate_into, teacher_rotations

    cams = tuple(sorted(frames))
    world = {c: mediapipe_world(capture.path, c) for c in cams}
    rot = teacher_rotations({c: (w[0][(w[0] >= train_frames[0]) & (w[0] < train_frames[1])],
                                 w[1][(w[0] >= train_frames[0]) & (w[0] < train_frames[1])]) for c, w in world.items()},
                            capture.uv, capture.K, cams, np.arange(*train_frames), "estimated")
    out = {}
    for c, fr in frames.items():
        joints = []
        for f in fr:
            own = world[c][1][np.searchsorted(world[c][0], f)]
            others = [rotate_into(world[o][1][np.searchsorted(world[o][0], f)], rot, o, c)
                      for o in cams if o != c and f in world[o][0]]
            joints.append(fuse_views(own, others))
        out[c] = {"frames": fr, "joints": np.stack(joints), "conf": None, "uv": capture.uv[c, fr]}
    return {"cams": out, "rotation": None}
