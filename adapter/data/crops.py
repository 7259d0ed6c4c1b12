"""The crop of a view: its random box around the hand, its intrinsics and the camera rays
through its pixels (pixel-centre coordinates; the crop affine maps full-image px to crop
px, `handpose.crop.box_to_affine`)."""

from __future__ import annotations

import functools

import numpy as np

from handpose.crop import INPUT_SIZE

from .raycast import unit


def crop_intrinsics(K: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Intrinsics of the crop: [affine; 0 0 1] @ K."""
    a = np.vstack([affine, [0.0, 0.0, 1.0]])
    return a @ K


def sample_box(uv_full: np.ndarray, rng: np.random.Generator, min_side: float = 0.0,
               margin: tuple[float, float] = (1.15, 1.6), jitter: float = 0.07
               ) -> np.ndarray:
    """Square crop box (x0, y0, x1, y1) around projected joints (21, 2): side = the
    larger extent times a random margin (at least `min_side`), centre jittered by a
    normal of `jitter` x side; fingers may leave the crop, as with a real detector."""
    lo, hi = uv_full.min(0), uv_full.max(0)
    side = max(float((hi - lo).max()) * rng.uniform(*margin), min_side)
    centre = 0.5 * (lo + hi) + np.clip(rng.normal(0.0, jitter, 2), -2.5 * jitter,
                                       2.5 * jitter) * side
    return np.array([centre[0] - side / 2, centre[1] - side / 2,
                     centre[0] + side / 2, centre[1] + side / 2])


@functools.lru_cache(maxsize=4)
def _pixel_grid(size: int) -> np.ndarray:
    """(size*size, 2) pixel centres (u, v) of a size x size crop, row-major, read-only."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    grid = np.stack([u.ravel(), v.ravel()], -1)
    grid.flags.writeable = False
    return grid


def crop_rays(K_crop: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    """(size*size, 3) unit ray directions through the crop's pixel centres, row-major."""
    return rays_through(K_crop, _pixel_grid(size))


def rays_through(K_crop: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, 3) unit ray directions through crop pixel positions uv (M, 2)."""
    uv1 = np.concatenate([uv, np.ones((uv.shape[0], 1))], 1)
    return unit(uv1 @ np.linalg.inv(K_crop).T)
