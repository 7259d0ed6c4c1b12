"""Post-processing shared by the torch path (adapter.predict) and the ONNX Runtime engine
(service.engine): the network's raw per-view output -> this project's public form.

The network (and the bundle's graph) sees left hands mirrored, so its outputs are in the
frame of the crop it saw; here they are wrist-aligned, scaled from bone units to mm with a
reference bone length, un-mirrored (x negated, u -> size - 1 - u), and the 2D peaks mapped
back to the original image with each crop's transform. numpy in, numpy out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handpose.crop import INPUT_SIZE, crop_to_full
from handpose.geometry import kabsch, rotation_angle, wrist_align
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM, mirror_joints, mirror_uv

MIRROR = np.diag([-1.0, 1.0, 1.0])  # M: mirroring both views turns R into M R M


@dataclass(frozen=True)
class ViewPose:
    """One view of B samples: joints (B, 21, 3) mm, wrist-aligned, camera frame (un-mirrored);
    confidence (B, 21) heatmap maxima in [0, 1]; uv_crop (B, 21, 2) crop px (un-mirrored);
    uv_full (B, 21, 2) original-image px, or None without crop transforms."""

    joints: np.ndarray
    confidence: np.ndarray
    uv_crop: np.ndarray
    uv_full: np.ndarray | None


def _mask(mirrored: np.ndarray | bool, batch: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(mirrored, dtype=bool), (batch,))


def to_millimetres(joints: np.ndarray, bone_mm: float = DEFAULT_REFERENCE_BONE_MM) -> np.ndarray:
    """Network joints (..., 21, 3) in bone units -> wrist-aligned mm (float64)."""
    if not (np.isfinite(bone_mm) and bone_mm > 0):
        raise ValueError(f"the reference bone length must be a positive number of mm, got {bone_mm}")
    return wrist_align(np.asarray(joints, dtype=np.float64)) * float(bone_mm)


def unmirror_joints(joints: np.ndarray, mirrored: np.ndarray | bool) -> np.ndarray:
    """Negate x of the samples (B, 21, 3) whose `mirrored` (B,) is set; a copy."""
    joints = np.array(joints, dtype=np.float64)
    m = _mask(mirrored, joints.shape[0])
    joints[m] = mirror_joints(joints[m])
    return joints


def unmirror_uv(uv: np.ndarray, mirrored: np.ndarray | bool, size: int = INPUT_SIZE) -> np.ndarray:
    """Crop px (B, 21, 2) of mirrored crops back to the unmirrored crop (u -> size - 1 - u)."""
    uv = np.array(uv, dtype=np.float64)
    m = _mask(mirrored, uv.shape[0])
    uv[m] = mirror_uv(uv[m], size)
    return uv


def postprocess_view(joints: np.ndarray, confidence: np.ndarray, uv_crop: np.ndarray,
                     mirrored: np.ndarray | bool = False, bone_mm: float | np.ndarray = DEFAULT_REFERENCE_BONE_MM,
                     affine: np.ndarray | None = None, size: int = INPUT_SIZE) -> ViewPose:
    """The raw output of one view for B crops -> ViewPose.

    joints (B, 21, 3) root-relative bone units (any root: re-aligned to the wrist here);
    confidence (B, 21); uv_crop (B, 21, 2) peaks in px of the crop the network saw;
    mirrored (B,) or one bool; bone_mm one length or (B,) per sample; affine (B, 2, 3) the
    full image -> crop transforms (handpose.crop.box_to_affine), None to skip uv_full."""
    joints = np.asarray(joints, dtype=np.float64)
    bone = np.broadcast_to(np.asarray(bone_mm, dtype=np.float64), joints.shape[:1])
    if not (np.isfinite(bone).all() and (bone > 0).all()):
        raise ValueError(f"the reference bone length must be a positive number of mm, got {bone_mm}")
    mm = wrist_align(joints) * bone[:, None, None]
    mm = unmirror_joints(mm, mirrored)
    uv = unmirror_uv(uv_crop, mirrored, size)
    full = None if affine is None else crop_to_full(uv, np.asarray(affine, dtype=np.float64))
    return ViewPose(mm, np.asarray(confidence, dtype=np.float64), uv, full)


def postprocess_fused(fused: np.ndarray, mirrored: np.ndarray | bool,
                      bone_mm: float | np.ndarray = DEFAULT_REFERENCE_BONE_MM) -> np.ndarray:
    """The graph's fused joints (B, 21, 3) bone units, in the (mirrored) network frame ->
    mm in the true camera frame."""
    fused = np.asarray(fused, dtype=np.float64)
    bone = np.broadcast_to(np.asarray(bone_mm, dtype=np.float64), fused.shape[:1])
    return unmirror_joints(wrist_align(fused) * bone[:, None, None], mirrored)


def effective_rotation(r: np.ndarray, mirrored: np.ndarray | bool) -> np.ndarray:
    """R (3, 3) per pair as the network's frames see it: M R M where both views are mirrored.
    mirrored (B,) -> (B, 3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    m = np.asarray(mirrored, dtype=bool).reshape(-1)
    return np.where(m[:, None, None], MIRROR @ r @ MIRROR, r)


def disagreement_deg(joints1: np.ndarray, joints2: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the rotation that best maps view 1's wrist-aligned joints onto
    view 2's (Kabsch, x2 = R @ x1) and the expected R: a per-pair layout check.
    (B, 21, 3) x2, R (3, 3) -> (B,)."""
    k = kabsch(wrist_align(joints1), wrist_align(joints2))
    return np.asarray(rotation_angle(k, np.asarray(r, dtype=np.float64)), dtype=np.float64)
