"""Network inputs for the parity checks: the STB pair, a synthetic headset split rendered on
the spot, or given pairs, each as given and mirrored (mirrored pairs exercise M R M)."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from handpose.bundle import BundleError


@dataclass(frozen=True)
class ParityCrops:
    """Network inputs for parity checks: view1, view2 (N, 3, 128, 128) float32 in [-0.5, 0.5],
    mirrored (N,) float32; `source` says where they came from."""

    view1: np.ndarray
    view2: np.ndarray
    mirrored: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.view1.shape[0])


def with_mirrored_copies(v1: np.ndarray, v2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs as given (mirrored 0) and flipped left-right (mirrored 1): exercises M R M."""
    f1, f2 = v1[..., ::-1], v2[..., ::-1]
    m = np.concatenate([np.zeros(len(v1)), np.ones(len(v1))]).astype(np.float32)
    return (np.ascontiguousarray(np.concatenate([v1, f1]), dtype=np.float32),
            np.ascontiguousarray(np.concatenate([v2, f2]), dtype=np.float32), m)


def stb_pair() -> tuple[np.ndarray, np.ndarray]:
    """The repository's STB pair (frame 0, a left hand) as mirrored network crops (1, 3, 128, 128) x2."""
    from adapter.demo import stb_crops
    from adapter.paths import STB_DIR
    from handpose.crop import normalise_image

    try:
        crops, _ = stb_crops(STB_DIR)
    except FileNotFoundError as exc:
        raise BundleError(f"{exc.filename}: cannot read the STB image", Path(exc.filename)) from exc
    left, right = (normalise_image(crop[:, ::-1])[None] for crop in crops)  # left hand: mirrored before the net
    return left, right


def pair_crops(root: str | Path, split: str, cams: tuple[str, str], limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Unlabeled pairs of a headset set or a folder of pairs as network crops (n, 3, 128, 128) x2."""
    from adapter.adapt import load_pairs

    pairs = load_pairs(str(root), split, tuple(cams), limit)
    x1, x2 = pairs.batch(torch.arange(len(pairs)))
    return x1.numpy(), x2.numpy()


def generated_headset(out: Path, frames: int = 4, rig: str | Path | None = None, seed: int = 7,
                      split: str = "test") -> Path:
    """A tiny synthetic headset set (all four cameras), rendered now into `out`."""
    from adapter.data.rig import load_rig
    from adapter.data.synth import Config, generate
    from adapter.paths import REPO_ROOT

    rig = Path(rig) if rig is not None else REPO_ROOT / "rigs" / "headset1.json"
    generate(Config(domain="headset", out=out, seed=seed, rig=load_rig(rig).spec, splits={split: frames},
                    workers=1), progress=False)
    return out


def default_parity_crops(frames: int = 4) -> ParityCrops:
    """The shipped model's parity set: the STB pair (mirrored) and a synthetic headset split
    generated on the spot (two camera pairs per frame, as given and mirrored)."""
    s1, s2 = stb_pair()
    with tempfile.TemporaryDirectory(prefix="s2dhand-parity-") as tmp:
        root = generated_headset(Path(tmp) / "h", frames)
        a = [pair_crops(root, "test", c, 0) for c in (("top_left", "top_right"), ("bottom_left", "bottom_right"))]
    h1, h2, hm = with_mirrored_copies(np.concatenate([p[0] for p in a]), np.concatenate([p[1] for p in a]))
    return ParityCrops(np.concatenate([s1, h1]).astype(np.float32), np.concatenate([s2, h2]).astype(np.float32),
                       np.concatenate([np.ones(1, np.float32), hm]),
                       f"STB frame 0 (mirrored) + {frames} generated headset1 frames x 2 camera pairs, "
                       "as given and mirrored")


def data_parity_crops(root: str | Path, split: str, cams: tuple[str, str], limit: int = 16) -> ParityCrops:
    """Parity on given pairs (e.g. the adaptation's own), as given and mirrored."""
    v1, v2 = pair_crops(root, split, cams, limit)
    v1, v2, m = with_mirrored_copies(v1, v2)
    return ParityCrops(v1, v2, m, f"{len(v1) // 2} pairs of {root} ({split}, {cams[0]}-{cams[1]}), "
                                  "as given and mirrored")
