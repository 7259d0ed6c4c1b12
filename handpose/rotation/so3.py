"""Rotations on SO(3): exponential and logarithm maps, and an outlier-resistant weighted mean.

Rotation vectors are axis * angle in radians; every function batches over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from handpose.geometry import axis_angle_to_matrix, mean_rotation

EPS = 1e-12


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), radians -> rotations (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    return axis_angle_to_matrix(w, np.degrees(np.linalg.norm(w, axis=-1)))


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) -> rotation vectors (..., 3), radians, angle in [0, pi].

    Stable at both ends: near 0 the skew part with a series factor; beyond 90 degrees the
    axis comes from the symmetric part (the skew part vanishes at 180 degrees), its sign
    from the skew part. Never NaN.
    """
    r = np.asarray(r, dtype=np.float64)
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    s = 0.5 * np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                        r[..., 1, 0] - r[..., 0, 1]], -1)  # sin(theta) * axis
    sin = np.linalg.norm(s, axis=-1)
    theta = np.arctan2(sin, cos)
    # Small/medium angles: axis * theta = s * theta / sin (-> 1 + theta^2 / 6 as theta -> 0).
    factor = np.where(sin > 1e-8, theta / np.maximum(sin, 1e-300), 1.0 + theta ** 2 / 6.0)
    small = s * factor[..., None]
    # Large angles: (R + R^T) / 2 - cos I = (1 - cos) a a^T; take its largest column.
    sym = 0.5 * (r + np.swapaxes(r, -1, -2)) - cos[..., None, None] * np.eye(3)
    aat = sym / np.maximum(1.0 - cos, 1e-12)[..., None, None]  # only used where cos < 0
    diag = np.diagonal(aat, axis1=-2, axis2=-1)
    k = np.argmax(diag, axis=-1)
    col = np.take_along_axis(aat, k[..., None, None].repeat(3, -1), axis=-1)[..., 0]
    axis = col / np.sqrt(np.maximum(np.take_along_axis(diag, k[..., None], -1), 1e-12))
    sign = np.where((axis * s).sum(-1) < 0, -1.0, 1.0)
    large = axis * (sign * theta)[..., None]
    return np.where((cos < 0.0)[..., None], large, small)


def robust_mean_rotation(rotations: np.ndarray, weights: np.ndarray | None = None,
                         iters: int = 100, tol: float = 1e-10) -> np.ndarray:
    """Outlier-resistant weighted mean of rotations (K, 3, 3) -> (3, 3).

    Start at the chordal L2 mean, run Weiszfeld's algorithm on SO(3) toward the weighted
    geodesic median (breakdown point 50%: a third of wild frames cannot drag it away),
    then polish with an IRLS Cauchy M-estimate whose scale comes from the median residual
    angle (the median alone is less efficient than a mean on the well-behaved frames).
    Weights (K,) >= 0; zero-weight rotations are ignored.
    """
    rs = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(len(rs)) if weights is None else np.clip(np.nan_to_num(
        np.asarray(weights, dtype=np.float64).reshape(-1)), 0.0, None)
    keep = w > 0
    if not keep.any():
        raise ValueError("robust_mean_rotation: no rotation with positive weight")
    rs, w = rs[keep], w[keep]
    r = mean_rotation(rs, w)

    def tangent(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = so3_log(np.swapaxes(r, -1, -2)[None] @ rs)  # R^T R_i, in R's tangent space
        return v, np.linalg.norm(v, axis=-1)

    for _ in range(iters):  # Weiszfeld: weights w_i / d_i, clamped so a hit is no pole
        v, d = tangent(r)
        a = w / np.maximum(d, 1e-9)
        step = (a[:, None] * v).sum(0) / a.sum()
        r = r @ so3_exp(step)
        if np.linalg.norm(step) < tol:
            break
    _, d = tangent(r)
    # Cauchy scale ~ 1.5 x median angle (about 2.3 sigma for isotropic 3D noise).
    scale = max(1.5 * float(np.median(d)), 1e-6)
    for _ in range(iters):
        v, d = tangent(r)
        a = w / (1.0 + (d / scale) ** 2)
        step = (a[:, None] * v).sum(0) / a.sum()
        r = r @ so3_exp(step)
        if np.linalg.norm(step) < tol:
            break
    return r


