"""Epipolar geometry of two pinhole views (numpy only): bearings, the fundamental matrix,
Sampson distances, the translation direction given a rotation, and the epipolar errors of
2D joint peaks under a known rotation. The rotation's 2D route (handpose.rotation.route2d,
refine) and the layout alarm (service) and label-free check (adapter) share these.

Convention: x2 = R @ x1 + t (view-1 camera coordinates to view-2), t a unit direction (the
scale is unknown and irrelevant here); pixels are full-image px, pinhole, pixel-centre
convention (map crop px back with `handpose.crop.crop_to_full`).
"""

from __future__ import annotations

import numpy as np


def skew(t: np.ndarray) -> np.ndarray:
    """The cross-product matrix [t]x (3, 3) of t (3,): [t]x @ v = t x v."""
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental(r: np.ndarray, t: np.ndarray, k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
    """F = K2^-T [t]x R K1^-1 (3, 3) for x2 = R x1 + t, intrinsics k1, k2 (3, 3)."""
    return np.linalg.inv(k2).T @ skew(t) @ r @ np.linalg.inv(k1)


def sampson_distance(f: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Signed Sampson distance (first-order geometric error of both points together) of
    correspondences u1, u2 (P, 2) under a fundamental/essential matrix f (3, 3) with
    u2^T f u1 = 0. Units of u (pixels for pixels and F, normalised for E)."""
    h1 = np.concatenate([u1, np.ones((len(u1), 1))], -1)
    h2 = np.concatenate([u2, np.ones((len(u2), 1))], -1)
    fu1 = h1 @ f.T
    ftu2 = h2 @ f
    num = (h2 * fu1).sum(-1)
    den = fu1[:, 0] ** 2 + fu1[:, 1] ** 2 + ftu2[:, 0] ** 2 + ftu2[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def bearings(uv: np.ndarray, k: np.ndarray | None = None) -> np.ndarray:
    """Image points (..., 2) -> unit viewing directions (..., 3) in the camera frame: pixels
    with intrinsics k (3, 3), or normalised coordinates (K^-1 already applied) when k is None."""
    uv = np.asarray(uv, dtype=np.float64)
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)
    if k is not None:
        h = h @ np.linalg.inv(np.asarray(k, float)).T
    return h / np.linalg.norm(h, axis=-1, keepdims=True)


def linear_translation(r: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Translation direction t (3,), unit, given R (3, 3) and bearings b1, b2 (P, 3):
    b2 . (t x R b1) = t . (R b1 x b2) = 0 for every correspondence, so t is the least
    singular vector of the stacked cross products. Its sign is left open."""
    a = np.cross(b1 @ r.T, b2)
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    return vt[-1]


def translation_given_rotation(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                               r: np.ndarray) -> np.ndarray:
    """Translation direction t (3,), unit, from correspondences uv1, uv2 (P, 2) px and R
    (linear_translation on their bearings). Its sign is left open: the epipolar error is even in t."""
    return linear_translation(np.asarray(r, float), bearings(uv1, k1), bearings(uv2, k2))


def epipolar_errors(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                    r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Absolute Sampson distances (P,) px of correspondences uv1, uv2 (P, 2) px under
    x2 = R @ x1 + t with intrinsics k1, k2 (3, 3): F = K2^-T [t]x R K1^-1."""
    f = fundamental(np.asarray(r, float), np.asarray(t, dtype=np.float64), np.asarray(k1, float), np.asarray(k2, float))
    return np.abs(sampson_distance(f, np.asarray(uv1, float), np.asarray(uv2, float)))
