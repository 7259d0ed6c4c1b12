"""Random hand-sized joints for the geometry tests."""

import numpy as np


def random_hand(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Hand-sized random 3D points, (21, 3) or (n, 21, 3) mm, wrist at the origin."""
    shape = (21, 3) if n is None else (n, 21, 3)
    pts = rng.normal(scale=40.0, size=shape)
    pts[..., 0, :] = 0.0
    return pts
