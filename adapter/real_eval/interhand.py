"""InterHand2.6M frames carried by open-mmlab/mmpose's test data (assets/real_eval/interhand26m):
real images with 3D joints and calibrated cameras, as a RealSet.

Source files, unchanged: `test_interhand2.6m_data.json` (images: id, file_name, capture,
subject, camera; annotations: image_id, joint_valid (42,), hand_type), `..._camera.json`
({capture: {campos, camrot, focal, princpt}: {camera: ...}}), `..._joint_3d.json`
({capture: {frame: {world_coord (42, 3) mm, joint_valid}}}). Per hand the InterHand2.6M order
(thumb tip .. base, index, middle, ring, little, wrist last; right hand 0-20, left 21-41) is
the one AssemblyHands uses, converted with adapter.data.assemblyhands.ASSEMBLYHANDS_TO_PROJECT.
World -> camera: x_cam = camrot @ (x_world - campos), mm. Every hand with all 21 joints valid
is kept, left hands included (RealSet.left).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from adapter.data.assemblyhands import ASSEMBLYHANDS_TO_PROJECT
from adapter.data.loading import DataError
from adapter.real_eval.hands import REAL_EVAL_DIR, Hand, build_set
from adapter.real_eval.sets import RealSet

INTERHAND_DIR = REAL_EVAL_DIR / "interhand26m"
_FILES = ("test_interhand2.6m_data.json", "test_interhand2.6m_camera.json", "test_interhand2.6m_joint_3d.json")


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"real set file missing: {path} (see assets/real_eval/README.md)")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def camera_intrinsics(focal: list[float], princpt: list[float]) -> np.ndarray:
    """K (3, 3) px from InterHand2.6M's focal (fx, fy) and principal point (cx, cy)."""
    return np.array([[focal[0], 0.0, princpt[0]], [0.0, focal[1], princpt[1]], [0.0, 0.0, 1.0]])


def world_to_camera(world: np.ndarray, camrot: np.ndarray, campos: np.ndarray) -> np.ndarray:
    """World joints (..., N, 3) mm -> that camera's frame: x_cam = camrot @ (x - campos)."""
    return (np.asarray(world, dtype=np.float64) - np.asarray(campos, dtype=np.float64)) @ np.asarray(camrot).T


def project(joints: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of joints (..., N, 3) mm (z forward) with K (3, 3) -> (..., N, 2) px."""
    p = np.asarray(joints, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return p[..., :2] / p[..., 2:]


def interhand_hands(root: str | Path = INTERHAND_DIR) -> list[Hand]:
    """Every hand of the carried frames with all 21 joints valid, in the images' order, right
    hand before left within an image: 3D in its camera's frame (mm, this project's order), 2D
    = that 3D projected with the camera's K (px)."""
    root = Path(root)
    data, cams, joints3d = (_read_json(root / f) for f in _FILES)
    by_image = {a["image_id"]: a for a in data["annotations"]}
    hands = []
    for im in data["images"]:
        ann, cap, cam = by_image[im["id"]], str(im["capture"]), str(im["camera"])
        rec = joints3d[cap][str(im["frame_idx"])]
        world = np.asarray(rec["world_coord"], dtype=np.float64)
        valid = np.asarray(ann["joint_valid"], dtype=np.float64).reshape(-1) > 0
        K = camera_intrinsics(cams[cap]["focal"][cam], cams[cap]["princpt"][cam])
        cam_joints = world_to_camera(world, np.asarray(cams[cap]["camrot"][cam]), np.asarray(cams[cap]["campos"][cam]))
        for side, offset in (("right", 0), ("left", 21)):
            idx = offset + ASSEMBLYHANDS_TO_PROJECT
            if not valid[idx].all():
                continue
            j = cam_joints[idx]
            hands.append(Hand(image=root / im["file_name"], view=f"cap{cap}_cam{cam}", uv=project(j, K),
                              joints=j, K=K, left=side == "left"))
    return hands


def interhand_set(root: str | Path = INTERHAND_DIR) -> RealSet:
    """InterHand2.6M (mmpose test data) as a RealSet: 4 views (one image, capture and camera
    each), 6 hands (frames), 3D reference in each camera's frame (mm), 4 subjects."""
    return build_set("interhand26m", interhand_hands(root), people=4)
