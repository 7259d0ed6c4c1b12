"""S2DHand pseudo-labelling and rotation bookkeeping (paper section 4), batched torch in and out.

Paper names, in the order the adaptation loop uses them (DESIGN.md, "S2DHand adaptation"):

- `initial_rotation`: R0 = mean on SO(3) of per-pair rot(J1_i, J2_i) (section 4.1);
- `attention_weights`, `attention_merge`: attention-based merging, ABM (section 4.3);
- `rotation_refine`: rotation-guided refinement, RGR (section 4.4), all pairs of a batch
  at once with exact gradients (autograd through a differentiable Kabsch, `rot`);
- `pseudo_labels`: y = alpha * y_abm + (1 - alpha) * y_rgr, with the ablation switches;
- `batch_rotation`, `update_rotation`: R <- mean_SO(3)(eta R, (1 - eta) batch mean rot).

Conventions (DESIGN.md): joints are root-relative row vectors (B, 21, 3), any unit (the
functions are unit-free; mm in the product), both views in the same unit; confidences
(B, 21) are heatmap maxima, the only reliability signal used (no ground-truth visibility,
boxes or hand side, which the reference code reads). Every R maps view-1 camera coordinates
to view-2: x2 = R @ x1, rows J2 ≈ J1 @ R.T.

One Kabsch, one rotation mean, one fusion (STYLE.md): everything non-differentiable goes
through `handpose.geometry` on numpy copies; the only torch rotation fit is `rot`, Horn's
quaternion form of the same reflection-free Kabsch, used where gradients are needed (RGR),
and tested equal to `handpose.geometry.kabsch`.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import torch

from adapter.lbfgs import lbfgs_minimise
from handpose.geometry import bone_length, fuse, kabsch, matrix_to_quaternion, mean_rotation, wrist_align
from handpose.rotation import robust_mean_rotation
from handpose.skeleton import REFERENCE_BONE

__all__ = [
    "initial_rotation", "batch_rotation", "update_rotation",
    "attention_weights", "relative_scale", "attention_merge",
    "rot", "rgr_objective", "rotation_refine", "pseudo_labels",
]

_EPS = 1e-12
SCALES = ("rms", "lsq", "bone")  # relative_scale's methods


# --------------------------------------------------------------------------- helpers

def _np(x: torch.Tensor | np.ndarray) -> np.ndarray:
    if torch.is_tensor(x):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _dtype(like: torch.Tensor | np.ndarray) -> torch.dtype:
    """The float dtype results take: a float tensor's own, float64 otherwise."""
    return like.dtype if torch.is_tensor(like) and like.is_floating_point() else torch.float64


def _out(x: np.ndarray, like: torch.Tensor | np.ndarray) -> torch.Tensor:
    """numpy -> tensor with `like`'s float dtype and device (see `_dtype`)."""
    return torch.as_tensor(x, dtype=_dtype(like), device=like.device if torch.is_tensor(like) else None)


def _rotations_like(r: torch.Tensor | np.ndarray) -> np.ndarray:
    """R (3, 3) or (B, 3, 3) as float64 numpy, projected onto SO(3) (a float32 R drifts)."""
    r = _np(r)
    return mean_rotation(r[..., None, :, :])


# --------------------------------------------------------------------------- the rotation R

def batch_rotation(j1: torch.Tensor, j2: torch.Tensor, weights: torch.Tensor | None = None,
                   robust: bool = False, center: bool = True) -> torch.Tensor:
    """Mean on SO(3) of the per-pair Kabsch rotations rot(J1_i, J2_i); R maps view 1 to
    view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T).

    j1, j2: (B, 21, 3) root-relative, any unit (wrist-aligned again here, as the paper does).
    weights: None; (B,) per-pair weights for the mean; or (B, 21) per-joint weights for each
    pair's Kabsch (e.g. conf1 * conf2), a pair then counting with its mean joint weight.
    robust: `handpose.rotation.robust_mean_rotation` (geodesic median + Cauchy) instead of
    the chordal mean `handpose.geometry.mean_rotation` (the paper's plain average).
    center: also remove each pair's centroid before Kabsch (the project default: a wrist
    error is a common offset of all joints, which centring removes; the reference does not).
    Returns (3, 3), det +1, dtype/device of j1.
    """
    a = wrist_align(_np(j1))
    b = wrist_align(_np(j2))
    w_joint, w_pair = None, None
    if weights is not None:
        w = np.clip(np.nan_to_num(_np(weights)), 0.0, None)
        if w.shape == a.shape[:1]:
            w_pair = w
        elif w.shape == a.shape[:2]:
            w_joint, w_pair = w, w.mean(-1)
        else:
            raise ValueError(f"weights must be (B,) or (B, 21), got {w.shape}")
    rs = kabsch(a, b, w_joint, center=center)
    r = robust_mean_rotation(rs, w_pair) if robust else mean_rotation(rs, w_pair)
    return _out(r, j1)


def initial_rotation(j1: torch.Tensor, j2: torch.Tensor, weights: torch.Tensor | None = None,
                     robust: bool = False, center: bool = True) -> torch.Tensor:
    """Paper step "Initialise R": R0 = mean_i rot(J1_i, J2_i) over the N unlabeled pairs'
    wrist-aligned predictions, a mean of rotations (not element-wise). R0 maps view 1 to
    view 2 (x2 = R0 @ x1, rows J2 ≈ J1 @ R0.T).

    j1, j2: (N, 21, 3) root-relative, any unit. See `batch_rotation` for weights, robust
    and center (the same computation over the whole data set). Returns (3, 3), det +1.
    """
    return batch_rotation(j1, j2, weights=weights, robust=robust, center=center)


def update_rotation(r: torch.Tensor, batch_r: torch.Tensor, momentum: float = 0.999) -> torch.Tensor:
    """Paper step "Update R": R <- mean_SO(3)(momentum * R, (1 - momentum) * batch_R).

    r, batch_r: (3, 3) rotations mapping view 1 to view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T);
    batch_r is the batch mean rotation (`batch_rotation` of the teacher's predictions).
    The weighted chordal mean of the two (`handpose.geometry.mean_rotation`) stays on SO(3)
    exactly, unlike the reference's blend of unaligned quaternions; for a small angle
    theta between them R moves about (1 - momentum) * theta toward batch_r (less near 180°).
    Returns (3, 3), det +1, dtype/device of r.
    """
    if not 0.0 <= momentum <= 1.0:
        raise ValueError(f"momentum must be in [0, 1], got {momentum}")
    rs = np.stack([_rotations_like(r), _rotations_like(batch_r)])
    return _out(mean_rotation(rs, np.array([momentum, 1.0 - momentum])), r)


# --------------------------------------------------------------------------- ABM

def attention_weights(conf1: torch.Tensor, conf2: torch.Tensor, beta: float = math.inf
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint-wise attention (paper eq. 5): w_j^v = beta^{h_j^v} / sum_v beta^{h_j^v}.

    conf1, conf2: (B, 21) heatmap maxima max(h_j^v). beta > 0: 1 gives the plain average,
    e a softmax, inf picks the more confident view per joint. Computed as a softmax of
    conf * log(beta), stable for any finite beta. At beta = inf an exact tie splits 0.5 /
    0.5 (the reference adds both views on a tie, which doubles the joint). A NaN confidence
    counts as 0. Returns (w1, w2), each (B, 21), w1 + w2 = 1.
    """
    c1, c2 = torch.as_tensor(conf1), torch.as_tensor(conf2)
    dtype = c1.dtype if c1.is_floating_point() else torch.get_default_dtype()
    c = torch.nan_to_num(torch.stack([c1, c2]).to(dtype), nan=0.0)
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if math.isinf(beta):
        top = (c == c.amax(0, keepdim=True)).to(c.dtype)
        w = top / top.sum(0, keepdim=True)
    else:
        w = torch.softmax(c * math.log(beta), dim=0)
    return w[0], w[1]


def relative_scale(j1: torch.Tensor, j2: torch.Tensor, r: torch.Tensor, method: str = "rms"
                   ) -> torch.Tensor:
    """Per-pair factor s with s * (J2 mapped into view 1) ≈ J1 in size; R maps view 1 to view 2
    (x2 = R @ x1, rows J2 ≈ J1 @ R.T, so J2 mapped into view 1 is J2 @ R).

    method "rms" (default): the ratio of the two skeletons' RMS joint radii about the wrist,
    s = ||J1|| / ||J2||, all 21 joints and independent of R (a rotation keeps lengths).
    "lsq": least squares over all joints, s = <J1, J2 R> / <J2 R, J2 R>; it is exact for
    well-oriented views, but it is the RMS ratio times the cosine of the views' disagreement,
    so where the teacher's two skeletons point apart (or R is off) it shrinks view 2 and the
    merged label mixes two sizes: on the pre-trained teacher's headset predictions its ABM
    labels were worse than the teacher's own, "rms" better (measured: docs/results/study_*.md).
    "bone": the reference's ratio of one bone (0 -> 9), noisy (one bone's error becomes the
    whole skeleton's scale error; docs/results/README.md, "S2DHand adaptation").
    Guards: "lsq" falls back to the RMS ratio where the fit is not positive (contradictory
    views); any view that is all-zero (or a zero-length bone) gives s = 1.
    (B, 21, 3), R (3, 3) or (B, 3, 3) -> (B,).
    """
    a = wrist_align(_np(j1))
    b = wrist_align(_np(j2)) @ _rotations_like(r)
    na2, nb2 = (a * a).sum((-2, -1)), (b * b).sum((-2, -1))
    ratio = np.where((nb2 > _EPS) & (na2 > _EPS), np.sqrt(na2 / np.maximum(nb2, _EPS)), 1.0)
    if method == "rms":
        s = ratio
    elif method == "lsq":
        num = (a * b).sum((-2, -1))
        s = np.where((nb2 > _EPS) & (num > _EPS * np.maximum(nb2, 1.0)), num / np.maximum(nb2, _EPS), ratio)
    elif method == "bone":
        la, lb = bone_length(a, REFERENCE_BONE), bone_length(b, REFERENCE_BONE)
        s = np.where((la > _EPS) & (lb > _EPS), la / np.maximum(lb, _EPS), 1.0)
    else:
        raise ValueError(f"method must be one of {SCALES}, got {method!r}")
    return _out(s, j1)


def attention_merge(j1: torch.Tensor, j2: torch.Tensor, conf1: torch.Tensor, conf2: torch.Tensor,
                    r: torch.Tensor, beta: float = math.inf, scale: str = "rms"
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention-based merging (paper eq. 6): y1 = w1 ⊙ J1 + w2 ⊙ (J2 mapped into view 1),
    y2 = w1 ⊙ (J1 mapped into view 2) + w2 ⊙ J2. R maps view 1 to view 2 (x2 = R @ x1,
    rows J2 ≈ J1 @ R.T).

    j1, j2: (B, 21, 3) teacher predictions, root-relative, any unit; conf1, conf2: (B, 21)
    heatmap maxima; beta as in `attention_weights`; R (3, 3) or (B, 3, 3). Before merging,
    view 2 is brought to view 1's scale by `relative_scale` (`scale`: "rms", the ratio of RMS
    joint radii, the default; "lsq", least squares; "bone", the reference's 0 -> 9 bone
    ratio) and y2 is scaled
    back, so each label keeps its own view's scale. The merge itself is the project's one
    fusion, `handpose.geometry.fuse`. Exactly consistent views (J2 = s J1 R^T, any s > 0)
    come back unchanged. Returns (y1, y2), (B, 21, 3), dtype/device of j1.
    """
    w1, w2 = attention_weights(conf1, conf2, beta)
    s = _np(relative_scale(j1, j2, r, scale))[:, None, None]
    a = wrist_align(_np(j1))
    b = wrist_align(_np(j2))
    y1, y2 = fuse(a, s * b, _rotations_like(r), _np(w1), _np(w2))
    return _out(y1, j1), _out(y2 / s, j1)


# --------------------------------------------------------------------------- differentiable rot

def _horn_matrix(h: torch.Tensor) -> torch.Tensor:
    """Horn's 4x4 symmetric matrix of a cross-covariance H = sum_i a_i b_i^T (..., 3, 3):
    its top eigenvector is the unit quaternion (w, x, y, z) of the rotation maximising
    sum_i b_i . R a_i over SO(3), i.e. Kabsch with the reflection correction built in."""
    sxx, sxy, sxz = h[..., 0, 0], h[..., 0, 1], h[..., 0, 2]
    syx, syy, syz = h[..., 1, 0], h[..., 1, 1], h[..., 1, 2]
    szx, szy, szz = h[..., 2, 0], h[..., 2, 1], h[..., 2, 2]
    rows = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, syy - sxx - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, szz - sxx - syy],
    ]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


class _TopEigenvector(torch.autograd.Function):
    """Unit eigenvector of the largest eigenvalue of symmetric (..., 4, 4) matrices.

    Backward is first-order perturbation theory for that one eigenvector,
    dq = sum_k v_k (v_k^T dN q) / (lambda_top - lambda_k), written here instead of torch's
    eigh backward, which divides by every eigenvalue gap (0/0 = NaN for the repeated lower
    eigenvalues of a flat or collinear hand). Where the top gap itself vanishes (rotation
    not determined: all-zero, identical or collinear joints) that direction gets no
    gradient rather than an infinite one. An all-zero matrix gives the identity quaternion,
    as `handpose.geometry.kabsch` gives the identity for an all-zero H.
    """

    @staticmethod
    def forward(ctx, n: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        lam, v = torch.linalg.eigh(n)
        q = v[..., :, -1]
        size = lam.abs().amax(-1, keepdim=True)
        zero = size[..., 0] <= _EPS
        q = torch.where(zero[..., None], torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=n.dtype, device=n.device), q)
        q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0: a fixed sign, as geometry does
        gap = lam[..., -1:] - lam[..., :-1]
        ok = (gap > 1e-10 * size) & ~zero[..., None]
        inv_gap = torch.where(ok, 1.0 / torch.where(ok, gap, torch.ones_like(gap)), torch.zeros_like(gap))
        ctx.save_for_backward(v[..., :, :-1], q, inv_gap)
        return q

    @staticmethod
    def backward(ctx, gq: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        others, q, inv_gap = ctx.saved_tensors
        c = (others.transpose(-1, -2) @ gq[..., None])[..., 0] * inv_gap
        gn = (others @ c[..., None]) @ q[..., None, :]
        return 0.5 * (gn + gn.transpose(-1, -2))


def _quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) as (w, x, y, z) -> rotations (..., 3, 3), differentiable
    (the same formula as `handpose.geometry.quaternion_to_matrix`)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _rot_quaternion(j1: torch.Tensor, j2: torch.Tensor, weights: torch.Tensor | None = None,
                    center: bool = True) -> torch.Tensor:
    """Quaternion (..., 4), w >= 0, of rot(J1, J2) (x2 = R @ x1), differentiable."""
    if weights is None:
        weights = torch.ones(j1.shape[:-1], dtype=j1.dtype, device=j1.device)
    w = weights.clamp(min=0.0)
    if center:
        total = w.sum(-1, keepdim=True).clamp(min=_EPS)[..., None]
        j1 = j1 - (w[..., None] * j1).sum(-2, keepdim=True) / total
        j2 = j2 - (w[..., None] * j2).sum(-2, keepdim=True) / total
    h = (w[..., None] * j1).transpose(-1, -2) @ j2
    return _TopEigenvector.apply(_horn_matrix(h))


def rot(j1: torch.Tensor, j2: torch.Tensor, weights: torch.Tensor | None = None,
        center: bool = True) -> torch.Tensor:
    """Differentiable Kabsch: the rotation R with J2 ≈ J1 @ R.T (x2 = R @ x1), det +1.

    The same least-squares rotation as `handpose.geometry.kabsch` (same arguments, tested
    equal), computed by Horn's quaternion method so that it has a well-behaved gradient
    (see `_TopEigenvector`); use it only where gradients are needed. j1, j2: (..., N, 3);
    weights (..., N) >= 0. Returns (..., 3, 3).
    """
    return _quaternion_to_matrix(_rot_quaternion(j1, j2, weights, center))


# --------------------------------------------------------------------------- RGR

def _target_quaternion(r: torch.Tensor | np.ndarray, batch: int) -> torch.Tensor:
    q = matrix_to_quaternion(_rotations_like(r))
    return torch.as_tensor(np.broadcast_to(q, (batch, 4)).copy(), dtype=torch.float64)


def _frobenius_sq(q: torch.Tensor, q0: torch.Tensor) -> torch.Tensor:
    """||R(q0) - R(q)||_F^2 = 8 (1 - (q0.q)^2) = 8 |vec(q0* q)|^2, the last form accurate
    near 0 (1 - (q0.q)^2 would lose everything below ~1e-16). (B, 4), (B, 4) -> (B,)."""
    w0, v0 = q0[..., :1], q0[..., 1:]
    w, v = q[..., :1], q[..., 1:]
    vec = w0 * v - w * v0 - torch.linalg.cross(v0, v)
    return 8.0 * (vec * vec).sum(-1)


def rgr_objective(j1: torch.Tensor, j2: torch.Tensor, r: torch.Tensor, center: bool = True) -> torch.Tensor:
    """The RGR objective ||R - rot(J1, J2)||_F per pair (paper eq. 7), R mapping view 1 to
    view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T). Computed exactly as `rotation_refine` sees it.
    j1, j2: (B, 21, 3) any unit; R (3, 3) or (B, 3, 3). Returns (B,) float64, in [0, 2√2]."""
    with torch.no_grad():
        a = torch.as_tensor(wrist_align(_np(j1)))
        b = torch.as_tensor(wrist_align(_np(j2)))
        f = _frobenius_sq(_rot_quaternion(a, b, center=center), _target_quaternion(r, len(a)))
    return f.clamp(min=0.0).sqrt()


def _determined(x: torch.Tensor, batch: int, center: bool) -> torch.Tensor:
    """(B,) True where rot(J1, J2) of the (normalised, wrist-free) start is determined: the
    top eigenvalue of Horn's matrix is separated from the next. Where it is not (all-zero,
    identical or collinear joints in a view) the objective's value depends on an arbitrary
    choice inside the eigenspace and its descent directions are meaningless, so RGR leaves
    such a pair as it is."""
    x = x.view(batch, -1, 3)
    half = x.shape[1] // 2
    root = torch.zeros(batch, 1, 3, dtype=x.dtype)
    p1, p2 = torch.cat([root, x[:, :half]], 1), torch.cat([root, x[:, half:]], 1)
    if center:
        p1, p2 = p1 - p1.mean(-2, keepdim=True), p2 - p2.mean(-2, keepdim=True)
    lam = torch.linalg.eigvalsh(_horn_matrix(p1.transpose(-1, -2) @ p2))
    return (lam[:, -1] - lam[:, -2]) > 1e-6 * lam.abs().amax(-1).clamp(min=_EPS)


def _refinement_objective(x: torch.Tensor, q0: torch.Tensor, x0: torch.Tensor, lam: float, center: bool
                          ) -> torch.Tensor:
    """`rotation_refine`'s objective on x (B, 2 * 20 * 3), both views' joints but the wrist (kept
    at the origin) in units of each view's RMS joint radius: ||R - rot(J1, J2)||_F^2 with R
    given as its quaternion q0 (B, 4), plus lam * the mean squared displacement from x0. (B,)"""
    batch = x.shape[0]
    n_free = x.shape[1] // 6
    x = x.view(batch, 2 * n_free, 3)
    zero_root = torch.zeros(batch, 1, 3, dtype=torch.float64)
    p1 = torch.cat([zero_root, x[:, :n_free]], 1)
    p2 = torch.cat([zero_root, x[:, n_free:]], 1)
    f = _frobenius_sq(_rot_quaternion(p1, p2, center=center), q0)
    if lam:
        f = f + lam * ((x.view(batch, -1) - x0) ** 2).sum(-1) / (2 * n_free)
    return f


def rotation_refine(j1: torch.Tensor, j2: torch.Tensor, r: torch.Tensor, iters: int = 20,
                    lam: float = 0.0, center: bool = True, history: int = 10
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation-guided refinement (paper eq. 7): argmin over (J1, J2) of ||R - rot(J1, J2)||_F,
    started from the teacher's (j1, j2). R maps view 1 to view 2 (x2 = R @ x1, rows
    J2 ≈ J1 @ R.T); (3, 3) or (B, 3, 3).

    j1, j2: (B, 21, 3) root-relative, any unit. The whole batch is refined at once by the
    paper's quasi-Newton method, a batched L-BFGS (adapter.lbfgs: per pair its own memory,
    step and line search; the objective is separable), `iters` iterations at most, on
    ||R - rot||_F^2 (same minimisers, smooth at 0) with exact gradients by autograd through
    `rot`. The wrist stays at the origin (outputs stay root-relative); each view is optimised
    in units of its RMS joint radius (unit-free).

    The objective is scale-invariant and has 3 degrees of freedom against 120 unknowns, so
    its minimisers form a large set; what keeps the labels near the teacher's prediction is
    the start and the few iterations (as in the paper), plus, optionally, lam * the mean
    squared joint displacement in RMS-radius units (default 0, the paper's objective).
    Guarantees: per pair the best point seen is returned, so the objective never rises (a
    pair that cannot improve comes back as it started); a pair already consistent to the
    input dtype's precision is returned unchanged; degenerate pairs (all-zero, identical
    or collinear joints, where rot is not determined) are returned unchanged, never NaN.
    No step is longer than a quarter of the RMS joint radius.
    Returns (y1, y2), (B, 21, 3), dtype/device of j1.
    """
    a = wrist_align(_np(j1))
    b = wrist_align(_np(j2))
    batch = len(a)
    ftol = 64.0 * torch.finfo(_dtype(j1)).eps ** 2  # "consistent" to the input's precision
    radius = np.sqrt((np.stack([a, b], 1) ** 2).sum(-1).mean(-1))  # (B, 2) RMS joint radius
    radius = np.where(radius > _EPS, radius, 1.0)
    x0 = torch.as_tensor(np.concatenate([(a / radius[:, 0, None, None])[:, 1:],
                                         (b / radius[:, 1, None, None])[:, 1:]], 1).reshape(batch, -1))
    q0 = _target_quaternion(r, batch)
    objective = partial(_refinement_objective, q0=q0, x0=x0, lam=lam, center=center)
    # No step longer than a quarter of the RMS joint radius (ordinary steps are a few
    # hundredths; the cap only tames near-degenerate pairs).
    best_x, best_f, f_start = lbfgs_minimise(objective, x0, iters, ftol=ftol, history=history, max_step=0.25,
                                             eligible=_determined(x0, batch, center))
    y = best_x.view(batch, 2, -1, 3).numpy()
    y1 = np.concatenate([np.zeros((batch, 1, 3)), y[:, 0]], 1) * radius[:, 0, None, None]
    y2 = np.concatenate([np.zeros((batch, 1, 3)), y[:, 1]], 1) * radius[:, 1, None, None]
    # Pairs never improved get their input back bit for bit (not via the radius round trip).
    moved = (best_f < f_start).numpy()[:, None, None]
    return _out(np.where(moved, y1, a), j1), _out(np.where(moved, y2, b), j1)


# --------------------------------------------------------------------------- pseudo-labels

def pseudo_labels(j1: torch.Tensor, j2: torch.Tensor, conf1: torch.Tensor, conf2: torch.Tensor,
                  r: torch.Tensor, alpha: float = 0.7, beta: float = math.inf,
                  use_abm: bool = True, use_rgr: bool = True, iters: int = 20,
                  scale: str = "rms", lam: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-labels (paper eq. 8): y = alpha * y_abm + (1 - alpha) * y_rgr, per view.

    j1, j2: (B, 21, 3) teacher predictions, root-relative, any unit; conf1, conf2: (B, 21)
    heatmap maxima; R (3, 3) maps view 1 to view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T).
    alpha = 0.7, beta = inf are the paper's defaults; iters, lam go to `rotation_refine`,
    scale to `attention_merge`. Ablation switches (paper Table 3): only ABM -> y_abm; only
    RGR -> y_rgr; neither -> the teacher's own (wrist-aligned) predictions (j1, j2), the
    "baseline" row, where the student is pulled toward the teacher alone.
    Returns (y1, y2), (B, 21, 3), dtype/device of j1, no gradient.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if use_abm:
        abm1, abm2 = attention_merge(j1, j2, conf1, conf2, r, beta=beta, scale=scale)
    if use_rgr:
        rgr1, rgr2 = rotation_refine(j1, j2, r, iters=iters, lam=lam)
    if use_abm and use_rgr:
        return alpha * abm1 + (1 - alpha) * rgr1, alpha * abm2 + (1 - alpha) * rgr2
    if use_abm:
        return abm1, abm2
    if use_rgr:
        return rgr1, rgr2
    return (_out(wrist_align(_np(j1)), j1), _out(wrist_align(_np(j2)), j1))
