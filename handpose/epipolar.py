"""Epipolar consistency of 2D joint peaks under a known rotation (numpy only): the layout
alarm (service) and the label-free check (adapter) share these.

Convention: x2 = R @ x1 + t (view-1 camera coordinates to view-2), t a unit direction (the
scale is unknown and irrelevant here); pixels are full-image px, pinhole, pixel-centre
convention (map crop px back with `handpose.crop.crop_to_full`).
"""

from __future__ import annotations

import numpy as np

from handpose.rotation import sampson_distance


def bearings(uv: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Pixels (P, 2) -> unit viewing directions (P, 3) in the camera frame, intrinsics k (3, 3)."""
    uv = np.asarray(uv, dtype=np.float64)
    h = np.concatenate([uv, np.ones((len(uv), 1))], -1) @ np.linalg.inv(np.asarray(k, float)).T
    return h / np.linalg.norm(h, axis=-1, keepdims=True)


def translation_given_rotation(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                               r: np.ndarray) -> np.ndarray:
    """Translation direction t (3,), unit, from correspondences uv1, uv2 (P, 2) px and R:
    b2 . (t x R b1) = t . (R b1 x b2) = 0 for each, so t is the least singular vector of the
    stacked cross products. Its sign is left open: the epipolar error is even in t."""
    a = np.cross(bearings(uv1, k1) @ np.asarray(r, float).T, bearings(uv2, k2))
    return np.linalg.svd(a, full_matrices=False)[2][-1]


def epipolar_errors(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                    r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Absolute Sampson distances (P,) px of correspondences uv1, uv2 (P, 2) px under
    x2 = R @ x1 + t with intrinsics k1, k2 (3, 3): F = K2^-T [t]x R K1^-1."""
    t = np.asarray(t, dtype=np.float64)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    f = np.linalg.inv(np.asarray(k2, float)).T @ tx @ np.asarray(r, float) @ np.linalg.inv(np.asarray(k1, float))
    return np.abs(sampson_distance(f, np.asarray(uv1, float), np.asarray(uv2, float)))
