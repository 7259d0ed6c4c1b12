"""The predicted error of an estimate, in degrees, and the minimum number of frames.

The combined route's prediction starts from the rotation's sandwich covariance at the
optimum (`refine`: curvature of the robust cost, and the spread of the gradient over joints and
blocks of consecutive frames, so errors shared by a joint, a hand or neighbouring frames count
once), turned into the 90 % quantile of the rotation error |log(R_hat R_true^T)|. That figure
alone is too optimistic on hand predictions: their errors are partly a bias that no averaging
over frames reveals (a joint a monocular estimator always puts a little off, differently in
each view). Four constants fitted on the synthetic sweep (bench/bench_rotation_sweep.py
--calibrate, seeds separate from those of the reported sweep) make it honest: BIAS_PX, a
fixed per-joint 2D offset propagated through the fit (refine's _sandwich); KAPPA, a factor on
the quantile; FLOOR_DEG, a floor added in quadrature; and NARROW_FLOOR_DEG, the floor of
pairs less than NARROW_DEG apart, where a biased fit can land in a false minimum that looks
well determined. The fit chooses the smallest predictions with >= 92 % coverage (a margin
over the 90 % claimed), separately on wide and narrow pairs; it put BIAS_PX at 0 (a larger
factor and a floor covered the wide calibration pairs with smaller predictions), so the
propagation stays available but is switched off. An ambiguity (another start's minimum that
the data cannot exclude) adds its full angle. The six real pairs are never used to fit
anything; they check it.

The 3D-only route gets no data-driven figure: its error is the estimator's per-view bias
(15-35 degrees per camera on real MediaPipe output), which the spread of the frames does not
show, so its prediction is that bias bound.
"""

from __future__ import annotations

import numpy as np

COVERAGE = 0.90
"""The quantile every predicted error aims at: the true error is below it this often."""

BIAS_PX = 0.0
"""Fixed 2D offset per joint and view (px per image axis) propagated into the covariance
(refine's _sandwich): the estimator's bias that the residuals cannot show (fitted on the sweep)."""

KAPPA = 5.0
"""Factor on the sandwich covariance's 90 % quantile (fitted on the sweep)."""

FLOOR_DEG = 1.5
"""Error floor added in quadrature, degrees (fitted on the sweep): the bias part."""

NARROW_DEG = 60.0
"""Cameras less than this far apart (the estimated rotation's angle) form a narrow pair."""

NARROW_FLOOR_DEG = 15.0
"""Error floor of a narrow pair (fitted on the sweep): there a per-view bias of the hand
predictions can move the images' best fit into a false minimum (the epipole inside the
hand) that looks well determined, which no curvature shows."""

THREE_D_BIAS_DEG = 60.0
"""Predicted error of a 3D-only estimate: two per-view tilts of up to 35 degrees."""

MIN_FRAMES = 40
"""Co-visible frames below which a pair is refused (measured on the sweep: below it the
predicted error stops covering the true one)."""

LEAN_RATIO = 1.5
"""The estimate leans on the 3D prior when the images alone predict this much more error."""

DEFAULT_MAX_DEG = 10.0
"""`RotationReport.acceptable()`'s threshold on the predicted error when the caller gives none."""

RAMP_DEG = 30.0
"""The floor fades from NARROW_FLOOR_DEG to FLOOR_DEG over this many degrees above NARROW_DEG:
the estimated angle of a narrow pair can itself be off by about its floor (a 56 deg pair was
estimated 71 deg apart, 19 deg wrong, on the sweep), so a sharper edge would let it through."""

_Z = {0.5: 0.0, 0.8: 0.8416, 0.9: 1.2816, 0.95: 1.6449, 0.99: 2.3263}


def error_quantile_deg(cov: np.ndarray | None, q: float = COVERAGE) -> float:
    """q-quantile (q in 0.5, 0.8, 0.9, 0.95, 0.99) of |d| in degrees for d ~ N(0, cov),
    cov (3, 3) in rad^2 (a rotation's tangent covariance). inf for a missing or infinite cov.

    |d|^2 = sum_i l_i z_i^2 over cov's eigenvalues l_i is matched to c * chi2(nu) by its
    first two moments (Satterthwaite), whose quantile comes from Wilson-Hilferty: closed
    form, deterministic, within a few per cent of Monte Carlo for 1 to 3 dof.
    """
    if cov is None or not np.isfinite(cov).all():
        return float("inf")
    lam = np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 0.0, None)
    s1, s2 = float(lam.sum()), float((lam ** 2).sum())
    if s1 <= 0.0:
        return 0.0
    c, nu = s2 / s1, s1 ** 2 / s2
    z = _Z[q]
    chi = nu * max(1.0 - 2.0 / (9.0 * nu) + z * np.sqrt(2.0 / (9.0 * nu)), 0.0) ** 3
    return float(np.degrees(np.sqrt(c * chi)))


def floor_deg(angle_deg: float, floor: float = FLOOR_DEG, narrow_floor: float = NARROW_FLOOR_DEG,
              narrow_deg: float = NARROW_DEG) -> float:
    """The error floor (degrees) for cameras angle_deg apart (the estimated rotation's angle):
    narrow_floor up to narrow_deg, floor from narrow_deg + RAMP_DEG on, linear between."""
    frac = float(np.clip((angle_deg - narrow_deg) / RAMP_DEG, 0.0, 1.0))
    return float(narrow_floor + frac * (floor - narrow_floor))


def predicted_error_deg(cov: np.ndarray | None, ambiguity_deg: float = 0.0, angle_deg: float = 180.0,
                        kappa: float = KAPPA, floor: float | None = None) -> float:
    """Calibrated predicted error (degrees) of a combined estimate from its covariance (3, 3)
    rad^2 and the estimated angle between the cameras: sqrt((kappa * q90)^2 + floor^2) +
    ambiguity, floor from `floor_deg` unless given. inf when cov is missing/infinite."""
    q90 = error_quantile_deg(cov)
    if not np.isfinite(q90):
        return float("inf")
    f = floor_deg(angle_deg) if floor is None else floor
    return float(np.hypot(kappa * q90, f) + ambiguity_deg)
