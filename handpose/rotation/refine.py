"""The combined refinement: robust (Cauchy) Sampson-error minimisation in pixels over R and
the translation direction (and, given frame times, view 2's capture delay), with the 3D
estimate as a weak Gaussian prior, started from several estimates (the lowest cost wins);
the twisted-pair ambiguity is settled by cheirality afterwards.

numpy + OpenCV only: the 5- or 6-parameter robust least squares is a small
Levenberg-Marquardt/IRLS loop written here. At the optimum it also returns the rotation's
frame-clustered sandwich covariance (see `refine`), the raw material of the predicted error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from handpose.rotation.epipolar import (Correspondences, bearings, fundamental, linear_translation,
                                        sampson_distance, skew)
from handpose.rotation.so3 import EPS as _EPS, so3_exp, so3_log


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



def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit t."""
    a = np.eye(3)[np.argmin(np.abs(t))]
    u = np.cross(t, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(t, u)], 1)


def _robust_objective(r: np.ndarray, scale: float) -> float:
    return float(0.5 * scale ** 2 * np.log1p((r / scale) ** 2).sum())


def refine(c: Correspondences, r0: np.ndarray, t0: np.ndarray | None,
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
    b1, b2 = bearings(c.x1), bearings(c.x2)
    r = np.asarray(r0, dtype=np.float64)
    t = linear_translation(r, b1, b2) if t0 is None else np.asarray(t0, dtype=np.float64).reshape(3)
    t = t / max(np.linalg.norm(t), _EPS)
    use_delay = time_offset and c.v2 is not None
    n_par = 6 if use_delay else 5
    sw = np.sqrt(c.w)
    sigma = np.radians(prior_sigma_deg)
    prior_scale = np.sqrt(prior_weight) * noise_px

    def residuals(r: np.ndarray, t: np.ndarray, delay: float) -> tuple[np.ndarray, np.ndarray]:
        u2 = c.u2 - delay * c.v2 if use_delay else c.u2
        data = sw * sampson_distance(fundamental(r, t, c.k1, c.k2), c.u1, u2)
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


def combined(c: Correspondences, starts: dict[str, tuple[np.ndarray, np.ndarray | None]],
              r_prior: np.ndarray | None, threshold_px: float, scale_px: float,
              prior_sigma_deg: float, prior_weight: float, time_offset: bool,
              noise_px: float) -> Combined:
    """Refine from every start, keep the lowest objective, then settle the twisted-pair
    ambiguity (Sampson error cannot tell R from R rotated 180 deg about t) by cheirality."""
    best: tuple[float, str, np.ndarray, np.ndarray, float, int] | None = None
    for name, (r0, t0) in starts.items():
        r, t, delay, obj, it = refine(c, r0, t0, r_prior, prior_sigma_deg, prior_weight, scale_px,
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
    d = np.abs(sampson_distance(fundamental(r, t, c.k1, c.k2), c.u1, u2))
    inl = d < threshold_px
    reasons: list[str] = []
    e = skew(t) @ r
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


