"""torch Datasets over AssemblyHands egocentric annotations (COCO-style ego_data, ego_calib,
joint_3d), joints reordered to this project's order (docs/data.md, "Loaders")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from handpose.crop import crop_image, square_box

from .loading import DataError, load_json, mirror_image, mirror_labels, read_image, to_tensor

# AssemblyHands (InterHand2.6M order, per hand): 0-3 thumb tip..base, 4-7 index tip..base,
# 8-11 middle, 12-15 ring, 16-19 little, 20 wrist; right hand 0-20, left 21-41.
# Entry j = the AssemblyHands index (within one hand) of this project's joint j.
ASSEMBLYHANDS_TO_PROJECT = np.array([20, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8,
                                     15, 14, 13, 12, 19, 18, 17, 16])


def assemblyhands_to_project(joints42: np.ndarray, side: str) -> np.ndarray:
    """(..., 42, k) AssemblyHands joints -> (..., 21, k) of one hand, this project's order."""
    offset = 0 if side == "right" else 21
    return np.asarray(joints42)[..., offset + ASSEMBLYHANDS_TO_PROJECT, :]


class AssemblyHandsDataset(Dataset):
    """Hand crops of AssemblyHands egocentric images with their 3D labels.

    ego_data: COCO-style JSON (images: id, file_name, seq_name, camera, frame_idx;
    annotations: image_id, bbox {'right'|'left': [x0, y0, x1, y1] or None},
    joint_valid [42]); ego_calib: {"calibration": {seq: {"intrinsics": {cam+"_mono10bit":
    3x3}, "extrinsics": {"%06d" % frame: {cam+"_mono10bit": 3x4}}}}}; joint_3d:
    {"annotations": {seq: {"%06d" % frame: {"world_coord": 42x3 mm}}}}; image_root: the
    folder file_name is relative to. World -> camera: x_cam = R x_world + t ([R | t]).
    The pinhole intrinsics are used as given (rectified images).

    One item per (image, hand with a box): the square box (side = max(w, h) * margin) is
    cropped to 128x128. Item: like SingleViewDataset (image, joints (21, 3) mm camera
    frame, uv (21, 2) crop px, visible = joint_valid, side, camera, frame, mirrored) plus
    seq str, K (3, 3) and crop_affine (2, 3). Left hands mirrored as in SingleViewDataset.
    """

    def __init__(self, ego_data: str | Path, ego_calib: str | Path, joint_3d: str | Path,
                 image_root: str | Path, sides=("right", "left"), mirror_left: bool = True,
                 margin: float = 1.2, cameras: list[str] | None = None):
        self.image_root = Path(image_root)
        self.mirror_left, self.margin = mirror_left, margin
        data = load_json(Path(ego_data), "AssemblyHands ego_data")
        calib = load_json(Path(ego_calib), "AssemblyHands ego_calib")
        j3d = load_json(Path(joint_3d), "AssemblyHands joint_3d")
        try:
            images = {im["id"]: im for im in data["images"]}
            anns = data["annotations"]
            self._calib = calib["calibration"]
            self._joints = j3d["annotations"]
        except (KeyError, TypeError) as exc:
            raise DataError(f"AssemblyHands files lack the expected keys ({exc}): "
                            f"{ego_data}, {ego_calib}, {joint_3d}") from exc
        self.items = []
        for ann in anns:
            im = images.get(ann.get("image_id"))
            if im is None:
                raise DataError(f"{ego_data}: annotation refers to missing image id "
                                f"{ann.get('image_id')!r}")
            if cameras is not None and im["camera"] not in cameras:
                continue
            for side in sides:
                box = (ann.get("bbox") or {}).get(side)
                if box is None:
                    continue
                self.items.append((im, ann, side, box))
        self._sources = (str(ego_data), str(ego_calib), str(joint_3d))

    def __len__(self) -> int:
        return len(self.items)

    def camera_params(self, im: dict) -> tuple[np.ndarray, np.ndarray]:
        seq, cam, f = str(im["seq_name"]), im["camera"] + "_mono10bit", int(im["frame_idx"])
        try:
            K = np.asarray(self._calib[seq]["intrinsics"][cam], dtype=np.float64)
            Rt = np.asarray(self._calib[seq]["extrinsics"][f"{f:06d}"][cam], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{self._sources[1]}: no calibration for {seq}/{cam}/frame {f}"
                            ) from exc
        if K.shape != (3, 3) or Rt.shape != (3, 4):
            raise DataError(f"{self._sources[1]}: bad calibration shapes for {seq}/{cam}")
        return K, Rt

    def world_joints(self, im: dict) -> np.ndarray:
        seq, f = str(im["seq_name"]), int(im["frame_idx"])
        try:
            w = np.asarray(self._joints[seq][f"{f:06d}"]["world_coord"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{self._sources[2]}: no joints for {seq} frame {f}") from exc
        if w.shape != (42, 3):
            raise DataError(f"{self._sources[2]}: world_coord of {seq} frame {f} is "
                            f"{w.shape}, expected (42, 3)")
        return w

    def load(self, i: int) -> dict:
        """Item i as numpy arrays (the crop as uint8), before tensor conversion."""
        im, ann, side, box = self.items[i]
        K, Rt = self.camera_params(im)
        world = assemblyhands_to_project(self.world_joints(im), side)
        cam = world @ Rt[:, :3].T + Rt[:, 3]
        uv_full = cam[:, :2] / cam[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        valid = np.asarray(ann.get("joint_valid", np.ones(42)), dtype=np.float64).reshape(-1)
        if valid.size != 42:
            raise DataError(f"{self._sources[0]}: joint_valid of image {im['id']} has "
                            f"{valid.size} entries, expected 42")
        visible = assemblyhands_to_project(valid[:, None], side)[:, 0] > 0
        img = read_image(self.image_root / im["file_name"])
        crop, affine = crop_image(img, square_box(np.reshape(box, (2, 2)), self.margin))
        uv = uv_full @ affine[:, :2].T + affine[:, 2]
        return {"image": crop, "joints": cam.astype(np.float32), "uv": uv.astype(np.float32),
                "visible": visible, "side": side, "camera": str(im["camera"]),
                "frame": int(im["frame_idx"]), "seq": str(im["seq_name"]),
                "K": K.astype(np.float32), "crop_affine": affine.astype(np.float32)}

    def __getitem__(self, i: int) -> dict:
        d = self.load(i)
        mirrored = self.mirror_left and d["side"] == "left"
        img, joints, uv = d["image"], d["joints"], d["uv"]
        if mirrored:
            img = mirror_image(img)
            uv, joints = mirror_labels(uv, joints)
        return {"image": to_tensor(img), "joints": torch.from_numpy(joints),
                "uv": torch.from_numpy(uv), "visible": torch.from_numpy(d["visible"]),
                "side": d["side"], "camera": d["camera"], "frame": d["frame"],
                "mirrored": mirrored, "seq": d["seq"], "K": torch.from_numpy(d["K"]),
                "crop_affine": torch.from_numpy(d["crop_affine"])}


class AssemblyHandsPairDataset(Dataset):
    """Two AssemblyHands cameras of the same (sequence, frame, hand): image1, image2, side,
    frame, cam1, cam2, seq, mirrored; labels=True adds joints1/2, uv1/2, visible1/2, K1/2,
    crop_affine1/2 (evaluation only). Frames where either camera lacks the hand are skipped.
    """

    def __init__(self, ego_data, ego_calib, joint_3d, image_root, cam1: str, cam2: str,
                 labels: bool = False, sides=("right", "left"), mirror_left: bool = False,
                 margin: float = 1.2):
        self.single = AssemblyHandsDataset(ego_data, ego_calib, joint_3d, image_root, sides,
                                           mirror_left=False, margin=margin,
                                           cameras=[cam1, cam2])
        self.cam1, self.cam2, self.labels, self.mirror_left = cam1, cam2, labels, mirror_left
        index: dict = {}
        for i, (im, _, side, _) in enumerate(self.single.items):
            index.setdefault((str(im["seq_name"]), int(im["frame_idx"]), side), {})[
                im["camera"]] = i
        self.pairs = [(k, v[cam1], v[cam2]) for k, v in sorted(index.items())
                      if cam1 in v and cam2 in v]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict:
        (seq, frame, side), i1, i2 = self.pairs[i]
        d1, d2 = self.single.load(i1), self.single.load(i2)
        mirrored = self.mirror_left and side == "left"
        item = {"side": side, "frame": frame, "cam1": self.cam1, "cam2": self.cam2,
                "seq": seq, "mirrored": mirrored}
        for k, d in (("1", d1), ("2", d2)):
            img, joints, uv = d["image"], d["joints"], d["uv"]
            if mirrored:
                img = mirror_image(img)
                uv, joints = mirror_labels(uv, joints)
            item["image" + k] = to_tensor(img)
            if self.labels:
                item["joints" + k] = torch.from_numpy(joints)
                item["uv" + k] = torch.from_numpy(uv)
                item["visible" + k] = torch.from_numpy(d["visible"])
                item["K" + k] = torch.from_numpy(d["K"])
                item["crop_affine" + k] = torch.from_numpy(d["crop_affine"])
        return item
