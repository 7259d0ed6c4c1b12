"""Procedural cluttered backgrounds behind the hand (grey and dim for headset cameras,
colourful for the source domain)."""

from __future__ import annotations

import cv2
import numpy as np


def _fractal(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        res = 2 ** (o + 2)
        small = rng.uniform(-1, 1, (res, res)).astype(np.float32)
        out += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    return out / total


def background(rng: np.random.Generator, size: int, domain: str, gray: bool | None = None
               ) -> np.ndarray:
    """(size, size, 3) float32 in [0, 1]: a procedural cluttered scene. Headset: grey and
    dim (the IR illuminator lights the near hand, not the room); source: colourful."""
    dim = domain == "headset"
    gray = dim if gray is None else gray
    if gray:
        base = np.full(3, rng.uniform(0.03, 0.45) if dim else rng.uniform(0.05, 0.95))
    else:
        base = rng.uniform(0.05, 0.95, 3)
    img = np.empty((size, size, 3), np.float32)
    img[:] = base
    # Smooth variation (walls, tables, shading) and a linear gradient.
    f = _fractal(rng, size)
    tint = np.full(3, 1.0) if gray else rng.uniform(0.3, 1.0, 3)
    img += (f[..., None] * tint * rng.uniform(0.05, 0.35)).astype(np.float32)
    gx, gy = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size))
    g = (gx * rng.normal() + gy * rng.normal()) * rng.uniform(0.0, 0.15)
    img += g[..., None].astype(np.float32)
    # Clutter: polygons, discs, bars, in random colours, then out-of-focus blur.
    for _ in range(rng.integers(0, 14)):
        col = (np.full(3, rng.uniform(0, 1)) if gray else rng.uniform(0, 1, 3))
        if gray:
            col = col * rng.uniform(0.3, 1.0) + base * 0.5
        col = tuple(float(c) for c in col)
        kind = rng.integers(0, 4)
        c = rng.uniform(-0.2, 1.2, 2) * size
        s = rng.uniform(0.05, 0.6) * size
        if kind == 0:
            ang = rng.uniform(0, 2 * np.pi) + np.array([0, 0.5 * np.pi, np.pi, 1.5 * np.pi])
            ang += rng.normal(0, 0.2, 4)
            pts = (c + s * np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(0.4, 1, (4, 1)))
            cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], col, cv2.LINE_AA, 4)
        elif kind == 1:
            cv2.circle(img, tuple(np.round(c * 16).astype(int)), int(s * 8), col, -1,
                       cv2.LINE_AA, 4)
        elif kind == 2:
            e = c + rng.normal(0, 1, 2) * s
            cv2.line(img, tuple(np.round(c * 16).astype(int)), tuple(np.round(e * 16).astype(int)),
                     col, max(1, int(rng.uniform(1, 0.15 * size))), cv2.LINE_AA, 4)
        else:  # stripes / texture patch
            period = rng.uniform(3, 20)
            ang = rng.uniform(0, np.pi)
            wave = 0.5 + 0.5 * np.sign(np.sin((gx * np.cos(ang) + gy * np.sin(ang))
                                               * size / period))
            mask = (((gx * size / 2 - c[0] + size / 2) ** 2 + (gy * size / 2 - c[1] + size / 2)
                     ** 2) < s * s)
            w = (wave * mask * rng.uniform(0.1, 0.4))[..., None].astype(np.float32)
            img = img * (1 - w) + np.asarray(col, np.float32) * w
    sigma = rng.uniform(0.0, 2.5)
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.clip(img, 0.0, 1.0)
