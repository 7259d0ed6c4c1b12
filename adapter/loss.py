"""The DetNet loss and its targets, shared by single-view pre-training and S2DHand adaptation.

Targets (DESIGN.md "DetNet"): Gaussian heatmaps H* on the 32x32 grid at the 2D joints;
delta targets D* = unit bone direction parent -> joint (zero for the root), and location
targets L* = root-relative joints divided by the 0 -> 9 bone, both broadcast over the map.

Loss, exactly as the reference sums it:
    100 * Σ_j ½·mean_{b,pixels}((H_j - H*_j)²) + 1 * ||(D - D*) ⊙ H*||_F / B
                                               + 10 * ||(L - L*) ⊙ H*||_F / B
The heatmap term sums 21 per-joint halves, about 1050x the plain MSE over all joints; a
plain 100x MSE is ten times too weak and stalls at the all-zero heatmap. The delta and
location terms may be weighted by another map than H* (Targets.weight; adaptation's
`weight_3d`), the heatmap term never is.

A fourth term, not the reference's and off by default (weight 0), scores the joints as
DetNet's weighted read-out gives them (adapter.detnet.read_weighted):
    w_r * ||read_weighted(H, L) - L*||_F / B
It trains the location maps wherever the heatmap puts weight, not only near the true joint,
and the heatmap to put its weight where the maps are right (integral regression).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from adapter.detnet import read_weighted
from handpose.crop import HEATMAP_SIZE, INPUT_SIZE
from handpose.skeleton import PARENTS, REFERENCE_BONE, ROOT

HEATMAP_SIGMA = 1.5  # in heatmap cells (4 crop px each)
_EPS = 1e-8


class LossWeights(NamedTuple):
    """The weights of the loss terms; the reference's are `WEIGHTS` (no read-out term)."""

    heatmap: float
    delta: float
    location: float
    readout: float = 0.0


WEIGHTS = LossWeights(heatmap=100.0, delta=1.0, location=10.0)


class Targets(NamedTuple):
    """heatmaps (B, 21, S, S); delta (B, 21, 3); location (B, 21, 3) (not yet broadcast);
    weight (B, 21, S, S): where the delta / location terms are counted, None for H* itself
    (the reference; adaptation may weight them otherwise, see adapter.adapt.target_weights)."""

    heatmaps: torch.Tensor
    delta: torch.Tensor
    location: torch.Tensor
    weight: torch.Tensor | None = None


class LossTerms(NamedTuple):
    total: torch.Tensor
    heatmap: torch.Tensor
    delta: torch.Tensor
    location: torch.Tensor
    readout: torch.Tensor


def gaussian_heatmaps(uv: torch.Tensor, size: int = HEATMAP_SIZE, input_size: int = INPUT_SIZE,
                      sigma: float = HEATMAP_SIGMA) -> torch.Tensor:
    """Unnormalised Gaussians (peak 1) at 2D points. uv (B, J, 2) crop px -> (B, J, S, S).

    The crop -> cell mapping is handpose.crop.crop_to_heatmap's (pixel-centre convention),
    so a point at a cell centre peaks exactly on that cell. Points outside the crop give
    only the tail that falls inside (zero far away), as the reference does.
    """
    scale = input_size / size
    return cell_gaussians((uv + 0.5) / scale - 0.5, size, sigma)


def cell_gaussians(cells: torch.Tensor, size: int = HEATMAP_SIZE, sigma: float = HEATMAP_SIGMA) -> torch.Tensor:
    """Unnormalised Gaussians (peak 1) at points in heatmap cells (col, row). (B, J, 2) -> (B, J, S, S)."""
    grid = torch.arange(size, device=cells.device, dtype=cells.dtype)
    dx = grid[None, None, None, :] - cells[..., 0, None, None]
    dy = grid[None, None, :, None] - cells[..., 1, None, None]
    return torch.exp(-(dx * dx + dy * dy) / (2.0 * sigma * sigma))


def bone_directions(joints: torch.Tensor) -> torch.Tensor:
    """Unit vector parent -> joint for every joint, zero for the root. (B, 21, 3) -> same."""
    parents = torch.as_tensor(PARENTS, device=joints.device).clamp(min=0)
    vec = joints - joints[:, parents]
    norm = vec.norm(dim=-1, keepdim=True)
    return torch.where(norm > _EPS, vec / norm.clamp(min=_EPS), torch.zeros_like(vec))


def location_targets(joints: torch.Tensor, root: int = ROOT) -> torch.Tensor:
    """Root-relative joints divided by the 0 -> 9 bone. (B, 21, 3) any unit -> scale-free."""
    rel = joints - joints[:, root:root + 1]
    a, b = REFERENCE_BONE
    bone = (joints[:, b] - joints[:, a]).norm(dim=-1).clamp(min=_EPS)
    return rel / bone[:, None, None]


def make_targets(joints: torch.Tensor, uv: torch.Tensor | None = None,
                 heatmaps: torch.Tensor | None = None, sigma: float = HEATMAP_SIGMA,
                 weight: torch.Tensor | None = None, bone_norm: bool = True) -> Targets:
    """DetNet targets from 3D joints (B, 21, 3) (camera frame, any unit) and either the 2D
    points uv (B, 21, 2) in crop px or ready heatmaps (B, 21, S, S) (adaptation uses the
    teacher's heatmaps); weight (B, 21, S, S) for the delta / location terms, None: H*.
    bone_norm=False: location targets root-relative as they are, not divided by the 0 -> 9
    bone (a diagnosis of adaptation; DetNet's targets are normalised)."""
    if heatmaps is None:
        if uv is None:
            raise ValueError("make_targets needs uv or heatmaps")
        heatmaps = gaussian_heatmaps(uv, sigma=sigma)
    location = location_targets(joints) if bone_norm else joints - joints[:, ROOT:ROOT + 1]
    return Targets(heatmaps, bone_directions(joints), location, weight)


def detnet_loss(heatmaps: torch.Tensor, delta: torch.Tensor, location: torch.Tensor,
                targets: Targets, weights: LossWeights = WEIGHTS) -> LossTerms:
    """The DetNet loss of one batch. heatmaps (B, 21, S, S); delta, location (B, 21, 3, S, S);
    `weights` of the terms (the reference's by default). The terms are returned
    unweighted, the total weighted; `readout` is 0 when its weight is."""
    b = heatmaps.shape[0]
    h_star = targets.heatmaps
    # Σ_j ½ mean_{b,pixels}: mean over batch and pixels per joint, halved, summed over joints.
    hm = (0.5 * ((heatmaps - h_star) ** 2).mean(dim=(0, 2, 3))).sum()
    weight = (h_star if targets.weight is None else targets.weight)[:, :, None]  # (B, 21, 1, S, S)
    dm = torch.linalg.vector_norm((delta - targets.delta[..., None, None]) * weight) / b
    lm = torch.linalg.vector_norm((location - targets.location[..., None, None]) * weight) / b
    total = weights.heatmap * hm + weights.delta * dm + weights.location * lm
    if weights.readout:
        rm = torch.linalg.vector_norm(read_weighted(heatmaps, location) - targets.location) / b
        total = total + weights.readout * rm
    else:  # not computed when off (the reference's loss, and no cost)
        rm = torch.zeros((), dtype=total.dtype, device=total.device)
    return LossTerms(total, hm, dm, lm, rm)
