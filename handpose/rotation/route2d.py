"""The rotation's 2D epipolar route (intrinsics known): joints' 2D positions in both images as point
correspondences; RANSAC essential matrix on normalised points (OpenCV's classic RANSAC or
one of its USAC variants, MAGSAC++ among them), the cheirality check for R and the
translation direction, and explicit degeneracy tests (too few points, no spread, pure
rotation, near-planar points, too few inliers).

x2 = R @ x1 + t, t unit length in view-2 axes; pixels are full-image, pixel-centre convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from handpose.epipolar import bearings, sampson_distance
from handpose.geometry import kabsch


def _undistort(uv: np.ndarray, k: np.ndarray, dist: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (P, 2) -> (undistorted pixels (P, 2), normalised coordinates (P, 2))."""
    pts = uv.reshape(-1, 1, 2).astype(np.float64)
    if dist is None:
        homog = np.concatenate([uv, np.ones((len(uv), 1))], -1) @ np.linalg.inv(k).T
        xn = homog[:, :2] / homog[:, 2:]
    else:
        xn = cv2.undistortPoints(pts, k, np.asarray(dist, dtype=np.float64)).reshape(-1, 2)
    und = np.concatenate([xn, np.ones((len(xn), 1))], -1) @ k.T
    return und[:, :2] / und[:, 2:], xn


def _project(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Camera-frame directions (P, 3) -> pixels (P, 2); points behind get a huge value
    instead of a mirrored image (they are wrong for a rotation-only model anyway)."""
    z = x[:, 2:]
    p = x @ k.T
    return np.where(z > 1e-9, p[:, :2] / np.maximum(p[:, 2:], 1e-300), 1e9)


def _rotation_only(b1: np.ndarray, b2: np.ndarray, iters: int = 10) -> np.ndarray:
    """Robust rotation-only model b2 ≈ R b1 (infinite homography): IRLS Kabsch on bearings."""
    w = np.ones(len(b1))
    r = kabsch(b1, b2, w, center=False)
    for _ in range(iters):
        ang = np.linalg.norm(np.cross(b1 @ r.T, b2), axis=-1)
        scale = max(1.5 * float(np.median(ang)), 1e-9)
        w = 1.0 / (1.0 + (ang / scale) ** 2)
        r = kabsch(b1, b2, w, center=False)
    return r



@dataclass(frozen=True, eq=False)
class Epipolar:
    """2D epipolar estimate (x2 = R @ x1 + t, t unit length in view-2 axes).

    R is None when the data cannot fix it (reasons say why); for a pure rotation /
    zero-baseline pair R is the rotation-only fit and t is None. Figures in pixels:
    parallax_px = median error of the best rotation-only model (how far the data is from
    a zero baseline), homography_px = median error of the best homography (near-planar
    points when small), median_sampson_px over RANSAC inliers.
    """
    R: np.ndarray | None
    t: np.ndarray | None
    reasons: tuple[str, ...]
    n_frames: int
    n_points: int
    n_inliers: int
    inlier_ratio: float
    median_sampson_px: float
    parallax_px: float
    homography_px: float
    cheirality_ratio: float
    inliers: np.ndarray | None = field(default=None, repr=False)

    @property
    def degenerate(self) -> bool:
        return bool(self.reasons)



@dataclass(frozen=True, eq=False)
class Correspondences:
    u1: np.ndarray       # (P, 2) undistorted pixels, view 1
    u2: np.ndarray
    x1: np.ndarray       # (P, 2) normalised coordinates (K^-1 u)
    x2: np.ndarray
    w: np.ndarray        # (P,) weights, mean 1
    k1: np.ndarray
    k2: np.ndarray
    n_frames: int
    v2: np.ndarray | None = None  # (P, 2) view-2 image velocity, undistorted px per time unit
    dt: float = 1.0               # typical time step between samples (scales the offset prior)
    frame: np.ndarray | None = None  # (P,) index of each point's frame in the input (capture order)
    joint: np.ndarray | None = None  # (P,) joint index of each point


def _velocity(u: np.ndarray, times: np.ndarray, max_gap: float) -> np.ndarray:
    """Image velocity (N, J, 2) of points u (N, J, 2) sampled at times (N,): central
    difference where both neighbours are within max_gap, one-sided where one is, else NaN."""
    order = np.argsort(times)
    ts, us = times[order], u[order]
    v = np.full_like(us, np.nan)
    if len(ts) >= 2:
        gap_prev = np.r_[np.inf, np.diff(ts)]
        gap_next = np.r_[np.diff(ts), np.inf]
        prev_ok = (gap_prev > 0) & (gap_prev <= max_gap)  # a repeated time is no neighbour
        next_ok = (gap_next > 0) & (gap_next <= max_gap)
        up = np.concatenate([us[:1], us[:-1]])
        un = np.concatenate([us[1:], us[-1:]])
        gp = np.where(np.isfinite(gap_prev), gap_prev, 1.0)[:, None, None]
        gn = np.where(np.isfinite(gap_next), gap_next, 1.0)[:, None, None]
        central = (un - up) / (gp + gn)
        v = np.where((prev_ok & next_ok)[:, None, None], central,
                     np.where(next_ok[:, None, None], (un - us) / gn,
                              np.where(prev_ok[:, None, None], (us - up) / gp, np.nan)))
    out = np.empty_like(v)
    out[order] = v
    return out


def correspondences(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                     conf1: np.ndarray | None, conf2: np.ndarray | None,
                     dist1: np.ndarray | None, dist2: np.ndarray | None,
                     min_conf: float, times: np.ndarray | None = None) -> Correspondences:
    uv1 = np.asarray(uv1, dtype=np.float64)
    uv2 = np.asarray(uv2, dtype=np.float64)
    if uv1.shape != uv2.shape or uv1.shape[-1] != 2:
        raise ValueError(f"uv1, uv2 must both be (N, J, 2), got {uv1.shape} and {uv2.shape}")
    uv1 = uv1.reshape(-1, uv1.shape[-2], 2) if uv1.ndim >= 2 else uv1.reshape(1, -1, 2)
    uv2 = uv2.reshape(uv1.shape)
    k1 = np.asarray(k1, dtype=np.float64).reshape(3, 3)
    k2 = np.asarray(k2, dtype=np.float64).reshape(3, 3)
    w = np.ones(uv1.shape[:2])
    for c in (conf1, conf2):
        if c is not None:
            c = np.clip(np.nan_to_num(np.asarray(c, dtype=np.float64).reshape(w.shape)), 0.0, None)
            w = w * np.where(c > min_conf, c, 0.0)
    ok = np.isfinite(uv1).all(-1) & np.isfinite(uv2).all(-1) & (w > 0)
    frames = int(ok.any(-1).sum())
    p1, p2, wv = uv1[ok], uv2[ok], w[ok]
    frame, joint = np.nonzero(ok)
    v2, dt = None, 1.0
    if len(p1):
        u1, x1 = _undistort(p1, k1, dist1)
        u2, x2 = _undistort(p2, k2, dist2)
        wv = wv / wv.mean()
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if len(times) != len(uv1):
                raise ValueError(f"frame_times must be (N,) = ({len(uv1)},), got {times.shape}")
            steps = np.diff(np.unique(times))
            dt = float(np.median(steps)) if len(steps) else 1.0
            full = np.full(uv2.shape, np.nan)
            full[ok] = u2
            # Velocity of view 2 in undistorted pixels; a point without a usable neighbour
            # gets velocity 0 (it then says nothing about the offset, but still about R).
            v2 = np.nan_to_num(_velocity(full, times, 1.5 * dt)[ok], nan=0.0)
    else:
        u1 = u2 = x1 = x2 = np.zeros((0, 2))
    return Correspondences(u1, u2, x1, x2, wv, k1, k2, frames, v2, dt, frame, joint)


# Robust estimators of the essential matrix (OpenCV >= 4.5 has the USAC framework).
RANSAC_METHODS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC, "usac_default": cv2.USAC_DEFAULT,
                  "usac_accurate": cv2.USAC_ACCURATE, "lmeds": cv2.LMEDS}


def _mean_focal(k1: np.ndarray, k2: np.ndarray) -> float:
    return float(np.mean([k1[0, 0], k1[1, 1], k2[0, 0], k2[1, 1]]))


def rotation_from_epipolar(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                           conf1: np.ndarray | None = None, conf2: np.ndarray | None = None,
                           dist1: np.ndarray | None = None, dist2: np.ndarray | None = None,
                           threshold_px: float = 4.0, prob: float = 0.999, max_iters: int = 2000,
                           min_points: int = 20, min_frames: int = 2, min_spread_px: float = 3.0,
                           min_inliers: int = 15, min_inlier_ratio: float = 0.25,
                           min_parallax_px: float = 1.0, parallax_ratio: float = 4.0,
                           min_cheirality: float = 0.5, min_conf: float = 0.0,
                           ransac: str = "magsac", _corr: Correspondences | None = None) -> Epipolar:
    """R and translation direction from 2D joint correspondences across frames.

    uv1, uv2: (N, 21, 2) full-image pixels of the same joints in views 1 and 2 (use
    `crop_to_full` for crop coordinates); k1, k2: (3, 3) intrinsics; dist*: optional OpenCV
    distortion coefficients. conf*: (N, 21) optional; joints at or below min_conf in either
    view are not used. RANSAC runs on normalised points (focal 1) with threshold_px divided by
    the mean focal length. ransac: the robust estimator of E, one of RANSAC_METHODS ('ransac':
    OpenCV's classic RANSAC; 'magsac' (default): USAC with MAGSAC++ scoring, which
    marginalises over the noise scale instead of trusting one threshold; 'usac_default',
    'usac_accurate', 'lmeds'); bench/bench_rotation_sweep.py compares them.
    Returns x2 = R @ x1 + t; degenerate data gives R = None and reasons.
    """
    if ransac not in RANSAC_METHODS:
        raise ValueError(f"ransac must be one of {sorted(RANSAC_METHODS)}, got {ransac!r}")
    c = _corr if _corr is not None else correspondences(uv1, uv2, k1, k2, conf1, conf2, dist1, dist2, min_conf)
    n = len(c.u1)
    nan = float("nan")

    def fail(reason: str, **kw: Any) -> Epipolar:
        base = dict(R=None, t=None, reasons=(reason,), n_frames=c.n_frames, n_points=n, n_inliers=0,
                    inlier_ratio=nan, median_sampson_px=nan, parallax_px=nan, homography_px=nan,
                    cheirality_ratio=nan)
        return Epipolar(**(base | kw))

    if n < min_points:
        return fail(f"too few correspondences: {n} < {min_points}")
    if c.n_frames < min_frames:
        return fail(f"too few frames: {c.n_frames} < {min_frames}")
    # Spread: the second principal extent of each view's points; ~0 when all points are
    # identical or collinear, where neither E nor a rotation is determined.
    for name, u in (("view 1", c.u1), ("view 2", c.u2)):
        ev = np.linalg.eigvalsh(np.cov(u.T))
        if np.sqrt(max(ev[0], 0.0)) < min_spread_px:
            return fail(f"points (near) identical or collinear in {name}: "
                        f"spread {np.sqrt(max(ev[0], 0.0)):.2g} px < {min_spread_px} px")
    b1, b2 = bearings(c.x1), bearings(c.x2)
    # Rotation-only model (zero baseline): if it explains the data about as well as any
    # epipolar geometry, t is undefined and E is noise; but R itself is then well defined.
    r_rot = _rotation_only(b1, b2)
    e_fwd = np.linalg.norm(_project(b1 @ r_rot.T, c.k2) - c.u2, axis=-1)
    e_bwd = np.linalg.norm(_project(b2 @ r_rot, c.k1) - c.u1, axis=-1)
    parallax = float(np.median(0.5 * (e_fwd + e_bwd)))
    f = _mean_focal(c.k1, c.k2)
    thr = threshold_px / f
    try:
        e_all, _ = cv2.findEssentialMat(c.x1, c.x2, np.eye(3), method=RANSAC_METHODS[ransac], prob=prob,
                                           threshold=thr, maxIters=max_iters)
    except cv2.error:
        e_all = None
    samp_med = float("inf")
    e = None
    if e_all is not None and e_all.shape[0] >= 3 and np.isfinite(e_all).all():
        # Several 3x3 solutions may come stacked: keep the one with the most inliers.
        best = -1
        for i in range(e_all.shape[0] // 3):
            cand = e_all[3 * i:3 * i + 3]
            d = np.abs(sampson_distance(cand, c.x1, c.x2)) * f
            if (d < threshold_px).sum() > best:
                best, e, dist_px = int((d < threshold_px).sum()), cand, d
        inl = dist_px < threshold_px
        if inl.any():
            samp_med = float(np.median(dist_px[inl]))
    if parallax < max(min_parallax_px, parallax_ratio * (samp_med if np.isfinite(samp_med) else 0.0)):
        return Epipolar(R=r_rot, t=None, reasons=(
            f"pure rotation / zero baseline: rotation-only model fits to {parallax:.2f} px "
            f"(epipolar {samp_med:.2f} px); R from the rotation-only fit, t undefined",),
            n_frames=c.n_frames, n_points=n, n_inliers=int((0.5 * (e_fwd + e_bwd) < threshold_px).sum()),
            inlier_ratio=float((0.5 * (e_fwd + e_bwd) < threshold_px).mean()),
            median_sampson_px=samp_med, parallax_px=parallax, homography_px=nan, cheirality_ratio=nan)
    if e is None:
        return fail("essential matrix estimation failed", parallax_px=parallax)
    n_inl = int(inl.sum())
    if n_inl < max(min_inliers, min_inlier_ratio * n):
        return fail(f"too few inliers: {n_inl} of {n} within {threshold_px} px", n_inliers=n_inl,
                    inlier_ratio=n_inl / n, median_sampson_px=samp_med, parallax_px=parallax)
    # Near-planar points: a homography explains them as well as E; E (and R) is then
    # ambiguous (two valid decompositions), so refuse rather than pick one at random.
    homog_px = nan
    try:
        h, _ = cv2.findHomography(c.u1, c.u2, cv2.RANSAC, threshold_px)
    except cv2.error:
        h = None
    if h is not None and np.isfinite(h).all() and abs(np.linalg.det(h)) > 1e-12:
        hu1 = np.concatenate([c.u1, np.ones((n, 1))], -1)
        hu2 = np.concatenate([c.u2, np.ones((n, 1))], -1)
        fwd, bwd = hu1 @ h.T, hu2 @ np.linalg.inv(h).T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = 0.5 * (np.linalg.norm(fwd[:, :2] / fwd[:, 2:] - c.u2, axis=-1)
                         + np.linalg.norm(bwd[:, :2] / bwd[:, 2:] - c.u1, axis=-1))
        homog_px = float(np.median(np.nan_to_num(err, nan=1e9, posinf=1e9)))
    figures = dict(n_inliers=n_inl, inlier_ratio=n_inl / n, median_sampson_px=samp_med,
                   parallax_px=parallax, homography_px=homog_px)
    if np.isfinite(homog_px) and homog_px < max(min_parallax_px, parallax_ratio * samp_med):
        return fail(f"near-planar points: a homography fits to {homog_px:.2f} px "
                    f"(epipolar {samp_med:.2f} px), E is ambiguous", **figures)
    # Cheirality: of the four (R, t) in E, the one with the points in front of both
    # cameras. OpenCV returns x2 = R x1 + t for pts1 from view 1 (checked by a test).
    m = inl.astype(np.uint8).reshape(-1, 1)
    n_good, r, t, _ = cv2.recoverPose(e, c.x1, c.x2, np.eye(3), mask=m.copy())
    cheir = float(n_good) / max(n_inl, 1)
    if cheir < min_cheirality:
        return fail(f"cheirality check failed: {cheir:.0%} of inliers in front of both cameras",
                    cheirality_ratio=cheir, **figures)
    return Epipolar(R=np.asarray(r, dtype=np.float64), t=np.asarray(t, dtype=np.float64).reshape(3),
                    reasons=(), n_frames=c.n_frames, n_points=n, cheirality_ratio=cheir,
                    inliers=inl, **figures)


