"""The 3D route (the paper's, no camera parameters): per-frame Kabsch on wrist-aligned joints,
then a robust confidence-weighted mean on SO(3), beside a one-shot weighted Kabsch.

Its accuracy is bounded by the estimator's per-view bias: on real cameras a fixed per-camera
tilt that no averaging removes (measured: docs/results/README.md, "Relative rotation on real cameras").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
from handpose.rotation.so3 import EPS as _EPS
from handpose.rotation.so3 import robust_mean_rotation
from handpose.skeleton import ROOT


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


