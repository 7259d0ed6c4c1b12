"""Run a torch DetNet on hand crops and turn its output into this project's public form:
wrist-aligned joints in millimetres in the camera frame, confidences and 2D peaks in crop px.
(The service does the same with ONNX Runtime; both go through handpose for the geometry.)"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from adapter.detnet import DetNet
from handpose.crop import heatmap_to_crop, normalise_image
from handpose.geometry import wrist_align
from handpose.skeleton import mirror_joints, mirror_uv


@dataclass(frozen=True)
class ViewPrediction:
    """joints (B, 21, 3) mm, wrist-aligned, camera frame; confidence (B, 21) in [0, 1];
    uv (B, 21, 2) crop px (heatmap peak cell centres)."""

    joints: np.ndarray
    confidence: np.ndarray
    uv: np.ndarray


@torch.no_grad()
def predict_crops(model: DetNet, crops: np.ndarray, left: np.ndarray | bool = False,
                  bone_mm: float = 80.0) -> ViewPrediction:
    """crops (B, 128, 128[, 3]) uint8 RGB or gray. `left`: per crop (B,) or for all: a left
    hand is mirrored before the network and its output mirrored back (x negated)."""
    crops = np.asarray(crops)
    left = np.broadcast_to(np.asarray(left, dtype=bool), crops.shape[:1])
    x = normalise_image(crops)
    x[left] = x[left][..., ::-1].copy()
    model.eval()
    out = model(torch.from_numpy(np.ascontiguousarray(x)))
    joints = wrist_align(out.joints.double().numpy()) * bone_mm
    uv = heatmap_to_crop(out.peaks.double().numpy())
    size = crops.shape[2]
    joints[left] = mirror_joints(joints[left])
    uv[left] = mirror_uv(uv[left], size)
    return ViewPrediction(joints, out.confidence.double().numpy(), uv)
