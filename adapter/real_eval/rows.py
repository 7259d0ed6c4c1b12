"""The project's metric on a real set (handpose.metrics: mm, wrist-aligned, scaled to the
reference's 0 -> 9 bone): per camera (Mono, 2D error) and per pair (Mono-M, Dual-M with R
from the paper's initialisation, the estimator, the calibration and a learned R), and the
tables of every method over a set's views and pairs."""

from __future__ import annotations

import numpy as np

from adapter.real_eval.predict import select
from adapter.real_eval.sets import RealSet, frames_subsets
from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
from handpose.metrics import dual_m, joint_errors, mono_m, pck_auc
from handpose.rotation import estimate_rotation

MEAN_KEYS = ("mono_m", "dual_m_paper_r", "dual_m_estimated_r", "dual_m_calibrated_r",
             "r_paper_error_deg", "r_estimated_error_deg")


def camera_row(pred: dict, gt: np.ndarray, k: np.ndarray) -> dict:
    """Mono of one camera, and the 2D error: the method's 2D joints (full-image px) against
    the reference projected into that camera (for MediaPipe, its reprojection error).
    pred {joints (N, 21, 3), uv (N, 21, 2) px}; gt (N, 21, 3) mm in the camera; k (3, 3)."""
    err = joint_errors(pred["joints"], gt)
    proj = gt @ k.T
    err_2d = np.linalg.norm(pred["uv"] - proj[..., :2] / proj[..., 2:], axis=-1)
    return {"frames": int(len(gt)), "mono": float(err.mean()), "auc_20_50": pck_auc(err),
            "px_2d_median": float(np.median(err_2d)), "px_2d_mean": float(err_2d.mean())}


def pair_row(p1: dict, p2: dict, g1: np.ndarray, g2: np.ndarray, r_calib: np.ndarray,
             k1: np.ndarray, k2: np.ndarray, r_learned: np.ndarray | None) -> dict:
    """Mono-M and Dual-M of one pair (common frames), with the paper's 3D-only initial R,
    with handpose.rotation.estimate_rotation (2D + intrinsics), with the calibration, and
    with the adapted model's learned R when it has one; R errors against the calibration.
    p1, p2 {joints (N, 21, 3), conf (N, 21) or None, uv (N, 21, 2)}; g1, g2 (N, 21, 3) mm."""
    j1, j2 = p1["joints"], p2["joints"]
    r_paper = mean_rotation(kabsch(wrist_align(j1), wrist_align(j2)))  # S2DHand's initialisation
    r_est, rep = estimate_rotation(j1, j2, p1["conf"], p2["conf"], p1["uv"], p2["uv"], k1, k2)
    row = {"frames": int(len(j1)), "mono_m": mono_m(j1, j2, g1, g2),
           "mono_view1": float(joint_errors(j1, g1).mean()), "mono_view2": float(joint_errors(j2, g2).mean()),
           "dual_m_paper_r": dual_m(j1, j2, g1, g2, r_paper),
           "dual_m_estimated_r": dual_m(j1, j2, g1, g2, r_est),
           "dual_m_calibrated_r": dual_m(j1, j2, g1, g2, r_calib),
           "r_paper_error_deg": float(rotation_angle(r_paper, r_calib)),
           "r_estimated_error_deg": float(rotation_angle(r_est, r_calib)),
           "r_estimate_method": rep.method, "r_estimate_ok": bool(rep.ok),
           "pair_angle_deg": float(rotation_angle(r_calib))}
    if r_learned is not None:
        row["dual_m_learned_r"] = dual_m(j1, j2, g1, g2, r_learned)
        row["r_learned_error_deg"] = float(rotation_angle(r_learned, r_calib))
    return row


def mean_row(rows: list[dict]) -> dict:
    """The mean of pair rows over pairs (MEAN_KEYS), with their count."""
    return {"pairs": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in MEAN_KEYS}}


def camera_table(s: RealSet, methods: dict[str, dict]) -> dict[str, dict]:
    """Every method's camera_row on every view: {view name: {index, frames, method: row}}."""
    return {s.views[c]: {"index": c, "frames": int(len(s.frames[c])),
                         **{m: camera_row(p["cams"][c], s.reference[c], s.K[c]) for m, p in methods.items()}}
            for c in range(len(s.views))}


def pair_frames_row(s: RealSet, a: int, b: int, pred: dict, frames: np.ndarray) -> dict:
    """pair_row of one method (predictions on views a and b) on some common frames (N,)."""
    return pair_row(select(pred["cams"][a], frames), select(pred["cams"][b], frames),
                    s.reference_at(a, frames), s.reference_at(b, frames), s.pair_rotations[(a, b)],
                    s.K[a], s.K[b], pred["rotation"])


def pair_table(s: RealSet, a: int, b: int, methods: dict[str, dict],
               train_frames: tuple[int, int] | None = None) -> dict[str, dict[str, dict]]:
    """Every method's pair_row on the pair (a, b), on all its common frames and, given a
    training block, on those held out of / inside it: {all[, held_out, trained]: {method: row}}."""
    common = s.common_frames(a, b)
    subsets = {"all": common} if train_frames is None else frames_subsets(train_frames, common)
    return {sub: {m: pair_frames_row(s, a, b, p, frames) for m, p in methods.items()}
            for sub, frames in subsets.items()}
