"""The real evaluation sets the scorer (bench.bench_real_sets) scores, each registered once
with its role and what of it trained anything: a small registry of loaders.

This is the one list of sets: the capture, the STB pair and the independent sets carried in
assets/real_eval (hands.py, interhand.py, coco2d.py), each with its role; `load(name)` loads
one. A new set registers with one line beside the others, at the end of this module:

    register(Registered("myset", load=my_loader, role="report", trained=None,
                        about="12 people, 1 camera, 3D labels, hands holding objects"))

where `my_loader() -> RealSet` (sets.py) raises adapter.data.datasets.DataError (or
FileNotFoundError) when its data is not here: the scorer then skips the set and says why.
Its crops are cut by one rule for every method: around the set's own boxes, or around its 2D
labels' extent with `label_crops` (the capture's margin, BOX_MARGIN); its `uv` holds its 2D
labels (full-image px) where it has 2D, its `left` the left hands.

role: 'selection' (its figures pick the shipped default) or 'report' (only ever reported),
fixed once before any model is trained against it (the assets/real_eval sets' on 2026-12-20,
docs/data.md "Independent real evaluation sets"). trained: None where the set trained nothing,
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


def hand_box(uv: np.ndarray, margin: float | None = None) -> np.ndarray:
    """The crop box (4,) x0, y0, x1, y1 px of one hand: square, `margin` (default the capture's
    BOX_MARGIN, 1.375) x the larger extent of its labelled 2D (uv (21, 2) px, NaN rows ignored)."""
    from adapter.data.real_pairs import BOX_MARGIN
    from handpose.crop import square_box

    pts = np.asarray(uv, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(-1)]
    if len(pts) < 2:
        raise ValueError("a hand box needs at least two labelled joints")
    return square_box(pts, BOX_MARGIN if margin is None else margin)


def label_crops(images: list[np.ndarray], uv: np.ndarray, margin: float | None = None,
                boxes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The crops every method gets: images (N of (H, W, 3) uint8 RGB), cut around `boxes`
    (N, 4) x0, y0, x1, y1 px when the set has its own, else `hand_box` of its 2D labels uv
    (N, 21, 2) px (`margin` x their extent, NaN joints ignored). Returns (crops (N, 128, 128,
    3) uint8, affines (N, 2, 3) full -> crop px)."""
    from handpose.crop import INPUT_SIZE, crop_image, square_box

    crops, affines = [], []
    for i, img in enumerate(images):
        box = square_box(np.reshape(boxes[i], (2, 2)), 1.0) if boxes is not None else hand_box(uv[i], margin)
        crop, affine = crop_image(img, box, INPUT_SIZE)
        crops.append(crop)
        affines.append(affine)
    return np.stack(crops), np.stack(affines)


def load(name: str) -> RealSet:
    """One registered set, loaded, by name (KeyError naming the registered ones)."""
    if name not in SETS:
        raise KeyError(f"unknown real set {name!r}: one of {', '.join(SETS)}")
    return SETS[name].load()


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


def _interhand() -> RealSet:
    from adapter.real_eval.interhand import interhand_set

    return interhand_set()


def _coco2d(name: str) -> Callable[[], RealSet]:
    def load_2d() -> RealSet:
        from adapter.real_eval import coco2d

        return getattr(coco2d, f"{name}_set")()

    return load_2d


_MMPOSE = "open-mmlab/mmpose's test data (assets/real_eval), "
# The assets/real_eval sets trained nothing (trained=None): their licences forbid training a shipped model and
# their people are in no training data (docs/data.md); roles fixed on 2026-12-20, before any training against them.
register(Registered(
    "interhand26m", load=_interhand, role="report", trained=None,
    about=_MMPOSE + "InterHand2.6M: 4 images of 4 people from 4 calibrated cameras (one each), 6 hands (3 left), "
          "3D labels (mm), 2D = their projection; no objects"))
register(Registered(
    "freihand", load=_coco2d("freihand"), role="selection", trained=None,
    about=_MMPOSE + "FreiHAND: 8 images = 2 right hands (<= 2 people) x 4 backgrounds, 1 camera each, K not carried, "
          "2D labels only; a pen-like stick held"))
register(Registered(
    "onehand10k", load=_coco2d("onehand10k"), role="selection", trained=None,
    about=_MMPOSE + "OneHand10K: web images, 3 hands of 3 people (a 4th has too few labelled joints), "
          "cameras unknown, 2D labels (some joints unlabelled); no objects"))
register(Registered(
    "panoptic_hand", load=_coco2d("panoptic_hand"), role="report", trained=None,
    about=_MMPOSE + "CMU Panoptic hand keypoints, manual set: 2 images (MPII, New Zealand Sign Language), 4 hands "
          "(2 left) of 2 people, cameras unknown, 2D labels only; a cello and its bow"))
register(Registered(
    "coco_wholebody_hand", load=_coco2d("coco_wholebody_hand"), role="report", trained=None,
    about=_MMPOSE + "COCO-WholeBody hands: 4 COCO photographs, 10 hands (5 left) of 7 people, 10-30 px, cameras "
          "unknown, 2D labels only; gloved hands gripping ski poles, handlebars"))
