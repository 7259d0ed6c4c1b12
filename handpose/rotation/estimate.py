"""`estimate_rotation`: the one entry point that runs the 3D, 2D and combined routes on one
camera pair, chooses, predicts the chosen estimate's error and says whether to trust it."""

from __future__ import annotations

from typing import Any

import numpy as np

from handpose.geometry import rotation_angle
from handpose.rotation.refine import combined
from handpose.rotation.report import RotationReport
from handpose.rotation.route2d import correspondences, rotation_from_epipolar
from handpose.rotation.route3d import rotation_from_3d
from handpose.rotation.uncertainty import (
    BIAS_PX,
    LEAN_RATIO,
    MIN_FRAMES,
    NARROW_DEG,
    THREE_D_BIAS_DEG,
    error_quantile_deg,
    floor_deg,
    predicted_error_deg,
)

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
    of the refinement; prior_*: the 3D prior's strength (see `refine`). frame_times:
    (N,) capture times (or frame numbers) of the samples; given, the combined refinement
    also fits view 2's capture delay from the hand's image motion (unsynchronised cameras),
    reported as time_offset in the same unit. Extra keywords go to `rotation_from_epipolar`
    (ransac='magsac' | 'ransac' | ... picks the essential-matrix estimator).
    Every frame counts, weighted by its confidence; the report carries the returned R's
    predicted error (degrees, 90 % coverage), says when the images leave part of R to the 3D
    prior (leans_on_3d), and refuses a pair with fewer than MIN_FRAMES co-visible frames.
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
    comb = None
    n_covisible = est3.n_frames_used
    have_2d = uv1 is not None and uv2 is not None and K1 is not None and K2 is not None
    chosen, ok = "3d_robust", est3.robust is not None
    if have_2d:
        corr = correspondences(uv1, uv2, K1, K2, conf1, conf2, dist1, dist2, min_conf, frame_times)
        epi = rotation_from_epipolar(uv1, uv2, K1, K2, threshold_px=threshold_px, _corr=corr, **epipolar_kw)
        rotations["2d_epipolar"] = epi.R
        n_covisible = epi.n_frames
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
            comb = combined(corr, starts, est3.robust, threshold_px, scale_px, prior_sigma_deg,
                             prior_weight, time_offset=frame_times is not None, noise_px=noise_px,
                            bias_px=BIAS_PX)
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
            kw["baseline_check_deg"] = _baseline_check_deg(j1, j2, uv1, uv2, K1, K2, comb.R, comb.t)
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
    kw |= _prediction(chosen, comb, n_covisible, ok)
    report = RotationReport(method=chosen, R=r, ok=bool(ok), rotations=rotations,
                            translation_dir=translation, degenerate=degenerate, **kw)
    return r, report


def hand_positions(j: np.ndarray, uv: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Rough camera-frame positions (N, 3) mm of the hand's joint centroid from its metric 3D
    shape j (N, 21, 3) mm and its pixels uv (N, 21, 2): depth = focal * 3D size / 2D size
    (weak perspective), along the ray of the 2D centroid. NaN where a frame has no joints."""
    j = np.asarray(j, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    ok = np.isfinite(j).all(-1) & np.isfinite(uv).all(-1)
    cnt = np.maximum(ok.sum(-1), 1)[:, None]
    jm = np.where(ok[..., None], j, 0.0).sum(1) / cnt
    um = np.where(ok[..., None], uv, 0.0).sum(1) / cnt
    s3 = np.sqrt(np.where(ok, ((j - jm[:, None]) ** 2).sum(-1), 0.0).sum(-1) / cnt[:, 0])
    s2 = np.sqrt(np.where(ok, ((uv - um[:, None]) ** 2).sum(-1), 0.0).sum(-1) / cnt[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where((ok.sum(-1) >= 3) & (s2 > 0), 0.5 * (k[0, 0] + k[1, 1]) * s3 / s2, np.nan)
    ray = np.concatenate([um, np.ones((len(um), 1))], -1) @ np.linalg.inv(k).T
    return ray * z[:, None]


def _baseline_check_deg(j1, j2, uv1, uv2, k1, k2, r: np.ndarray, t: np.ndarray) -> float:
    """Angle (degrees) between the fitted baseline t and the one the hand's positions imply
    for the fitted R (median over frames of x2 - R x1, positions from `hand_positions`).

    The images alone cannot tell a sideways baseline from one along the optical axis when a
    per-view bias distorts a small hand: that false minimum puts the epipole inside the hand
    and fits the distorted points better. The hands' rough positions (metric 3D size over
    2D size) do not share that failure. NaN when the positions are unusable."""
    x1 = hand_positions(j1, uv1, np.asarray(k1, dtype=np.float64))
    x2 = hand_positions(j2, uv2, np.asarray(k2, dtype=np.float64))
    d = x2 - x1 @ r.T
    d = d[np.isfinite(d).all(-1)]
    if len(d) < 3:
        return float("nan")
    th = np.median(d, 0)
    if np.linalg.norm(th) <= 0:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(th @ t / np.linalg.norm(th) / np.linalg.norm(t), -1.0, 1.0))))


def _prediction(chosen: str, comb, n_covisible: int, ok: bool) -> dict[str, Any]:
    """The report's predicted error, 3D reliance, refusals and notes for the chosen estimate."""
    inf = float("inf")
    refused: list[str] = []
    notes: list[str] = []
    if n_covisible < MIN_FRAMES:
        refused.append(f"too few co-visible frames: {n_covisible} < {MIN_FRAMES} (below it the "
                       f"predicted error no longer covers the true one; collect more frames)")
    if not ok:
        refused.append(f"the {chosen} estimate failed its checks (see degenerate)")
    out: dict[str, Any] = dict(predicted_error_deg=inf, predicted_error_2d_deg=inf)
    if chosen == "combined" and comb is not None:
        angle = float(rotation_angle(comb.R))
        pred = predicted_error_deg(comb.cov, comb.ambiguity_deg, angle)
        pred_2d = predicted_error_deg(comb.cov_data, comb.ambiguity_deg, angle)
        if angle < NARROW_DEG:
            notes.append(f"narrow pair ({angle:.0f} deg apart < {NARROW_DEG:.0f}): a small bias of the hand "
                         f"predictions can pull the epipolar fit into a false minimum; predicted error "
                         f"floored at {floor_deg(angle):.0f} deg")
        lean = not error_quantile_deg(comb.cov_data) <= LEAN_RATIO * error_quantile_deg(comb.cov)
        if lean:
            notes.append(f"the images alone fix R only to {pred_2d:.1f} deg (a narrow or weak pair): the 3D "
                         f"estimate, biased per view on real estimators, decides the rest")
        if comb.ambiguity_deg > 0:
            notes.append(f"another minimum {comb.ambiguity_deg:.1f} deg away fits the images as well")
        out |= dict(predicted_error_deg=pred, predicted_error_2d_deg=pred_2d, leans_on_3d=bool(lean),
                    ambiguity_deg=float(comb.ambiguity_deg), covariance=comb.cov,
                    covariance_parts={"statistical": comb.cov_statistical,
                                      "bias_per_px2": comb.cov_bias_per_px2})
    elif chosen.startswith("3d"):
        notes.append(f"3D-only estimate: its error is the estimator's per-view bias, bounded by "
                     f"{THREE_D_BIAS_DEG:.0f} deg; give 2D joints and intrinsics for a usable R")
        out |= dict(predicted_error_deg=THREE_D_BIAS_DEG, leans_on_3d=True)
    else:
        notes.append(f"no error model for the {chosen} estimate: predicted error unknown")
    return out | dict(refused=tuple(refused), notes=tuple(notes))

