"""Joint rotation averaging over three or more cameras: pair rotations made cycle consistent
(R_jk @ R_ij ≈ R_ik), the pair that breaks a cycle found and replaced.

Every camera c gets an absolute rotation A_c (x_c = A_c @ x_ref, A_ref = I) and every pair's
rotation becomes A_j @ A_i.T. Pairs count by their predicted errors (isotropic weight
1 / sigma^2, sigma from the 90 % predicted error of a 3D rotation error: pred / 2.5); the
start is the most trusted spanning tree (Kruskal on sigma), so a pair left out of it starts
with its whole disagreement and the Cauchy-weighted IRLS (Chatterjee & Govindu, "Efficient
and robust large-scale rotation averaging", 2013, linearised on SO(3)) keeps it from
dragging the others. With one cycle only (three cameras) the data cannot say which pair is
wrong; the least trusted one is blamed, the most likely culprit when one pair is bad.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from handpose.geometry import rotation_angle
from handpose.rotation.so3 import so3_exp, so3_log

# |d| of a 3D rotation error d ~ N(0, s^2 I): its 90 % quantile is 2.5 s (chi, 3 dof).
_Q90_TO_SIGMA = 1.0 / 2.5


@dataclass(frozen=True, eq=False)
class Averaged:
    """The consistent rotations. absolute: (C, 3, 3), x_c = A_c @ x_ref; pairs: (i, j) ->
    A_j @ A_i.T (x_j = R @ x_i) for every measured pair; residual_deg: angle between each
    measured and consistent pair rotation; predicted_error_deg: the consistent pair's predicted
    error (the better of its own and the chain through the others); inconsistent: pairs
    farther from the consistent rotation than the best two-pair chain through another camera
    allows (its predicted error), i.e. the others say the pair is wrong; their rotation is
    replaced by the consistent one; cycles_deg: (i, j, k) -> closure angle of the measured rotations,
    angle(R_ik^T R_jk R_ij), for every measured triangle."""
    absolute: np.ndarray
    pairs: dict[tuple[int, int], np.ndarray]
    residual_deg: dict[tuple[int, int], float]
    predicted_error_deg: dict[tuple[int, int], float]
    inconsistent: tuple[tuple[int, int], ...]
    cycles_deg: dict[tuple[int, int, int], float]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (pairs as 'i-j' keys, matrices as nested lists)."""
        key = lambda k: "-".join(map(str, k))  # noqa: E731
        return {"absolute": np.round(self.absolute, 10).tolist(),
                "pairs": {key(k): np.round(v, 10).tolist() for k, v in self.pairs.items()},
                "residual_deg": {key(k): v for k, v in self.residual_deg.items()},
                "predicted_error_deg": {key(k): (v if np.isfinite(v) else None)
                                        for k, v in self.predicted_error_deg.items()},
                "inconsistent": [key(k) for k in self.inconsistent],
                "cycles_deg": {key(k): v for k, v in self.cycles_deg.items()}}


def _pair(rotations: Mapping[tuple[int, int], np.ndarray], i: int, j: int) -> np.ndarray | None:
    """Measured x_j = R @ x_i, from (i, j) or the inverse of (j, i)."""
    if (i, j) in rotations:
        return np.asarray(rotations[(i, j)], dtype=np.float64)
    if (j, i) in rotations:
        return np.asarray(rotations[(j, i)], dtype=np.float64).T
    return None


def cycle_errors_deg(rotations: Mapping[tuple[int, int], np.ndarray]) -> dict[tuple[int, int, int], float]:
    """Closure angle (degrees) angle(R_ik^T R_jk R_ij) of every triangle i < j < k whose three
    pairs are measured; 0 for consistent rotations."""
    cams = sorted({c for k in rotations for c in k})
    out = {}
    for i, j, k in itertools.combinations(cams, 3):
        r_ij, r_jk, r_ik = _pair(rotations, i, j), _pair(rotations, j, k), _pair(rotations, i, k)
        if r_ij is not None and r_jk is not None and r_ik is not None:
            out[(i, j, k)] = float(rotation_angle(r_ik, r_jk @ r_ij))
    return out


def average_rotations(rotations: Mapping[tuple[int, int], np.ndarray],
                      predicted_error_deg: Mapping[tuple[int, int], float] | None = None,
                      reference: int = 0, iters: int = 30, cauchy_scale: float = 2.0) -> Averaged:
    """Cycle-consistent rotations from measured pair rotations.

    rotations: (i, j) -> R (3, 3) with x_j = R @ x_i (cameras are integers; every camera must
    be reachable). predicted_error_deg: (i, j) -> the pair's predicted error (degrees, 90 %),
    default 5 for all; inf or NaN pairs are not used. cauchy_scale: in units of a pair's sigma.
    """
    pred = {k: float(predicted_error_deg[k]) if predicted_error_deg is not None and k in predicted_error_deg
            else 5.0 for k in rotations}
    edges = [k for k in rotations if np.isfinite(pred[k]) and k[0] != k[1]]
    cams = sorted({c for k in rotations for c in k} | {reference})
    index = {c: n for n, c in enumerate(cams)}
    sigma = {k: np.radians(max(pred[k], 0.1) * _Q90_TO_SIGMA) for k in edges}  # rad, like log()
    absolute = _spanning_tree(rotations, edges, sigma, cams, index, reference)
    w_robust = {k: 1.0 for k in edges}
    for _ in range(iters):
        # Linearised: r_ij(A) ≈ r0 + Rhat_ij^T d_j - d_i, with A_c <- exp(d_c) A_c.
        a = np.zeros((3 * len(cams), 3 * len(cams)))
        b = np.zeros(3 * len(cams))
        for k in edges:
            i, j = index[k[0]], index[k[1]]
            r_hat = absolute[j] @ absolute[i].T
            r0 = so3_log(np.asarray(rotations[k]).T @ r_hat)
            e = np.linalg.norm(r0) / sigma[k]
            w_robust[k] = 1.0 / (1.0 + (e / cauchy_scale) ** 2)
            w = w_robust[k] / sigma[k] ** 2
            blocks = {j: r_hat.T, i: -np.eye(3)}
            for p, bp in blocks.items():
                b[3 * p:3 * p + 3] += w * bp.T @ r0
                for q, bq in blocks.items():
                    a[3 * p:3 * p + 3, 3 * q:3 * q + 3] += w * bp.T @ bq
        ref = index[reference]
        keep = np.r_[0:3 * ref, 3 * ref + 3:3 * len(cams)]
        a_k = a[np.ix_(keep, keep)] + 1e-9 * np.eye(len(keep))
        delta = np.zeros(3 * len(cams))
        delta[keep] = -np.linalg.solve(a_k, b[keep])
        absolute = np.stack([so3_exp(delta[3 * n:3 * n + 3]) @ absolute[n] for n in range(len(cams))])
        if np.abs(delta).max() < 1e-10:
            break
    pairs = {k: absolute[index[k[1]]] @ absolute[index[k[0]]].T for k in rotations}
    residual = {k: float(rotation_angle(np.asarray(rotations[k]), pairs[k])) for k in rotations}
    chain = _chain_errors(edges, pred, cams)
    inconsistent = []
    consistent_pred = {}
    for k in rotations:
        # Inconsistent: farther from the consistent rotation than the other pairs' own chain
        # allows (their 90 % bound), whatever the pair's own prediction says.
        other = chain.get(k, float("inf"))
        bad = k not in edges or residual[k] > other
        if bad and np.isfinite(other):
            inconsistent.append(k)
            consistent_pred[k] = other
        else:
            consistent_pred[k] = min(pred[k], other) if np.isfinite(other) else pred[k]
    return Averaged(absolute=absolute, pairs=pairs, residual_deg=residual, predicted_error_deg=consistent_pred,
                    inconsistent=tuple(sorted(inconsistent)), cycles_deg=cycle_errors_deg(rotations))


def _spanning_tree(rotations, edges, sigma, cams, index, reference) -> np.ndarray:
    """Absolute rotations from the most trusted spanning tree (Kruskal on sigma, then a walk)."""
    parent = {c: c for c in cams}

    def find(c: int) -> int:
        while parent[c] != c:
            parent[c] = parent[parent[c]]
            c = parent[c]
        return c

    tree: dict[int, list[tuple[int, np.ndarray]]] = {c: [] for c in cams}
    for k in sorted(edges, key=lambda e: sigma[e]):
        a, b = find(k[0]), find(k[1])
        if a != b:
            parent[a] = b
            r = np.asarray(rotations[k], dtype=np.float64)
            tree[k[0]].append((k[1], r))      # x_j = R x_i
            tree[k[1]].append((k[0], r.T))
    absolute = {reference: np.eye(3)}
    stack = [reference]
    while stack:
        c = stack.pop()
        for nxt, r in tree[c]:
            if nxt not in absolute:
                absolute[nxt] = r @ absolute[c]
                stack.append(nxt)
    missing = [c for c in cams if c not in absolute]
    if missing:
        raise ValueError(f"average_rotations: cameras {missing} are not connected to camera {reference} "
                         f"by pairs with a finite predicted error")
    return np.stack([absolute[c] for c in cams])


def _chain_errors(edges, pred, cams) -> dict[tuple[int, int], float]:
    """Per pair, the predicted error of the best two-pair chain i -> k -> j through a third
    camera (errors add in quadrature): what the other pairs alone say about this one."""
    def p(a: int, b: int) -> float:
        return pred.get((a, b), pred.get((b, a), float("inf"))) if ((a, b) in edges or (b, a) in edges) \
            else float("inf")
    out = {}
    for (i, j) in edges:
        best = float("inf")
        for k in cams:
            if k not in (i, j):
                best = min(best, float(np.hypot(p(i, k), p(k, j))))
        out[(i, j)] = best
    return out


def estimate_rotations(views: Mapping[int, Mapping[str, np.ndarray]], min_frames: int = 1,
                       **estimate_kw: Any) -> tuple[Averaged, dict[tuple[int, int], Any]]:
    """Every pair of three or more cameras sharing frames, then `average_rotations`.

    views: camera -> {"j": (N, 21, 3), "uv": (N, 21, 2), "K": (3, 3), optional "conf": (N, 21),
    "frame_times": (N,)}, the same N frame slots for every camera (NaN joints where a camera
    did not see the hand). A pair uses the frames where both cameras have a finite wrist; pairs
    with fewer than min_frames such frames are skipped. estimate_kw go to `estimate_rotation`.
    Returns (Averaged, {(i, j): RotationReport}).
    """
    from handpose.rotation.estimate import estimate_rotation

    cams = sorted(views)
    if len(cams) < 3:
        raise ValueError(f"estimate_rotations needs three or more cameras, got {len(cams)}")
    reports, rotations, preds = {}, {}, {}
    for i, j in itertools.combinations(cams, 2):
        vi, vj = views[i], views[j]
        both = np.isfinite(vi["j"][:, 0]).all(-1) & np.isfinite(vj["j"][:, 0]).all(-1)
        if both.sum() < min_frames:
            continue
        conf = {}
        if "conf" in vi and "conf" in vj:
            conf = dict(conf1=vi["conf"][both], conf2=vj["conf"][both])
        times = {"frame_times": vi["frame_times"][both]} if "frame_times" in vi else {}
        r, rep = estimate_rotation(vi["j"][both], vj["j"][both], uv1=vi["uv"][both], uv2=vj["uv"][both],
                                   K1=vi["K"], K2=vj["K"], **conf, **times, **estimate_kw)
        reports[(i, j)], rotations[(i, j)] = rep, r
        preds[(i, j)] = rep.predicted_error_deg if not rep.refused else float("inf")
    return average_rotations(rotations, preds, reference=cams[0]), reports
