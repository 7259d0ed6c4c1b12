"""Network input conventions shared by training and serving (DESIGN.md, "Network input").

A hand crop is RGB, INPUT_SIZE x INPUT_SIZE, float32 in [-0.5, 0.5] (pixel / 255 - 0.5);
heatmaps are HEATMAP_SIZE x HEATMAP_SIZE. Pixel coordinates use the pixel-centre
convention: pixel (u, v) covers [u - 0.5, u + 0.5].
"""

from __future__ import annotations

import numpy as np

INPUT_SIZE = 128
HEATMAP_SIZE = 32
NORMALISATION = {"scale": 1.0 / 255.0, "offset": -0.5}  # x = pixel * scale + offset


def normalise_image(image: np.ndarray) -> np.ndarray:
    """uint8 crop (H, W, 3) RGB or (H, W) gray -> float32 (3, H, W) in [-0.5, 0.5].

    Grayscale is replicated to three channels (headset cameras are monochrome).
    Batched: (..., H, W[, 3]) -> (..., 3, H, W).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    if image.ndim >= 3 and image.shape[-1] == 3:
        rgb = image
    elif image.ndim >= 2:
        rgb = np.repeat(image[..., None], 3, axis=-1)
    else:
        raise ValueError(f"expected (H, W) or (H, W, 3), got shape {image.shape}")
    x = rgb.astype(np.float32) * np.float32(NORMALISATION["scale"]) + np.float32(NORMALISATION["offset"])
    return np.moveaxis(x, -1, -3)


def crop_to_heatmap(uv: np.ndarray, input_size: int = INPUT_SIZE,
                    heatmap_size: int = HEATMAP_SIZE) -> np.ndarray:
    """Crop pixel coordinates (..., 2) -> heatmap cell coordinates (..., 2)."""
    s = input_size / heatmap_size
    return (np.asarray(uv, dtype=np.float64) + 0.5) / s - 0.5


def heatmap_to_crop(cells: np.ndarray, input_size: int = INPUT_SIZE,
                    heatmap_size: int = HEATMAP_SIZE) -> np.ndarray:
    """Heatmap cell coordinates (..., 2) -> crop pixel coordinates (..., 2)."""
    s = input_size / heatmap_size
    return (np.asarray(cells, dtype=np.float64) + 0.5) * s - 0.5
