"""Tiny, made-in-memory inputs of the training tests: dot crops (each joint a bright dot at
its 2D label), dot pairs (one random hand seen in two views 20 degrees apart), a light
DetNet from seed 0 and a tiny adaptation config."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from adapter.pretrain import CropSet


def dot_crops(n: int = 64, seed: int = 0) -> CropSet:
    """Learnable toy crops: each joint is a bright dot at its 2D label."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(12, 116, size=(n, 21, 2)).astype(np.float32)
    images = np.full((n, 3, 128, 128), 40, np.uint8)
    for i in range(n):
        for j, (u, v) in enumerate(uv[i]):
            images[i, :, int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2] = 120 + 6 * j
    joints = np.concatenate([uv - 64, rng.uniform(-20, 20, size=(n, 21, 1))], -1).astype(np.float32) + [0, 0, 400]
    return CropSet(torch.from_numpy(images), torch.from_numpy(uv), torch.from_numpy(joints))


def dot_pairs(n: int = 8, seed: int = 0):
    """n pairs of 128x128 crops (uint8 PairSet): a random hand's 21 joints as bright dots in
    view 1 and, turned 20° about y, in view 2 (orthographic, 1 px per mm), on noise of
    another brightness in each view (so that the untrained net's two views disagree)."""
    from adapter.adapt import PairSet

    rng = np.random.default_rng(seed)
    hands = rng.normal(scale=18.0, size=(n, 21, 3))
    hands[:, 0] = 0.0
    a = math.radians(20.0)
    r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    views = []
    for joints, background in ((hands, 40), (hands @ r.T, 90)):
        uv = np.clip(64 + joints[..., :2], 2, 125).astype(int)
        im = rng.integers(background - 30, background + 30, size=(n, 3, 128, 128)).astype(np.uint8)
        for i in range(n):
            for j, (u, v) in enumerate(uv[i]):
                im[i, :, v - 1:v + 2, u - 1:u + 2] = 110 + 6 * j
        views.append(torch.from_numpy(im))
    return PairSet(views[0], views[1], np.arange(n))


def seed0_model(path: Path) -> Path:
    from adapter.checkpoint import save_checkpoint
    from adapter.detnet import build_detnet

    torch.manual_seed(0)
    model = build_detnet("light")
    # The fixture was recorded with the argmax read-out, DetNet's only one then; a new model's
    # default is the weighted one (adapter.detnet), another behaviour on purpose.
    model.cfg = replace(model.cfg, readout="argmax")
    with torch.no_grad():  # hand-sized joints that vary from image to image, not all near 0
        head = model.lmap_0.prediction
        head.weight.mul_(400.0)
        head.bias.copy_(0.3 * torch.randn(head.bias.shape))
    return save_checkpoint(path, model, reference_bone_mm=80.0)


def tiny_config(tmp: Path, **kw):
    from adapter.adapt import AdaptConfig

    base = dict(checkpoint=str(tmp / "seed0.pt"), data="in-memory", out=str(tmp / "run"), epochs=2,
                batch_size=4, n_init=8, rgr_iters=3, precision="fp32", seed=0,
                rotation_momentum=0.9)  # R moves visibly in 4 steps
    return AdaptConfig(**{**base, **kw})
