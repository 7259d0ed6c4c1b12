"""A diagnosis, not a product path: a small head that regresses the 21x3 joints straight from
DetNet's pooled trunk features, trained beside DetNet's own heads on the same trunk and steps.

It asks whether the 3D lags because of the location maps' read-out (a per-cell regression read
at the heatmap's argmax) or because of what the trunk encodes: if the probe's joints beat the
location maps at the same compute, the maps are the bottleneck. DetNet itself is not changed:
`trunk_features` catches the trunk's output with a forward hook for the length of one call.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

from adapter.detnet import DetNet
from handpose.skeleton import NUM_JOINTS


class PooledProbe(nn.Module):
    """(B, C, S, S) trunk features -> (B, 21, 3) joints, root-relative and divided by the
    0 -> 9 bone (the location maps' targets, adapter.loss.location_targets). Average-pools the
    map to `grid` x `grid` (coarse layout kept), then two linear layers."""

    def __init__(self, channels: int, grid: int = 4, hidden: int = 256):
        super().__init__()
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(channels * grid * grid, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, 3 * NUM_JOINTS))

    @classmethod
    def for_model(cls, model: DetNet, **kw) -> PooledProbe:
        """A probe sized for this DetNet's trunk output (its `squeeze` channels)."""
        return cls(model.cfg.squeeze, **kw)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.pool(features)).reshape(-1, NUM_JOINTS, 3)


@contextmanager
def trunk_features(model: DetNet) -> Iterator[list[torch.Tensor]]:
    """Within the block, each forward pass of `model` appends its trunk output (B, C, S, S)
    (with its graph: gradients reach the trunk) to the yielded list; the hook is removed after."""
    caught: list[torch.Tensor] = []
    handle = model.resnet50.register_forward_hook(lambda _m, _inp, out: caught.append(out))
    try:
        yield caught
    finally:
        handle.remove()


def probe_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint Euclidean distance, in the targets' unit (0 -> 9 bones). (B, 21, 3) x2 -> ()."""
    return (pred.float() - target).norm(dim=-1).mean()
