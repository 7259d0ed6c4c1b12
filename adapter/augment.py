"""Training-time augmentation of hand crops, batched in torch and seeded per batch.

Geometric: zoom, in-plane rotation and translation of the 128x128 crop (one affine warp per
sample, `grid_sample`), applied identically to the 2D labels; the 3D joints are rotated about
the label frame's z axis by the same in-plane angle: with camera-frame labels that is exact
for a crop on the optical axis only and off by up to the crop ray's tilt elsewhere (as in the
reference pipelines); with ray-frame labels (`pretrain --label-frame ray`) z is the crop's
own ray, about which the in-plane rotation of the crop turns the hand. Zoom and shift leave the
root-relative, scale-free 3D targets unchanged. Photometric: contrast, brightness, per-channel
gain (colour cast), grayscale (headset cameras are monochrome), blur and sensor noise.
Colour-camera extras aimed at the synthetic-to-real gap (issue 20, 3(b); off by default, and
then they draw nothing, so the default stream is the same as before they existed): white
balance (a colour-temperature tilt, red against blue), exposure (a gamma curve) and JPEG
compression (OpenCV, per crop, after the noise, as a camera encodes).
"""

from __future__ import annotations

import math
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
    white_balance: float = setting(0.0, "colour-temperature tilt, ± fraction: red x (1 + t), blue x (1 - t) (0: off)")
    gamma: tuple[float, float] = setting((1.0, 1.0), "exposure curve x -> x^gamma, log-uniform range (1 1: off)")
    jpeg_p: float = setting(0.0, "probability of a JPEG round trip (0: off)")
    jpeg_quality: tuple[int, int] = setting((30, 90), "JPEG quality range")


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
    if cfg.white_balance > 0:
        t = _uniform(g, b, -cfg.white_balance, cfg.white_balance)
        t = torch.where(gray, torch.zeros_like(t), t)
        tilt = torch.stack([1.0 + t, torch.ones_like(t), 1.0 - t], 1)[:, :, None, None]
        x = x * tilt.to(x.dtype)
    if cfg.gamma[0] != 1.0 or cfg.gamma[1] != 1.0:
        lo, hi = math.log(cfg.gamma[0]), math.log(cfg.gamma[1])
        x = x.clamp(0.0, 1.0) ** torch.exp(_uniform(g, b, lo, hi))[:, None, None, None].to(x.dtype)
    blur = torch.rand(b, generator=g) < cfg.blur_p
    if blur.any():
        k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0])
        k = (k[:, None] * k[None, :]) / 256.0
        blurred = F.conv2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), k.expand(3, 1, 5, 5).to(x.dtype), groups=3)
        x = torch.where(blur[:, None, None, None], blurred, x)
    sigma = _uniform(g, b, 0.0, cfg.noise_max)[:, None, None, None]
    x = x + sigma * torch.randn(x.shape, generator=g, dtype=x.dtype)
    x = x.clamp(0.0, 1.0)
    if cfg.jpeg_p > 0:
        jpeg = torch.rand(b, generator=g) < cfg.jpeg_p
        quality = torch.randint(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1, (b,), generator=g)
        x = jpeg_round_trip(x, jpeg, quality)
    return x - 0.5, uv_out, joints_out


def jpeg_round_trip(x: torch.Tensor, which: torch.Tensor, quality: torch.Tensor) -> torch.Tensor:
    """Encode and decode the crops `which` (B,) bool of x (B, 3, S, S) in [0, 1] as JPEG at
    `quality` (B,) int (OpenCV, RGB kept); the others are returned unchanged."""
    import cv2
    import numpy as np

    out = x.clone()
    for i in torch.nonzero(which).flatten().tolist():
        img = (x[i].detach().permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(quality[i])])
        if ok:
            back = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            out[i] = torch.from_numpy(back).permute(2, 0, 1).to(x.dtype) / 255.0
    return out


def batch_generator(seed: int, epoch: int, step: int) -> torch.Generator:
    """The random stream of one training step: a function of (seed, epoch, step) only, so a
    resumed run draws exactly what an uninterrupted one would."""
    return torch.Generator().manual_seed((seed * 1_000_003 + epoch) * 1_000_003 + step)


