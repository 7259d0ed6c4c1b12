"""Real hands labelled in 2D (one view each, intrinsics unknown) from open-mmlab/mmpose's test
data, as RealSets: FreiHAND, OneHand10K, CMU Panoptic hand (hand143_panopticdb / MPII+NZSL
manual set), COCO-WholeBody hands. Each scores the 2D error only (`has_3d` False).

All four sources give COCO-style keypoints, 21 x (x, y, v), in the OpenPose hand order, which
is this project's (0 wrist, 1-4 thumb base..tip, 5-8 index, 9-12 middle, 13-16 ring, 17-20
little): no reordering. v == 0 marks a joint not labelled (NaN in `uv`). Sides: FreiHAND shows
right hands only; Panoptic names them (`_l` / `_r` in the file name); COCO-WholeBody labels
`lefthand_*` and `righthand_*`; OneHand10K gives none, so they were read off its 4 images by
eye once and are fixed in ONEHAND10K_LEFT.
"""

from __future__ import annotations

import json
from pathlib import Path

from adapter.data.loading import DataError
from adapter.real_eval.hands import REAL_EVAL_DIR, Hand, build_set, coco_keypoints, enough_labels
from adapter.real_eval.sets import RealSet

FREIHAND_DIR = REAL_EVAL_DIR / "freihand"
ONEHAND10K_DIR = REAL_EVAL_DIR / "onehand10k"
PANOPTIC_DIR = REAL_EVAL_DIR / "panoptic_hand"
COCO_WHOLEBODY_DIR = REAL_EVAL_DIR / "coco_wholebody_hand"
# OneHand10K has no side label: the hands of its carried images read by eye (assets/real_eval/onehand10k/README.md).
ONEHAND10K_LEFT = {"9.jpg": False, "33.jpg": False, "784.jpg": False, "1402.jpg": False}


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"real set file missing: {path} (see assets/real_eval/README.md)")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def coco_hands(root: Path, annotations: str, left_of: dict[str, bool]) -> list[Hand]:
    """The hands of a COCO-style hand keypoint file (one annotation = one hand), in the order
    of its annotations, with at least MIN_LABELLED labelled joints. left_of {file name: left}."""
    data = _read_json(root / annotations)
    images = {im["id"]: im for im in data["images"]}
    hands = []
    for ann in data["annotations"]:
        im = images[ann["image_id"]]
        uv = coco_keypoints(ann["keypoints"])
        if enough_labels(uv):
            name = im["file_name"]
            hands.append(Hand(image=root / name, view=Path(name).stem, uv=uv, joints=None, K=None,
                              left=left_of[name]))
    return hands


def freihand_set(root: str | Path = FREIHAND_DIR) -> RealSet:
    """FreiHAND (mmpose test data): 8 images, 224 x 224, right hands; 2 distinct captures
    (samples 355 and 17620), each in 4 of FreiHAND's background versions."""
    root = Path(root)
    names = [im["file_name"] for im in _read_json(root / "test_freihand.json")["images"]]
    return build_set("freihand", coco_hands(root, "test_freihand.json", dict.fromkeys(names, False)), people=2)


def onehand10k_set(root: str | Path = ONEHAND10K_DIR) -> RealSet:
    """OneHand10K (mmpose test data): 4 images of 4 people, one hand each, some joints unlabelled;
    3 hands (3 people) kept (33.jpg has too few labelled joints)."""
    return build_set("onehand10k", coco_hands(Path(root), "test_onehand10k.json", ONEHAND10K_LEFT), people=3)


def panoptic_hand_set(root: str | Path = PANOPTIC_DIR) -> RealSet:
    """CMU Panoptic hand keypoints (mmpose test data): 2 images (each stored twice, `_l` for its
    left hand's label, `_r` for its right), 4 hands of 2 people."""
    root = Path(root)
    names = [im["file_name"] for im in _read_json(root / "test_panoptic.json")["images"]]
    return build_set("panoptic_hand", coco_hands(root, "test_panoptic.json",
                                                 {n: Path(n).stem.endswith("_l") for n in names}), people=2)


def coco_wholebody_hands(root: str | Path = COCO_WHOLEBODY_DIR) -> list[Hand]:
    """The valid hands of COCO-WholeBody's persons (test_coco_wholebody.json), left then right
    per person, with at least MIN_LABELLED labelled joints."""
    root = Path(root)
    data = _read_json(root / "test_coco_wholebody.json")
    images = {im["id"]: im for im in data["images"]}
    hands = []
    for ann in data["annotations"]:
        for side in ("left", "right"):
            if not ann.get(f"{side}hand_valid"):
                continue
            uv = coco_keypoints(ann[f"{side}hand_kpts"])
            if enough_labels(uv):
                name = images[ann["image_id"]]["file_name"]
                hands.append(Hand(image=root / name, view=Path(name).stem, uv=uv, joints=None, K=None,
                                  left=side == "left"))
    return hands


def coco_wholebody_hand_set(root: str | Path = COCO_WHOLEBODY_DIR) -> RealSet:
    """COCO-WholeBody hands (mmpose test data): 4 everyday photographs, 10 hands of 7 people,
    small (10-30 px boxes), several holding things."""
    return build_set("coco_wholebody_hand", coco_wholebody_hands(root), people=7)
