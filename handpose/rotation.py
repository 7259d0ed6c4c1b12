"""Relative rotation of a camera pair from hand predictions: 3D only, 2D epipolar, or both.

Convention (DESIGN.md): every R here maps view-1 camera coordinates to view-2 for column
vectors, x2 = R @ x1 (rows: J2 ≈ J1 @ R.T); a translation direction t, where there is one,
completes it as x2 = R @ x1 + t (unit length, view-2 axes, scale unknown). Camera axes are
x right, y down, z forward; pixel coordinates (u, v) are full-image pixels, pixel-centre
convention, in the undistorted pinhole model unless distortion coefficients are given.

Three routes, one entry point (`estimate_rotation`):

- 3D (the paper's route, no camera parameters): per-frame Kabsch on wrist-aligned joints,
  then a robust confidence-weighted mean on SO(3) (Weiszfeld geodesic median, then a Cauchy
  M-estimate), and a one-shot weighted Kabsch over all frames' joints. Its accuracy is
  bounded by the estimator's per-view bias (on real MediaPipe output, a fixed per-camera tilt
  of 18-36 degrees that no averaging removes).
- 2D epipolar (intrinsics known): the same joints' 2D positions in both images are point
  correspondences; RANSAC essential matrix on normalised points, cheirality check for R and
  the translation direction, and explicit degeneracy tests (too few points, no spread, pure
  rotation, near-planar points, too few inliers).
- Combined: robust (Cauchy) Sampson-error minimisation in pixels over R and the translation
  direction, started from both the 2D and the 3D estimate (the lower final cost wins), with
  the 3D estimate as a weak Gaussian prior (it only matters along directions the images
  leave unconstrained); the twisted-pair ambiguity is settled by cheirality afterwards.
  Given frame times, it also fits view 2's capture delay: on unsynchronised cameras a
  moving hand otherwise turns a fraction of a frame of lag into epipolar error.

numpy + OpenCV only (the shared package's dependency set; no scipy, no torch): the
5-parameter robust least squares is a small Levenberg-Marquardt/IRLS loop written here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np

from handpose.crop import crop_to_full, invert_affine
from handpose.geometry import axis_angle_to_matrix, kabsch, mean_rotation, rotation_angle, wrist_align
from handpose.skeleton import ROOT

_EPS = 1e-12

__all__ = [
    "so3_log", "so3_exp", "robust_mean_rotation", "invert_affine", "crop_to_full",
    "sampson_distance", "Rotation3D", "Epipolar", "Combined", "RotationReport",
    "rotation_from_3d", "rotation_from_epipolar", "estimate_rotation",
]


# --------------------------------------------------------------------------- SO(3) helpers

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


# --------------------------------------------------------------------------- 2D helpers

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


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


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


def _fundamental(r: np.ndarray, t: np.ndarray, k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
    """F = K2^-T [t]x R K1^-1 for x2 = R x1 + t."""
    return np.linalg.inv(k2).T @ _skew(t) @ r @ np.linalg.inv(k1)


def _bearings(xn: np.ndarray) -> np.ndarray:
    b = np.concatenate([xn, np.ones((len(xn), 1))], -1)
    return b / np.linalg.norm(b, axis=-1, keepdims=True)


def _project(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Camera-frame directions (P, 3) -> pixels (P, 2); points behind get a huge value
    instead of a mirrored image (they are wrong for a rotation-only model anyway)."""
    z = x[:, 2:]
    p = x @ k.T
    return np.where(z > 1e-9, p[:, :2] / np.maximum(p[:, 2:], 1e-300), 1e9)


def _linear_translation(r: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Translation direction given R: b2 . (t x R b1) = t . (R b1 x b2) = 0 for every
    correspondence, so t is the least singular vector of the stacked cross products."""
    a = np.cross(b1 @ r.T, b2)
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    return vt[-1]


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


# --------------------------------------------------------------------------- results

def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np.round(x.astype(np.float64), 10).tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


@dataclass(frozen=True, eq=False)
class Rotation3D:
    """3D-only estimates. R (x2 = R @ x1) is None only when no frame was usable.

    chordal: plain chordal mean of per-frame Kabsch (the paper's initialisation);
    robust: Weiszfeld/Cauchy mean of the same; kabsch_all: one weighted Kabsch over all
    frames' joints. spread_deg: median angle of per-frame rotations from `robust` (how
    much the frames disagree); outlier_frames: frames farther than 3x that (and > 10 deg).
    """
    chordal: np.ndarray | None
    robust: np.ndarray | None
    kabsch_all: np.ndarray | None
    n_frames: int
    n_frames_used: int
    spread_deg: float
    outlier_frames: int
    reasons: tuple[str, ...] = ()

    @property
    def degenerate(self) -> bool:
        return self.robust is None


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
class Combined:
    """Refined (R, t) minimising robust pixel Sampson error with a weak 3D prior.

    start: which estimate the winning start came from. time_offset: fitted capture delay
    of view 2 in the unit of the frame times (None when not fitted). Quality figures:
    inlier_ratio (Sampson < threshold_px), median_sampson_px over inliers and over all
    points, cheirality_ratio (inliers triangulated in front of both cameras).
    """
    R: np.ndarray
    t: np.ndarray
    start: str
    time_offset: float | None
    n_inliers: int
    inlier_ratio: float
    median_sampson_px: float
    median_sampson_all_px: float
    cheirality_ratio: float
    iterations: int
    reasons: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class RotationReport:
    """What `estimate_rotation` did. Every R maps view 1 to view 2 (x2 = R @ x1).

    method: the estimate returned ('combined', '2d_rotation_only', '3d_robust', or the
    one asked for). rotations: every estimate computed (None where degenerate).
    degenerate: estimate name -> reasons it was not usable (empty when all were fine).
    ok: the returned R passed its route's checks. Quality figures a caller can threshold
    (see `acceptable`): inlier_ratio, median_sampson_px (of the combined fit when it ran,
    else of RANSAC); angle_2d_3d_deg, angle_combined_3d_deg
    (a gross disagreement flags a failure; the 3D estimate itself is often 15-35 deg off on
    real cameras); spread_3d_deg (frame-to-frame disagreement of the 3D route);
    parallax_px (near 0: zero baseline), homography_px (near 0: near-planar points).
    translation_dir: unit t of x2 = R @ x1 + t (combined route). time_offset: fitted capture
    delay of view 2 in frame-time units (only with frame_times).
    """
    method: str
    R: np.ndarray
    ok: bool
    rotations: dict[str, np.ndarray | None]
    translation_dir: np.ndarray | None
    degenerate: dict[str, tuple[str, ...]]
    n_frames: int
    n_frames_3d: int
    spread_3d_deg: float
    outlier_frames_3d: int
    n_points_2d: int = 0
    n_inliers: int = 0
    inlier_ratio: float = float("nan")
    median_sampson_px: float = float("nan")
    median_sampson_all_px: float = float("nan")
    parallax_px: float = float("nan")
    homography_px: float = float("nan")
    cheirality_ratio: float = float("nan")
    angle_2d_3d_deg: float = float("nan")
    angle_combined_3d_deg: float = float("nan")
    angle_combined_2d_deg: float = float("nan")
    combined_start: str | None = None
    time_offset: float | None = None

    def acceptable(self, min_inlier_ratio: float = 0.4, max_sampson_px: float = 4.0,
                   max_angle_to_3d_deg: float = 60.0) -> bool:
        """One threshold decision for a pair: ok, and for image-based results enough
        inliers, small epipolar error, and no gross disagreement with the 3D estimate
        (which is itself biased by up to ~35 deg on real cameras, hence the loose default)."""
        if not self.ok:
            return False
        if self.method not in ("combined", "2d_epipolar", "2d_rotation_only"):
            return True
        angle = self.angle_combined_3d_deg if self.method == "combined" else self.angle_2d_3d_deg
        return bool(self.inlier_ratio >= min_inlier_ratio and self.median_sampson_px <= max_sampson_px
                    and not angle > max_angle_to_3d_deg)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict: matrices as nested lists, NaN as None."""
        return _jsonable(asdict(self))


# --------------------------------------------------------------------------- 3D route

def rotation_from_3d(j1: np.ndarray, j2: np.ndarray, conf1: np.ndarray | None = None,
                     conf2: np.ndarray | None = None, root: int = ROOT,
                     center: bool = True) -> Rotation3D:
    """3D-only estimates from per-frame predictions j1, j2 (N, 21, 3), any unit, any root.

    conf1, conf2: (N, 21) optional per-joint confidences; a joint counts with weight
    c1 * c2 (it must be trusted in both views), a frame with its mean joint weight.
    Joints are wrist-aligned; center=True (default, as `kabsch` does) also removes each
    frame's weighted centroid, so a noisy wrist does not lever the whole fit; the one-shot
    Kabsch stacks the same per-frame point sets. Non-finite joints get weight 0; frames
    whose points are (near) collinear in either view (rotation about the line
    unconstrained) are dropped. x2 = R @ x1 (rows J2 ≈ J1 @ R.T).
    """
    j1 = np.asarray(j1, dtype=np.float64)
    j2 = np.asarray(j2, dtype=np.float64)
    if j1.shape != j2.shape or j1.ndim != 3 or j1.shape[-1] != 3:
        raise ValueError(f"j1, j2 must both be (N, J, 3), got {j1.shape} and {j2.shape}")
    n = len(j1)
    w = np.ones(j1.shape[:2])
    for c in (conf1, conf2):
        if c is not None:
            w = w * np.clip(np.nan_to_num(np.asarray(c, dtype=np.float64)), 0.0, None)
    finite = np.isfinite(j1).all(-1) & np.isfinite(j2).all(-1)
    w = np.where(finite, w, 0.0)
    a = np.where(finite[..., None], j1, 0.0)
    b = np.where(finite[..., None], j2, 0.0)
    if n:
        # Wrist-align (the paper's convention), then unit RMS radius per frame and view:
        # makes the estimate unit-free and gives every frame the same say when stacked.
        root_ok = finite[:, root]
        a = np.where(root_ok[:, None, None], wrist_align(a, root), a)
        b = np.where(root_ok[:, None, None], wrist_align(b, root), b)
        w = np.where(root_ok[:, None], w, 0.0)

    def centred(x: np.ndarray) -> np.ndarray:
        tot = np.maximum(w.sum(-1, keepdims=True), _EPS)[..., None]
        return x - (w[..., None] * x).sum(-2, keepdims=True) / tot

    reasons: list[str] = []
    if n == 0:
        return Rotation3D(None, None, None, 0, 0, float("nan"), 0, ("no frames",))
    ac, bc = (centred(a), centred(b)) if center else (a, b)

    def extent(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Second and largest principal extent of each frame's weighted centred cloud: the
        # first is ~0 for collinear or identical points, where Kabsch returns an arbitrary
        # rotation about the line.
        xc = centred(x)
        cov = np.einsum("nj,nji,njk->nik", w, xc, xc) / np.maximum(w.sum(-1), _EPS)[:, None, None]
        ev = np.linalg.eigvalsh(cov)
        return np.sqrt(np.maximum(ev[:, 1], 0.0)), np.sqrt(np.maximum(ev[:, 2], 0.0))

    (e1, big1), (e2, big2) = extent(a), extent(b)
    usable = (e1 > 1e-3 * np.maximum(big1, _EPS)) & (e2 > 1e-3 * np.maximum(big2, _EPS)) \
        & (big1 > 0) & (big2 > 0) & ((w > 0).sum(-1) >= 3)
    if not usable.any():
        return Rotation3D(None, None, None, n, 0, float("nan"), 0,
                          ("no frame with 3 or more non-collinear joints in both views",))
    if usable.sum() < n:
        reasons.append(f"{n - int(usable.sum())} frame(s) dropped: collinear, identical or missing joints")
    au, bu, wu = ac[usable], bc[usable], w[usable]
    def rms(x: np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum((wu * (x ** 2).sum(-1)).sum(-1) / np.maximum(wu.sum(-1), _EPS), _EPS))

    au = au / rms(au)[:, None, None]
    bu = bu / rms(bu)[:, None, None]
    per_frame = kabsch(au, bu, wu, center=False)  # centred (or not) above, per frame
    frame_w = wu.mean(-1)
    chordal = mean_rotation(per_frame, frame_w)
    robust = robust_mean_rotation(per_frame, frame_w)
    # One-shot: a single Kabsch over every frame's (aligned, normalised) joints stacked.
    kabsch_all = kabsch(au.reshape(-1, 3), bu.reshape(-1, 3), wu.reshape(-1), center=False)
    dev = rotation_angle(per_frame, robust[None])
    spread = float(np.median(dev))
    outliers = int((dev > max(3.0 * spread, 10.0)).sum())
    return Rotation3D(chordal, robust, kabsch_all, n, int(usable.sum()), spread, outliers, tuple(reasons))


# --------------------------------------------------------------------------- 2D route

@dataclass(frozen=True, eq=False)
class _Correspondences:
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


def _correspondences(uv1: np.ndarray, uv2: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                     conf1: np.ndarray | None, conf2: np.ndarray | None,
                     dist1: np.ndarray | None, dist2: np.ndarray | None,
                     min_conf: float, times: np.ndarray | None = None) -> _Correspondences:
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
    return _Correspondences(u1, u2, x1, x2, wv, k1, k2, frames, v2, dt)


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
                           _corr: _Correspondences | None = None) -> Epipolar:
    """R and translation direction from 2D joint correspondences across frames.

    uv1, uv2: (N, 21, 2) full-image pixels of the same joints in views 1 and 2 (use
    `crop_to_full` for crop coordinates); k1, k2: (3, 3) intrinsics; dist*: optional OpenCV
    distortion coefficients. conf*: (N, 21) optional; joints at or below min_conf in either
    view are not used. RANSAC runs on normalised points (focal 1) with threshold_px divided by
    the mean focal length. Returns x2 = R @ x1 + t; degenerate data gives R = None and reasons.
    """
    c = _corr if _corr is not None else _correspondences(uv1, uv2, k1, k2, conf1, conf2, dist1, dist2, min_conf)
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
    b1, b2 = _bearings(c.x1), _bearings(c.x2)
    # Rotation-only model (zero baseline): if it explains the data about as well as any
    # epipolar geometry, t is undefined and E is noise; but R itself is then well defined.
    r_rot = _rotation_only(b1, b2)
    e_fwd = np.linalg.norm(_project(b1 @ r_rot.T, c.k2) - c.u2, axis=-1)
    e_bwd = np.linalg.norm(_project(b2 @ r_rot, c.k1) - c.u1, axis=-1)
    parallax = float(np.median(0.5 * (e_fwd + e_bwd)))
    f = _mean_focal(c.k1, c.k2)
    thr = threshold_px / f
    try:
        e_all, mask = cv2.findEssentialMat(c.x1, c.x2, np.eye(3), method=cv2.RANSAC, prob=prob,
                                           threshold=thr, maxIters=max_iters)
    except cv2.error:
        e_all, mask = None, None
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


# --------------------------------------------------------------------------- combined

def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit t."""
    a = np.eye(3)[np.argmin(np.abs(t))]
    u = np.cross(t, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(t, u)], 1)


def _robust_objective(r: np.ndarray, scale: float) -> float:
    return float(0.5 * scale ** 2 * np.log1p((r / scale) ** 2).sum())


def _refine(c: _Correspondences, r0: np.ndarray, t0: np.ndarray | None,
                    r_prior: np.ndarray | None = None, prior_sigma_deg: float = 20.0,
                    prior_weight: float = 1.0, scale_px: float = 3.0, noise_px: float = 1.0,
                    max_iters: int = 50, time_offset: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """Minimise sum_i rho(w_i * Sampson_i in px) + priors over R and the translation direction.

    rho: Cauchy with scale scale_px (outlier joints count for little, never for nothing).
    Prior: prior_weight * noise_px^2 * |log(R R_prior^T)|^2 / sigma^2, the Gaussian prior
    N(R_prior, prior_sigma_deg) against data of pixel noise noise_px (the objective is the
    negative log-likelihood times noise_px^2): weak, it only decides directions the images
    leave free, and it fades as the image evidence gets sharper. time_offset (needs c.v2): also fit the
    capture delay d of view 2 (view-2 points are read as u2 - d * v2), with a weak prior
    of one time step; unsynchronised cameras otherwise turn hand motion into epipolar error.
    Levenberg-Marquardt on the IRLS normal equations, numeric Jacobian over 5 (or 6)
    parameters: 3 rotation, 2 on the t sphere (, 1 delay).
    Returns (R, t, delay, objective, iterations), x2 = R @ x1 + t.
    """
    b1, b2 = _bearings(c.x1), _bearings(c.x2)
    r = np.asarray(r0, dtype=np.float64)
    t = _linear_translation(r, b1, b2) if t0 is None else np.asarray(t0, dtype=np.float64).reshape(3)
    t = t / max(np.linalg.norm(t), _EPS)
    use_delay = time_offset and c.v2 is not None
    n_par = 6 if use_delay else 5
    sw = np.sqrt(c.w)
    sigma = np.radians(prior_sigma_deg)
    prior_scale = np.sqrt(prior_weight) * noise_px

    def residuals(r: np.ndarray, t: np.ndarray, delay: float) -> tuple[np.ndarray, np.ndarray]:
        u2 = c.u2 - delay * c.v2 if use_delay else c.u2
        data = sw * sampson_distance(_fundamental(r, t, c.k1, c.k2), c.u1, u2)
        prior = [prior_scale * so3_log(r @ r_prior.T) / sigma] if r_prior is not None else []
        if use_delay:
            prior.append(np.array([prior_scale * delay / c.dt]))
        return data, (np.concatenate(prior) if prior else np.zeros(0))

    def apply(r: np.ndarray, t: np.ndarray, delay: float, step: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float]:
        t_new = t + _tangent_basis(t) @ step[3:5]
        return so3_exp(step[:3]) @ r, t_new / np.linalg.norm(t_new), delay + (step[5] * c.dt if use_delay else 0.0)

    def objective(d: np.ndarray, p: np.ndarray) -> float:
        return _robust_objective(d, scale_px) + 0.5 * float(p @ p)

    delay = 0.0
    d, p = residuals(r, t, delay)
    obj = objective(d, p)
    lam = 1e-3
    it = 0
    for it in range(1, max_iters + 1):
        h = 1e-6
        cols = []
        for k in range(n_par):
            step = np.zeros(6)
            step[k] = h
            dp, pp = residuals(*apply(r, t, delay, step))
            dm, pm = residuals(*apply(r, t, delay, -step))
            cols.append(np.concatenate([dp - dm, pp - pm]) / (2 * h))
        jac = np.stack(cols, 1)
        # IRLS weights of the Cauchy loss on the data terms; the priors are plain quadratic.
        wts = np.concatenate([1.0 / (1.0 + (d / scale_px) ** 2), np.ones(len(p))])
        res = np.concatenate([d, p])
        a = jac.T @ (wts[:, None] * jac)
        g = jac.T @ (wts * res)
        improved = False
        for _ in range(10):
            delta = np.zeros(6)
            delta[:n_par] = -np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), g)
            r_new, t_new, delay_new = apply(r, t, delay, delta)
            d_new, p_new = residuals(r_new, t_new, delay_new)
            obj_new = objective(d_new, p_new)
            if obj_new <= obj:
                improved = True
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved:
            break
        converged = obj - obj_new <= 1e-12 * max(obj, 1.0) or np.linalg.norm(delta) < 1e-10
        r, t, delay, d, p, obj = r_new, t_new, delay_new, d_new, p_new, obj_new
        if converged:
            break
    return r, t, delay, obj, it


def _combined(c: _Correspondences, starts: dict[str, tuple[np.ndarray, np.ndarray | None]],
              r_prior: np.ndarray | None, threshold_px: float, scale_px: float,
              prior_sigma_deg: float, prior_weight: float, time_offset: bool,
              noise_px: float) -> Combined:
    """Refine from every start, keep the lowest objective, then settle the twisted-pair
    ambiguity (Sampson error cannot tell R from R rotated 180 deg about t) by cheirality."""
    best: tuple[float, str, np.ndarray, np.ndarray, float, int] | None = None
    for name, (r0, t0) in starts.items():
        r, t, delay, obj, it = _refine(c, r0, t0, r_prior, prior_sigma_deg, prior_weight, scale_px,
                                       noise_px=noise_px, time_offset=time_offset)
        if best is None or obj < best[0]:
            best = (obj, name, r, t, delay, it)
    assert best is not None
    _, name, r, t, delay, it = best
    fitted_delay = time_offset and c.v2 is not None
    u2 = c.u2 - delay * c.v2 if fitted_delay else c.u2
    x2 = c.x2
    if fitted_delay:  # cheirality on the delay-corrected points, in normalised coordinates
        h = np.concatenate([u2, np.ones((len(u2), 1))], -1) @ np.linalg.inv(c.k2).T
        x2 = h[:, :2] / h[:, 2:]
    d = np.abs(sampson_distance(_fundamental(r, t, c.k1, c.k2), c.u1, u2))
    inl = d < threshold_px
    reasons: list[str] = []
    e = _skew(t) @ r
    n_good, r_c, t_c, _ = cv2.recoverPose(e, c.x1, x2, np.eye(3), mask=inl.astype(np.uint8).reshape(-1, 1))
    r_c = np.asarray(r_c, dtype=np.float64)
    t_c = np.asarray(t_c, dtype=np.float64).reshape(3)
    cheir = float(n_good) / max(int(inl.sum()), 1)
    if cheir < 0.5:
        reasons.append(f"cheirality check failed after refinement: {cheir:.0%} in front")
    n_inl = int(inl.sum())
    return Combined(R=r_c, t=t_c, start=name, time_offset=float(delay) if fitted_delay else None,
                    n_inliers=n_inl, inlier_ratio=n_inl / max(len(d), 1),
                    median_sampson_px=float(np.median(d[inl])) if n_inl else float("nan"),
                    median_sampson_all_px=float(np.median(d)) if len(d) else float("nan"),
                    cheirality_ratio=cheir, iterations=it, reasons=tuple(reasons))


# --------------------------------------------------------------------------- entry point

_METHODS = ("auto", "3d_robust", "3d_chordal", "3d_kabsch_all", "2d_epipolar", "combined")


def estimate_rotation(j1: np.ndarray, j2: np.ndarray, conf1: np.ndarray | None = None,
                      conf2: np.ndarray | None = None, uv1: np.ndarray | None = None,
                      uv2: np.ndarray | None = None, K1: np.ndarray | None = None,
                      K2: np.ndarray | None = None, *, dist1: np.ndarray | None = None,
                      dist2: np.ndarray | None = None, method: str = "auto",
                      threshold_px: float = 4.0, scale_px: float = 3.0,
                      prior_sigma_deg: float = 20.0, prior_weight: float = 1.0,
                      frame_times: np.ndarray | None = None, min_conf: float = 0.0,
                      **epipolar_kw: Any) -> tuple[np.ndarray, RotationReport]:
    """Relative rotation R of a camera pair (x2 = R @ x1; rows J2 ≈ J1 @ R.T).

    j1, j2: (N, 21, 3) per-frame 3D predictions of views 1 and 2 (any unit, any root);
    conf1, conf2: (N, 21) optional per-joint confidences; uv1, uv2: (N, 21, 2) full-image
    pixels of the same joints (`crop_to_full` maps crop coordinates); K1, K2: (3, 3)
    intrinsics (dist1/dist2: optional OpenCV distortion coefficients).
    method 'auto': with uv and K, the combined estimate when the 2D data is not degenerate,
    the rotation-only fit for a zero-baseline pair, else the robust 3D estimate; without
    them, the robust 3D estimate. Any other name in ('3d_robust', '3d_chordal',
    '3d_kabsch_all', '2d_epipolar', 'combined') forces that estimate (ValueError if it
    could not be computed). threshold_px: RANSAC/inlier threshold; scale_px: Cauchy scale
    of the refinement; prior_*: the 3D prior's strength (see `_refine`). frame_times:
    (N,) capture times (or frame numbers) of the samples; given, the combined refinement
    also fits view 2's capture delay from the hand's image motion (unsynchronised cameras),
    reported as time_offset in the same unit. Extra keywords go to `rotation_from_epipolar`.
    Returns (R (3, 3), RotationReport).
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    est3 = rotation_from_3d(j1, j2, conf1, conf2)
    rotations: dict[str, np.ndarray | None] = {
        "3d_chordal": est3.chordal, "3d_robust": est3.robust, "3d_kabsch_all": est3.kabsch_all}
    degenerate: dict[str, tuple[str, ...]] = {}
    if est3.reasons:
        degenerate["3d"] = est3.reasons
    kw: dict[str, Any] = dict(n_frames=est3.n_frames, n_frames_3d=est3.n_frames_used,
                              spread_3d_deg=est3.spread_deg, outlier_frames_3d=est3.outlier_frames)
    translation = None
    have_2d = uv1 is not None and uv2 is not None and K1 is not None and K2 is not None
    chosen, ok = "3d_robust", est3.robust is not None
    if have_2d:
        corr = _correspondences(uv1, uv2, K1, K2, conf1, conf2, dist1, dist2, min_conf, frame_times)
        epi = rotation_from_epipolar(uv1, uv2, K1, K2, threshold_px=threshold_px, _corr=corr, **epipolar_kw)
        rotations["2d_epipolar"] = epi.R
        if epi.reasons:
            degenerate["2d_epipolar"] = epi.reasons
        kw |= dict(n_points_2d=epi.n_points, n_inliers=epi.n_inliers, inlier_ratio=epi.inlier_ratio,
                   median_sampson_px=epi.median_sampson_px, parallax_px=epi.parallax_px,
                   homography_px=epi.homography_px, cheirality_ratio=epi.cheirality_ratio)
        if epi.R is not None and est3.robust is not None:
            kw["angle_2d_3d_deg"] = float(rotation_angle(epi.R, est3.robust))
        if epi.R is not None and epi.t is not None:
            starts: dict[str, tuple[np.ndarray, np.ndarray | None]] = {"2d_epipolar": (epi.R, epi.t)}
            if est3.robust is not None:
                starts["3d_robust"] = (est3.robust, None)
            # Pixel noise from the RANSAC inliers' median Sampson distance (MAD -> sigma).
            noise_px = max(1.4826 * epi.median_sampson_px, 1e-3)
            comb = _combined(corr, starts, est3.robust, threshold_px, scale_px, prior_sigma_deg,
                             prior_weight, time_offset=frame_times is not None, noise_px=noise_px)
            rotations["combined"] = comb.R
            translation = comb.t
            if comb.reasons:
                degenerate["combined"] = comb.reasons
            kw |= dict(n_inliers=comb.n_inliers, inlier_ratio=comb.inlier_ratio,
                       median_sampson_px=comb.median_sampson_px,
                       median_sampson_all_px=comb.median_sampson_all_px,
                       cheirality_ratio=comb.cheirality_ratio, combined_start=comb.start,
                       time_offset=comb.time_offset,
                       angle_combined_2d_deg=float(rotation_angle(comb.R, epi.R)))
            if est3.robust is not None:
                kw["angle_combined_3d_deg"] = float(rotation_angle(comb.R, est3.robust))
            chosen, ok = "combined", not comb.reasons
        elif epi.R is not None:  # zero baseline: the rotation-only fit is the answer
            rotations["2d_rotation_only"] = epi.R
            chosen, ok = "2d_rotation_only", True
        else:
            rotations["combined"] = None
            degenerate.setdefault("combined", ("2D data degenerate",))
    if method != "auto":
        chosen = method
        if rotations.get(chosen) is None:
            raise ValueError(f"estimate {method!r} unavailable: {degenerate or 'no 2D input'}")
        ok = chosen not in degenerate
    r = rotations.get(chosen)
    if r is None:  # nothing usable at all: identity, flagged, never NaN
        r, ok = np.eye(3), False
    report = RotationReport(method=chosen, R=r, ok=bool(ok), rotations=rotations,
                            translation_dir=translation, degenerate=degenerate, **kw)
    return r, report
