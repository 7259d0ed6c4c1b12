"""Evaluation metrics of the paper (section 5.2), numpy in, numpy out.

Both Mono-M and Dual-M are root-relative mean per-joint errors in millimetres. As in the
reference evaluation, each prediction is first scaled so that its reference bone (0 -> 9)
has the ground truth's length (`scale_align=True`, switchable).
"""

from __future__ import annotations

import numpy as np

from handpose.geometry import bone_length, fuse, kabsch, rotation_angle, scale_to_bone, wrist_align

AUC_RANGE_MM = (20.0, 50.0)


def align_prediction(pred: np.ndarray, gt: np.ndarray, scale_align: bool = True) -> np.ndarray:
    """Wrist-align a prediction and (optionally) scale it to the ground truth's 0 -> 9 bone.

    pred: (..., 21, 3) any unit (scale-free network output included); gt: (..., 21, 3) mm.
    Returns (..., 21, 3) mm, root-relative.
    """
    pred = wrist_align(np.asarray(pred, dtype=np.float64))
    if scale_align:
        pred = scale_to_bone(pred, bone_length(gt))
    return pred


def joint_errors(pred: np.ndarray, gt: np.ndarray, scale_align: bool = True) -> np.ndarray:
    """Per-joint Euclidean error, root-relative. (..., 21, 3) x2 -> (..., 21) mm."""
    gt = wrist_align(np.asarray(gt, dtype=np.float64))
    return np.linalg.norm(align_prediction(pred, gt, scale_align) - gt, axis=-1)


def orientation_split(pred: np.ndarray, gt: np.ndarray, scale_align: bool = True
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Split a prediction's error into the hand's orientation and its articulation.

    pred: (..., 21, 3) any unit; gt: (..., 21, 3) mm. The prediction is aligned as for
    `joint_errors`, then the rotation about the wrist that best maps it onto the ground truth
    (Kabsch, uncentred: Mono-M is root-relative) is fitted per hand. Returns (orientation
    (...) degrees: that rotation's angle, articulation (..., 21) mm: the per-joint error left
    after applying it). A rotated copy of the truth has articulation 0.
    """
    gt = wrist_align(np.asarray(gt, dtype=np.float64))
    p = align_prediction(pred, gt, scale_align)
    r = kabsch(p, gt, center=False)
    rotated = p @ np.swapaxes(r, -1, -2)
    return rotation_angle(r), np.linalg.norm(rotated - gt, axis=-1)


def mono_m(pred1: np.ndarray, pred2: np.ndarray, gt1: np.ndarray, gt2: np.ndarray,
           scale_align: bool = True) -> float:
    """Mono-M: mean per-joint error of each view's own prediction, over both views, mm.

    pred*, gt*: (B, 21, 3), each in its own view's camera frame; gt in mm.
    """
    e1 = joint_errors(pred1, gt1, scale_align)
    e2 = joint_errors(pred2, gt2, scale_align)
    return float((e1.mean() + e2.mean()) / 2.0)


def dual_m(pred1: np.ndarray, pred2: np.ndarray, gt1: np.ndarray, gt2: np.ndarray,
           r: np.ndarray, conf1: np.ndarray | None = None, conf2: np.ndarray | None = None,
           scale_align: bool = True) -> float:
    """Dual-M: mean per-joint error of the fused prediction, over both views, mm.

    Each view's prediction is wrist-aligned and scale-aligned to its ground truth, then
    view 2 is mapped into view 1 with R and averaged (confidence-weighted if conf* given),
    and likewise into view 2. R: (3, 3) or (B, 3, 3), maps view 1 to view 2
    (x2 = R @ x1, rows J2 ≈ J1 @ R.T).
    """
    p1 = align_prediction(pred1, gt1, scale_align)
    p2 = align_prediction(pred2, gt2, scale_align)
    f1, f2 = fuse(p1, p2, r, conf1, conf2)
    e1 = np.linalg.norm(f1 - wrist_align(np.asarray(gt1, dtype=np.float64)), axis=-1)
    e2 = np.linalg.norm(f2 - wrist_align(np.asarray(gt2, dtype=np.float64)), axis=-1)
    return float((e1.mean() + e2.mean()) / 2.0)


def pck(errors: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """Percentage of correct keypoints: fraction of `errors` (any shape, mm) at or below each
    threshold. thresholds_mm: (T,) -> (T,) in [0, 1]."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    thresholds_mm = np.asarray(thresholds_mm, dtype=np.float64)
    return (errors[None, :] <= thresholds_mm[:, None]).mean(-1)


def pck_auc(errors: np.ndarray, lo_mm: float = AUC_RANGE_MM[0], hi_mm: float = AUC_RANGE_MM[1],
            steps: int = 31) -> float:
    """Area under the PCK curve between lo_mm and hi_mm (trapezoid over `steps` evenly
    spaced thresholds), normalised by the range: 1.0 when every error is <= lo_mm."""
    t = np.linspace(lo_mm, hi_mm, steps)
    return float(np.trapezoid(pck(errors, t), t) / (hi_mm - lo_mm))
