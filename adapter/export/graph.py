"""The bundle's graph: DetNet on both views and the fusion with R, as one torch module, and its
ONNX export (the inputs and outputs are described in adapter/export/__init__.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from adapter.detnet import DetNet
from handpose.bundle import INPUTS, OUTPUTS, BundleError
from handpose.crop import HEATMAP_SIZE, INPUT_SIZE

OPSET = 18
_EPS = 1e-12           # the guard of adapter.s2dhand.relative_scale
_FLIP = torch.tensor([[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]])  # sign pattern of M R M


class DualViewGraph(nn.Module):
    """The bundle's graph as a torch module (its I/O: adapter/export/__init__.py)."""

    def __init__(self, model: DetNet, rotation: np.ndarray):
        super().__init__()
        self.model = model.eval()
        # A buffer becomes a graph initializer named "rotation": the learned R is part of the model.
        self.register_buffer("rotation", torch.as_tensor(np.asarray(rotation), dtype=torch.float32).clone())
        self.register_buffer("mirror_sign", _FLIP.clone())
        self.eval()  # the exporter traces the module as it is: BatchNorm must use its running statistics

    def forward(self, view1: torch.Tensor, view2: torch.Tensor, mirrored: torch.Tensor
                ) -> tuple[torch.Tensor, ...]:
        n = view1.shape[0]
        out = self.model(torch.cat([view1, view2]))  # one pass for both views: better batching
        joints = out.joints - out.joints[:, :1]      # wrist-aligned (a checkpoint may use root 9)
        peaks = (out.peaks.to(joints.dtype) + 0.5) * (INPUT_SIZE / HEATMAP_SIZE) - 0.5  # crop px
        j1, j2, c1, c2 = joints[:n], joints[n:], out.confidence[:n], out.confidence[n:]
        # M R M = R * sign for mirrored pairs, R otherwise, selected per pair.
        m = mirrored.to(joints.dtype).reshape(-1, 1, 1)
        sign = 1.0 + m * (self.mirror_sign - 1.0)
        r = self.rotation * sign                         # (N, 3, 3)
        # attention_merge(beta=inf, scale="rms"): the more confident view per joint (ties 0.5/0.5),
        # view 2 brought to view 1's RMS size, fused in view 1, mapped to view 2 and scaled back.
        top1 = (c1 >= c2).to(joints.dtype)
        top2 = (c2 >= c1).to(joints.dtype)
        w1 = (top1 / (top1 + top2)).unsqueeze(-1)
        w2 = (top2 / (top1 + top2)).unsqueeze(-1)
        na2 = (j1 * j1).sum((-2, -1))
        nb2 = (j2 * j2).sum((-2, -1))
        ok = (na2 > _EPS) & (nb2 > _EPS)
        s = torch.where(ok, torch.sqrt(na2 / nb2.clamp_min(_EPS)), torch.ones_like(na2)).reshape(-1, 1, 1)
        fused1 = w1 * j1 + w2 * torch.matmul(s * j2, r)
        fused2 = torch.matmul(fused1, r.transpose(-1, -2)) / s
        return j1, c1, peaks[:n], j2, c2, peaks[n:], fused1, fused2


def export_onnx(graph: DualViewGraph, path: Path) -> None:
    """torch.onnx dynamo export with a dynamic batch, checked by onnx.checker."""
    import onnx

    # Two DISTINCT example tensors: given the same object twice, (x, x), the exporter produced a
    # graph whose outputs no longer matched torch (confidences off by 0.17); distinct ones match.
    g = torch.Generator().manual_seed(0)
    ex1 = torch.rand(2, 3, INPUT_SIZE, INPUT_SIZE, generator=g) - 0.5
    ex2 = torch.rand(2, 3, INPUT_SIZE, INPUT_SIZE, generator=g) - 0.5
    exm = torch.tensor([0.0, 1.0])
    batch = torch.export.Dim("batch", min=1, max=4096)
    program = torch.onnx.export(graph, (ex1, ex2, exm), dynamo=True, external_data=False, opset_version=OPSET,
                                input_names=list(INPUTS), output_names=list(OUTPUTS),
                                dynamic_shapes=({0: batch}, {0: batch}, {0: batch}), optimize=True,
                                verbose=False)
    program.save(str(path))
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    names_in = [i.name for i in proto.graph.input]
    names_out = [o.name for o in proto.graph.output]
    if names_in != list(INPUTS) or names_out != list(OUTPUTS):
        raise BundleError(f"{path}: exported graph has inputs {names_in}, outputs {names_out}; "
                          f"expected {list(INPUTS)}, {list(OUTPUTS)}", path)
    if "rotation" not in {t.name for t in proto.graph.initializer}:
        raise BundleError(f"{path}: R is not a graph initializer named 'rotation'", path)
