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

from handpose.epipolar import bearings, fundamental, linear_translation, sampson_distance, skew
from handpose.rotation.route2d import Correspondences
from handpose.rotation.so3 import EPS as _EPS
from handpose.rotation.so3 import so3_log


@dataclass(frozen=True, eq=False)
class Combined:
    """Refined (R, t) minimising robust pixel Sampson error with a weak 3D prior.

    start: which estimate the winning start came from. time_offset: fitted capture delay
    of view 2 in the unit of the frame times (None when not fitted). Quality figures:
    inlier_ratio (Sampson < threshold_px), median_sampson_px over inliers and over all
    points, cheirality_ratio (inliers triangulated in front of both cameras). cov / cov_data:
    the rotation's covariance (see `refine`); ambiguity_deg: angle to the farthest other start's
    optimum whose objective is statistically as good (0 when none).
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
    cov: np.ndarray | None = None        # (3, 3) rad^2 of R, with the 3D prior (see refine)
    cov_data: np.ndarray | None = None   # (3, 3) rad^2 of R, images alone
    n_blocks: int = 0                    # independent units behind the covariance
    ambiguity_deg: float = 0.0           # farthest other minimum the data cannot tell apart
    cov_statistical: np.ndarray | None = None    # the parts of cov: statistical + bias_px^2 *
    cov_bias_per_px2: np.ndarray | None = None   # per_px2 (see refine's _sandwich)



def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit t."""
    a = np.eye(3)[np.argmin(np.abs(t))]
    u = _cross(t, a)
    u /= np.linalg.norm(u)
    return np.stack([u, _cross(t, u)], 1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross's overhead dominates the refinement loop)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _exp(w: np.ndarray) -> np.ndarray:
    """so3_exp of one rotation vector (3,), through OpenCV's Rodrigues (same map, less overhead)."""
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))[0]


def _log(r: np.ndarray) -> np.ndarray:
    """so3_log of one rotation (3, 3); near 180 degrees the general so3_log is the stable one."""
    if np.trace(r) < -0.9:
        return so3_log(r)
    return cv2.Rodrigues(np.ascontiguousarray(r, dtype=np.float64))[0].reshape(3)


def _robust_objective(r: np.ndarray, scale: float) -> float:
    return float(0.5 * scale ** 2 * np.log1p((r / scale) ** 2).sum())

@dataclass(frozen=True, eq=False)
class Fit:
    """One refinement's optimum: R, t (x2 = R @ x1 + t), view 2's delay, the objective, and
    the rotation's covariance (3, 3) in rad^2, left tangent (R = exp(d) R_hat), with the 3D
    prior and from the image data alone (inf where the images leave a direction free)."""
    R: np.ndarray
    t: np.ndarray
    delay: float
    objective: float
    iterations: int
    cov: np.ndarray
    cov_data: np.ndarray
    n_blocks: int
    cov_statistical: np.ndarray
    cov_bias_per_px2: np.ndarray


def refine(c: Correspondences, r0: np.ndarray, t0: np.ndarray | None,
                    r_prior: np.ndarray | None = None, prior_sigma_deg: float = 20.0,
                    prior_weight: float = 1.0, scale_px: float = 3.0, noise_px: float = 1.0,
                    max_iters: int = 50, time_offset: bool = False, block_frames: int = 5,
                    bias_px: float = 0.0) -> Fit:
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
    Returns a `Fit` (x2 = R @ x1 + t) with the rotation's covariance at the optimum (`_sandwich`,
    blocks of block_frames consecutive frames as the independent units).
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

    h1 = np.concatenate([c.u1, np.ones((len(c.u1), 1))], -1)
    h2 = np.concatenate([c.u2, np.ones((len(c.u2), 1))], -1)
    v2 = np.concatenate([c.v2, np.zeros((len(c.v2), 1))], -1) if use_delay else None
    k1i, k2it = np.linalg.inv(c.k1), np.linalg.inv(c.k2).T

    def residuals(r: np.ndarray, t: np.ndarray, delay: float, shift1: np.ndarray | None = None,
                  shift2: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        # sampson_distance, inlined on precomputed homogeneous points (the hot loop);
        # shift1/shift2 (3,): move every view-1/view-2 point (the bias sensitivity, `_sandwich`).
        f = k2it @ skew(t) @ r @ k1i
        hb = h2 - delay * v2 if use_delay else h2
        ha = h1 if shift1 is None else h1 + shift1
        hb = hb if shift2 is None else hb + shift2
        fu1 = ha @ f.T
        ftu2 = hb @ f
        num = (hb * fu1).sum(-1)
        den = fu1[:, 0] ** 2 + fu1[:, 1] ** 2 + ftu2[:, 0] ** 2 + ftu2[:, 1] ** 2
        data = sw * num / np.sqrt(np.maximum(den, 1e-300))
        prior = [prior_scale * _log(r @ r_prior.T) / sigma] if r_prior is not None else []
        if use_delay:
            prior.append(np.array([prior_scale * delay / c.dt]))
        return data, (np.concatenate(prior) if prior else np.zeros(0))

    def apply(r: np.ndarray, t: np.ndarray, delay: float, step: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float]:
        t_new = t + _tangent_basis(t) @ step[3:5]
        return _exp(step[:3]) @ r, t_new / np.linalg.norm(t_new), delay + (step[5] * c.dt if use_delay else 0.0)

    def objective(d: np.ndarray, p: np.ndarray) -> float:
        return _robust_objective(d, scale_px) + 0.5 * float(p @ p)

    delay = 0.0
    d, p = residuals(r, t, delay)
    obj = objective(d, p)
    lam = 1e-3
    it = 0
    for it in range(1, max_iters + 1):  # noqa: B007 (the count of iterations run is returned)
        jac = _central_jacobian(residuals, apply, r, t, delay, n_par)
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
    cov, cov_data, n_blocks, cov_stat, cov_bias = _sandwich(c, r, t, delay, residuals, apply, n_par, scale_px, noise_px,
                                        block_frames, bias_px)
    return Fit(r, t, float(delay), float(obj), it, cov, cov_data, n_blocks, cov_stat, cov_bias)


def _sandwich(c: Correspondences, r: np.ndarray, t: np.ndarray, delay: float, residuals, apply,
              n_par: int, scale_px: float, noise_px: float, block_frames: int, bias_px: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]:
    """Covariance (3, 3), rad^2, of the rotation (left tangent: R = exp(d) R_hat) at the optimum:
    with the prior, and from the data alone (inf where the images leave a direction free).

    Sandwich (M-estimator, two-way cluster-robust) form H^-1 M H^-1: H = J^T W J over all
    residuals (IRLS weights of the Cauchy loss on the data, 1 on the prior); M = the spread of
    the gradient contributions of independent units, clustered two ways (Cameron, Gelbach &
    Miller 2011): M = M_blocks + M_joints - M_points. Blocks of block_frames consecutive frames,
    because one hand's joints share a detection error (a shifted hand, the other camera's lag)
    and neighbouring frames share a pose; joints across all frames, because a monocular
    estimator misplaces a joint the same way frame after frame, differently in each view (a
    bias that shows only as a joint's residuals not averaging out). Joints or frames as
    independent units would promise an accuracy the data does not have. G/(G-1) corrects each
    sum's small-sample bias; M is clipped to positive semi-definite. The prior's rows count
    with variance noise_px^2 times their own information (a calibrated Gaussian prior).
    Returns (cov, cov_data, blocks, cov_statistical, cov_bias_per_px2): cov = cov_statistical
    + bias_px^2 * cov_bias_per_px2 (the two parts with the prior, for calibrating bias_px).

    A bias the fit absorbs leaves no trace in the residuals, so M cannot see all of it; it is
    propagated instead: every joint in every view is assumed moved by an unknown fixed offset
    of bias_px per image axis, and its effect on the gradient, G = sum over that joint's points
    of w J dr/du, adds bias_px^2 G G^T to M. This is what makes a narrow pair (whose R a
    small consistent distortion of one view's hand turns far) predict a large error.
    """
    d, p = residuals(r, t, delay)
    jac = _central_jacobian(residuals, apply, r, t, delay, n_par)
    jd, jp = jac[:len(d)], jac[len(d):]
    wd = 1.0 / (1.0 + (d / scale_px) ** 2)
    h_data = jd.T @ (wd[:, None] * jd)
    h_prior = jp.T @ jp
    score = (wd * d)[:, None] * jd  # (P, n_par) gradient contributions

    def clustered(labels: np.ndarray) -> tuple[np.ndarray, int]:
        _, idx = np.unique(labels, return_inverse=True)
        g = np.zeros((int(idx.max()) + 1 if len(idx) else 0, n_par))
        np.add.at(g, idx, score)
        return g.T @ g * (len(g) / max(len(g) - 1, 1)), len(g)

    frame = c.frame if c.frame is not None else np.arange(len(d))
    m_blocks, n_blocks = clustered(frame // max(block_frames, 1))
    m_bias = np.zeros((n_par, n_par))
    if c.joint is not None:
        eps = 1e-3
        for view in (1, 2):
            for axis in (0, 1):
                shift = np.zeros(3)
                shift[axis] = eps
                dp_, _ = residuals(r, t, delay, *((shift, None) if view == 1 else (None, shift)))
                dm_, _ = residuals(r, t, delay, *((-shift, None) if view == 1 else (None, -shift)))
                du = (dp_ - dm_) / (2 * eps)  # (P,) d residual / d (pixel of its own point)
                g = np.zeros((int(c.joint.max()) + 1, n_par))
                np.add.at(g, c.joint, (wd * du)[:, None] * jd)
                m_bias += g.T @ g
    meat = m_blocks
    if c.joint is not None:
        m_joints, _ = clustered(c.joint)
        m_points, _ = clustered(np.arange(len(d)))
        w, v = np.linalg.eigh(m_blocks + m_joints - m_points)
        meat = (v * np.clip(w, 0.0, None)) @ v.T
    nan = np.full((3, 3), np.inf)

    def inv(a: np.ndarray) -> np.ndarray | None:
        try:
            w, v = np.linalg.eigh(0.5 * (a + a.T))
        except np.linalg.LinAlgError:
            return None
        if w.max() <= 0 or w.min() <= 1e-12 * w.max():
            return None
        return (v / w) @ v.T

    hi = inv(h_data + h_prior)
    stat = nan if hi is None else (hi @ (meat + noise_px ** 2 * h_prior) @ hi)[:3, :3]
    per_px2 = nan if hi is None else (hi @ m_bias @ hi)[:3, :3]
    hd = inv(h_data)
    cov_data = nan if hd is None else (hd @ (meat + bias_px ** 2 * m_bias) @ hd)[:3, :3]
    return stat + bias_px ** 2 * per_px2, cov_data, n_blocks, stat, per_px2


def combined(c: Correspondences, starts: dict[str, tuple[np.ndarray, np.ndarray | None]],
             r_prior: np.ndarray | None, threshold_px: float, scale_px: float,
             prior_sigma_deg: float, prior_weight: float, time_offset: bool,
             noise_px: float, bias_px: float = 0.0) -> Combined:
    """Refine from every start, keep the lowest objective, then settle the twisted-pair
    ambiguity (Sampson error cannot tell R from R rotated 180 deg about t) by cheirality.

    Another start's optimum within a likelihood-ratio margin of the best one (objective
    difference under noise_px^2 * chi2_3(90%) / 2) is a minimum the data cannot exclude; its
    angle to the best one (up to the twisted pair) is reported as ambiguity_deg."""
    fits = {name: refine(c, r0, t0, r_prior, prior_sigma_deg, prior_weight, scale_px,
                         noise_px=noise_px, time_offset=time_offset, bias_px=bias_px)
            for name, (r0, t0) in starts.items()}
    name = min(fits, key=lambda k: fits[k].objective)
    best = fits[name]
    r, t, delay, it = best.R, best.t, best.delay, best.iterations
    margin = noise_px ** 2 * 6.25 / 2.0  # chi-square, 3 dof, 90 %
    ambiguity = 0.0
    for other in fits.values():
        if other is not best and other.objective - best.objective < margin:
            twisted = _twist(other.R, other.t)
            angle = min(_angle_deg(other.R, r), _angle_deg(twisted, r))
            if angle > 0.5:  # the same minimum reached twice is no ambiguity
                ambiguity = max(ambiguity, angle)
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
    q = r_c @ r.T  # identity, or the twist: carry the covariance over (left tangent)
    return Combined(R=r_c, t=t_c, start=name, time_offset=float(delay) if fitted_delay else None,
                    n_inliers=n_inl, inlier_ratio=n_inl / max(len(d), 1),
                    median_sampson_px=float(np.median(d[inl])) if n_inl else float("nan"),
                    median_sampson_all_px=float(np.median(d)) if len(d) else float("nan"),
                    cheirality_ratio=cheir, iterations=it, reasons=tuple(reasons),
                    cov=_carry(q, best.cov), cov_data=_carry(q, best.cov_data), n_blocks=best.n_blocks,
                    ambiguity_deg=float(ambiguity), cov_statistical=_carry(q, best.cov_statistical),
                    cov_bias_per_px2=_carry(q, best.cov_bias_per_px2))


def _carry(q: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance of R_hat's left tangent carried to q @ R_hat's (inf stays inf)."""
    return q @ cov @ q.T if np.isfinite(cov).all() else cov


def _twist(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The twisted-pair partner of R: rotated 180 degrees about the baseline t."""
    t = t / max(np.linalg.norm(t), _EPS)
    return (2.0 * np.outer(t, t) - np.eye(3)) @ r


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(a @ b.T))))


def _central_jacobian(residuals, apply, r, t, delay, n_par: int, h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian (n_residuals, n_par) of the stacked data and prior residuals
    at (r, t, delay), perturbing the first n_par of the 6 parameters by +-h. Shared by the
    refinement's Gauss-Newton steps and its covariance at the optimum."""
    cols = []
    for k in range(n_par):
        step = np.zeros(6)
        step[k] = h
        dp, pp = residuals(*apply(r, t, delay, step))
        dm, pm = residuals(*apply(r, t, delay, -step))
        cols.append(np.concatenate([dp - dm, pp - pm]) / (2 * h))
    return np.stack(cols, 1)
