"""Run a torch DetNet on hand crops and turn its output into this project's public form:
wrist-aligned joints in millimetres in the camera frame, confidences and 2D peaks in crop px.
The post-processing is handpose.pose's, the same the ONNX Runtime engine (service.engine)
applies to the bundle's graph outputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from adapter.detnet import DetNet
from handpose.crop import heatmap_to_crop, normalise_image
from handpose.pose import postprocess_view
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM


@dataclass(frozen=True)
class ViewPrediction:
    """joints (B, 21, 3) mm, wrist-aligned, camera frame; confidence (B, 21) in [0, 1];
    uv (B, 21, 2) crop px (heatmap peak cell centres)."""

    joints: np.ndarray
    confidence: np.ndarray
    uv: np.ndarray


@torch.no_grad()
def predict_crops(model: DetNet, crops: np.ndarray, left: np.ndarray | bool = False,
                  bone_mm: float = DEFAULT_REFERENCE_BONE_MM) -> ViewPrediction:
    """crops (B, 128, 128[, 3]) uint8 RGB or gray. `left`: per crop (B,) or for all: a left
    hand is mirrored before the network and its output mirrored back (x negated)."""
    crops = np.asarray(crops)
    left = np.broadcast_to(np.asarray(left, dtype=bool), crops.shape[:1])
    x = normalise_image(crops)
    x[left] = x[left][..., ::-1].copy()
    model.eval()
    out = model(torch.from_numpy(np.ascontiguousarray(x)))
    pose = postprocess_view(out.joints.double().numpy(), out.confidence.double().numpy(),
                            heatmap_to_crop(out.peaks.double().numpy()), left, bone_mm,
                            size=crops.shape[2])
    return ViewPrediction(pose.joints, pose.confidence, pose.uv_crop)
