"""The real evaluation sets the scorer (bench.bench_real_sets) scores, each registered once
with its role and what of it trained anything: a small registry of loaders.

A new set registers with one line beside the capture's, at the end of this module:

    register(Registered("myset", load=my_loader, role="report", trained=None,
                        about="12 people, 1 camera, 3D labels, hands holding objects"))

where `my_loader() -> RealSet` (sets.py) raises adapter.data.datasets.DataError (or
FileNotFoundError) when its data is not here: the scorer then skips the set and says why.
Its crops are cut by one rule for every method: around the set's own boxes, or around its 2D
labels' extent with `label_crops` (the capture's margin, BOX_MARGIN); its `uv` holds its 2D
labels (full-image px) where it has 2D, its `left` the left hands.

role: 'selection' (its figures pick the shipped default) or 'report' (only ever reported),
fixed before any model is trained against it. trained: None where the set trained nothing,
else what of it trained which model; train_frames: the frames [first, end) that did, scored
apart from the rest (held out).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from adapter.real_eval.sets import RealSet

ROLES = ("selection", "report")


@dataclass(frozen=True)
class Registered:
    """One set's registration: name (the tables'), load () -> RealSet, role (ROLES), trained
    (None: nothing of it trained a model; else what did), about (one line: people, cameras,
    labels, reference), train_frames [first, end) of its frames that trained (or None)."""

    name: str
    load: Callable[[], RealSet]
    role: str
    trained: str | None
    about: str
    train_frames: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"set {self.name!r}: role {self.role!r} is not one of {ROLES}")


SETS: dict[str, Registered] = {}


def register(entry: Registered) -> Registered:
    """Add a set to the registry (a name once only)."""
    if entry.name in SETS:
        raise ValueError(f"a set named {entry.name!r} is registered already")
    SETS[entry.name] = entry
    return entry


def label_crops(images: list[np.ndarray], uv: np.ndarray, margin: float | None = None,
                boxes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The crops every method gets: images (N of (H, W, 3) uint8 RGB), cut around `boxes`
    (N, 4) x0, y0, x1, y1 px when the set has its own, else a square of `margin` (default
    the capture's BOX_MARGIN, 1.375) x the extent of its 2D labels uv (N, 21, 2) px (NaN
    joints ignored). Returns (crops (N, 128, 128, 3) uint8, affines (N, 2, 3) full -> crop px)."""
    from adapter.data.real_pairs import BOX_MARGIN
    from handpose.crop import INPUT_SIZE, box_to_affine, crop_image, square_box

    m = BOX_MARGIN if margin is None else margin
    crops, affines = [], []
    for i, img in enumerate(images):
        if boxes is not None:
            box = square_box(np.reshape(boxes[i], (2, 2)), 1.0)
        else:
            pts = np.asarray(uv[i], dtype=np.float64)
            box = square_box(pts[np.isfinite(pts).all(-1)], m)
        crops.append(crop_image(img, box, INPUT_SIZE)[0])
        affines.append(box_to_affine(box, INPUT_SIZE))
    return np.stack(crops), np.stack(affines)


def _capture() -> RealSet:
    from adapter.real_eval.capture import load_capture_set

    return load_capture_set()[2]


register(Registered(
    "capture", load=_capture, role="report",
    trained="frames 0-59 of its 4 cameras trained the distillation (MediaPipe's labels; detnet_light_real is "
            "distilled there); frames 60-99 held out",
    about="the 4-camera capture of ../shared (one person, one right hand, one table), frames 0-99; reference: "
          "MediaPipe's 2D triangulated over the 4 calibrated cameras (flatters MediaPipe); crops 1.375x MediaPipe's "
          "2D boxes",
    train_frames=(0, 60)))


def _stb() -> RealSet:
    from adapter.real_eval.side_sets import stb_set

    return stb_set()


register(Registered(
    "stb", load=_stb, role="report",
    trained="no image; its 1500 B1Counting 3D poses (assets/stb) are articulations of the synthetic generator, "
            "frame 0's among them",
    about="the STB pair carried in assets/stb: frame 0 of B1Counting, one person, a left hand, a rectified "
          "stereo pair (2 views, R = identity), STB's own 3D labels; crops 1.375x the labels' 2D extent"))
# The other sets register here, one line each (module doc).
