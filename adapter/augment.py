"""Training-time augmentation of hand crops, batched in torch and seeded per batch.

Geometric: zoom, in-plane rotation and translation of the 128x128 crop (one affine warp per
sample, `grid_sample`), applied identically to the 2D labels; the 3D joints are rotated about
the camera's z axis by the same in-plane angle (exact for a crop on the optical axis, a
small-angle approximation off it, as in the reference pipelines). Zoom and shift leave the
root-relative, scale-free 3D targets unchanged. Photometric: contrast, brightness, per-channel
gain (colour cast), grayscale (headset cameras are monochrome), blur and sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from adapter.cli import setting


@dataclass(frozen=True)
class AugmentConfig:
    """The augmentation's ranges (pre-training's `--aug-*` options)."""

    zoom: tuple[float, float] = setting((0.85, 1.2), "zoom factor range")
    rotation_deg: float = setting(30.0, "in-plane rotation, ± degrees")
    shift_px: float = setting(10.0, "translation, ± crop px")
    contrast: tuple[float, float] = setting((0.6, 1.4), "contrast factor range")
    brightness: float = setting(0.12, "brightness shift, ± (input range 1)")
    gain: float = setting(0.12, "per-channel gain (colour cast), ± fraction")
    grayscale_p: float = setting(0.4, "probability of a grayscale crop")
    blur_p: float = setting(0.3, "probability of a blur")
    noise_max: float = setting(0.04, "largest sensor-noise standard deviation")


def _uniform(g: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def augment_batch(images: torch.Tensor, uv: torch.Tensor, joints: torch.Tensor,
                  g: torch.Generator, cfg: AugmentConfig = AugmentConfig()
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """images (B, 3, S, S) float in [-0.5, 0.5]; uv (B, 21, 2) crop px; joints (B, 21, 3)
    camera frame. Returns the augmented triple, same shapes and units."""
    b, _, s, _ = images.shape
    zoom = _uniform(g, b, *cfg.zoom)
    theta = torch.deg2rad(_uniform(g, b, -cfg.rotation_deg, cfg.rotation_deg))
    shift = _uniform(g, 2 * b, -cfg.shift_px, cfg.shift_px).reshape(b, 2)
    cos, sin = torch.cos(theta), torch.sin(theta)
    rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (B, 2, 2)

    # Forward map in crop px: p' = zoom * rot @ (p - c) + c + shift, with c the crop centre.
    c = (s - 1) / 2.0
    uv_out = zoom[:, None, None] * torch.einsum("bij,bnj->bni", rot, uv - c) + c + shift[:, None]
    # grid_sample needs the inverse map in normalised coords (align_corners=False: x_n = (2p + 1)/S - 1).
    inv = rot.transpose(1, 2) / zoom[:, None, None]
    offset = -torch.einsum("bij,bj->bi", inv, shift * 2.0 / s)
    grid = F.affine_grid(torch.cat([inv, offset[:, :, None]], 2).to(images.dtype), list(images.shape),
                         align_corners=False)
    # Pad with the crop's own mean so the border is not a tell-tale black frame.
    fill = images.mean(dim=(1, 2, 3), keepdim=True)
    out = F.grid_sample(images - fill, grid, mode="bilinear", padding_mode="zeros",
                        align_corners=False) + fill

    joints_out = joints.clone()
    joints_out[..., :2] = torch.einsum("bij,bnj->bni", rot.to(joints.dtype), joints[..., :2])

    # Photometric, on the [0, 1] scale.
    x = out + 0.5
    gray = torch.rand(b, generator=g) < cfg.grayscale_p
    if gray.any():
        luma = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])[:, None].expand_as(x)
        x = torch.where(gray[:, None, None, None], luma, x)
    gain = 1.0 + _uniform(g, 3 * b, -cfg.gain, cfg.gain).reshape(b, 3, 1, 1)
    gain = torch.where(gray[:, None, None, None], torch.ones_like(gain), gain)
    contrast = _uniform(g, b, *cfg.contrast)[:, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean
    x = x * gain + _uniform(g, b, -cfg.brightness, cfg.brightness)[:, None, None, None]
    blur = torch.rand(b, generator=g) < cfg.blur_p
    if blur.any():
        k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0])
        k = (k[:, None] * k[None, :]) / 256.0
        blurred = F.conv2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), k.expand(3, 1, 5, 5).to(x.dtype), groups=3)
        x = torch.where(blur[:, None, None, None], blurred, x)
    sigma = _uniform(g, b, 0.0, cfg.noise_max)[:, None, None, None]
    x = x + sigma * torch.randn(x.shape, generator=g, dtype=x.dtype)
    return x.clamp(0.0, 1.0) - 0.5, uv_out, joints_out


def batch_generator(seed: int, epoch: int, step: int) -> torch.Generator:
    """The random stream of one training step: a function of (seed, epoch, step) only, so a
    resumed run draws exactly what an uninterrupted one would."""
    return torch.Generator().manual_seed((seed * 1_000_003 + epoch) * 1_000_003 + step)


