"""The unlabeled pairs adaptation runs on, decoded once into memory as uint8 (a generated
headset set's split for one camera pair, or a folder of pairs from devices), and their
fingerprint. No label is ever read: generated sets are opened with labels=False."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from adapter.data.pairs import MAX_SKIPPED


@dataclass
class PairSet:
    """Unlabeled pairs in memory: images1, images2 (N, 3, S, S) uint8; frame ids (N,);
    skipped: the source's pairs left out (a folder's unmatched or unreadable files), each
    {"name", "file", "reason"}; rays (N, 2, 3, 3) float64, each view's camera -> crop-ray-frame
    rotation (`handpose.crop.crop_ray_rotation`), only where asked for (`adapt --frame ray`)."""

    images1: torch.Tensor
    images2: torch.Tensor
    frames: np.ndarray
    skipped: list[dict] = field(default_factory=list)
    rays: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.images1.shape[0]

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.images1[index].float() / 255.0 - 0.5, self.images2[index].float() / 255.0 - 0.5)


def open_pairs(root: str, split: str, cams: tuple[str, str], max_skipped: float = MAX_SKIPPED):
    """The unlabeled pair loader for `root`: a generated headset set (its `split`, cameras
    `cams`, opened with labels=False) or a plain folder of pairs (view1/NAME.png beside
    view2/NAME.png, hand crops; up to `max_skipped` of them unusable, skipped and listed).
    Either way no label is ever read."""
    from adapter.data.datasets import FolderPairDataset, PairDataset

    if (Path(root) / "view1").is_dir():
        return FolderPairDataset(root, max_skipped=max_skipped)
    return PairDataset(root, split, cams[0], cams[1], labels=False)


def load_pairs(root: str, split: str, cams: tuple[str, str], limit: int = 0,
               max_skipped: float = MAX_SKIPPED, rays: bool = False) -> PairSet:
    """Decode the unlabeled pairs of one camera pair into memory (see `open_pairs`); with
    `rays`, also each view's crop-ray rotation, which needs the crops' intrinsics and boxes
    (a generated headset set has them; a folder of pairs does not: ConfigError)."""
    ds = open_pairs(root, split, cams, max_skipped)
    if rays and not hasattr(ds, "ray_rotations"):
        from adapter.errors import ConfigError

        raise ConfigError(f"{root}: the ray frame needs each crop's intrinsics and box, which a folder of "
                          "pairs does not give; adapt it in the camera frame (--frame camera)")
    skipped = [{"name": p.name, "file": str(p.path), "reason": p.reason} for p in getattr(ds, "skipped", [])]
    if skipped:
        print(f"skipped {len(skipped)} unusable pair(s) of {root} (listed in the log); first: {skipped[0]['reason']}")
    n = len(ds) if not limit else min(limit, len(ds))
    im1, im2, frames, ray = [], [], [], []
    for i in tqdm(range(n), desc=f"loading pairs {cams[0]}-{cams[1]}", unit="pair", leave=False):
        item = ds[i]
        im1.append(np.round((np.asarray(item["image1"]) + 0.5) * 255.0).astype(np.uint8))
        im2.append(np.round((np.asarray(item["image2"]) + 0.5) * 255.0).astype(np.uint8))
        frames.append(int(item["frame"]))
        if rays:
            ray.append(ds.ray_rotations(i))
    if not im1:
        from adapter.data.datasets import DataError

        raise DataError(f"no pairs for {cams[0]}-{cams[1]} in {root}/{split}")
    return PairSet(torch.from_numpy(np.stack(im1)), torch.from_numpy(np.stack(im2)), np.asarray(frames), skipped,
                   torch.from_numpy(np.stack(ray)) if rays else None)


def pairs_fingerprint(pairs: PairSet) -> str:
    """SHA-256 over the adaptation images, recorded so a bundle says what it was adapted on."""
    h = hashlib.sha256()
    h.update(pairs.images1.numpy().tobytes())
    h.update(pairs.images2.numpy().tobytes())
    return h.hexdigest()
