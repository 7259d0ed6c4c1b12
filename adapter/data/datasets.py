"""torch Datasets over the generated sets and over real data a user brings (docs/data.md).

Generated sets (`python -m adapter.data synth`):
- `SingleViewDataset(root, split)`: labelled crops, one at a time, left hands mirrored.
- `PairDataset(root, split, cam1, cam2, labels=False)`: the two cameras' crops of each
  frame; without labels=True no label key exists in the items at all.
- `headset_cameras(root)`, `rig_relative_rotation(root, cam1, cam2)`: the set's cameras and
  the rig's true R (x_cam2 = R @ x_cam1, rows J2 ≈ J1 @ R.T), for evaluation.
Real data:
- `AssemblyHandsDataset` / `AssemblyHandsPairDataset`: AssemblyHands ego annotations
  (COCO-style ego_data, ego_calib, joint_3d), joints reordered to this project's order.
- `FolderPairDataset`: unlabeled pairs view1/NAME.png + view2/NAME.png (optional boxes).
- `VideoPairDataset`: two synchronised videos (iterable).

Every image reaches the network as float32 (3, 128, 128) in [-0.5, 0.5]
(handpose.crop.normalise_image); grayscale is replicated to 3 channels. Corrupt, missing or
mismatched files raise `DataError` naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset

from handpose import crop
from handpose.crop import INPUT_SIZE, crop_image, normalise_image
from handpose.skeleton import mirror_uv

from .rig import parse_rig, relative_rotation

LABEL_KEYS_SINGLE = ("joints", "uv", "visible")
PAIR_LABEL_KEYS = ("joints1", "joints2", "uv1", "uv2", "visible1", "visible2", "K1", "K2",
                   "crop_affine1", "crop_affine2")
REQUIRED_ANNOTATIONS = ("image", "frame", "camera", "side", "joints_cam", "uv", "uv_full",
                        "box", "crop_affine", "K", "extrinsic", "visible")


class DataError(ValueError):
    """A data file that is missing, unreadable or inconsistent; the message names it."""


# ---------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------


def read_image(path: Path, gray_ok: bool = True) -> np.ndarray:
    """uint8 image as RGB (H, W, 3) or gray (H, W); DataError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"image file missing: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DataError(f"cannot decode image (corrupt or not an image): {path}")
    if img.dtype != np.uint8:  # 16-bit PNGs (e.g. 10-bit mono cameras): scale to 8 bits
        img = (img.astype(np.float64) / max(float(np.iinfo(img.dtype).max), 1) * 255).round(
        ).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and np.array_equal(img[..., 0], img[..., 1]) and \
            np.array_equal(img[..., 1], img[..., 2]) and gray_ok:
        img = img[..., 0]
    return img


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """uint8 (128, 128[, 3]) -> float32 tensor (3, 128, 128) in [-0.5, 0.5]."""
    return torch.from_numpy(np.ascontiguousarray(normalise_image(img)))


def square_box(box, margin: float = 1.0) -> np.ndarray:
    """A box (x0, y0, x1, y1) -> the square of side max(w, h) * margin, same centre."""
    return crop.square_box(np.reshape(np.asarray(box, dtype=np.float64), (2, 2)), margin)


def resize_crop(img: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    if img.shape[:2] == (size, size):
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def mirror_image(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img[:, ::-1])


# ---------------------------------------------------------------------------------------
# Generated sets
# ---------------------------------------------------------------------------------------


def read_meta(root: str | Path) -> dict:
    path = Path(root) / "meta.json"
    if not path.is_file():
        raise DataError(f"not a generated data set (meta.json missing): {path}")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"corrupt meta.json: {path} ({exc})") from exc
    if not isinstance(meta, dict) or "domain" not in meta:
        raise DataError(f"meta.json without a 'domain': {path}")
    return meta


def load_annotations(root: str | Path, split: str) -> dict[str, np.ndarray]:
    """annotations.npz of a split, checked: every key present, one row per crop."""
    path = Path(root) / split / "annotations.npz"
    if not path.is_file():
        raise DataError(f"annotation file missing: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            ann = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, EOFError ...
        raise DataError(f"corrupt annotation file: {path} ({exc})") from exc
    missing = [k for k in REQUIRED_ANNOTATIONS if k not in ann]
    if missing:
        raise DataError(f"{path}: missing keys {missing}")
    n = len(ann["image"])
    shapes = {"joints_cam": (21, 3), "uv": (21, 2), "uv_full": (21, 2), "box": (4,),
              "crop_affine": (2, 3), "K": (3, 3), "extrinsic": (3, 4), "visible": (21,)}
    for k in REQUIRED_ANNOTATIONS:
        want = (n,) + shapes.get(k, ())
        if ann[k].shape != want:
            raise DataError(f"{path}: {k!r} has shape {ann[k].shape}, expected {want} "
                            f"(mismatched with {n} images)")
    return ann


class SingleViewDataset(Dataset):
    """Labelled single-view crops of a generated split.

    Item: image float32 (3, 128, 128) in [-0.5, 0.5]; joints (21, 3) float32 mm in the
    camera frame; uv (21, 2) float32 crop px; visible (21,) bool; side str ('right' /
    'left', the hand as captured); camera str; frame int; mirrored bool.

    mirror_left: left hands are flipped to right ones (image flipped left-right, uv
    mirrored with handpose.skeleton.mirror_uv, joints' x negated) and `mirrored` is True.
    The mirrored joints are a right hand in the mirrored camera: root-relative shape and
    2D labels are exact; their absolute projection matches the flipped uv only for a crop
    centred on the principal axis (the network uses root-relative 3D, so this is fine).
    cameras: keep only these camera names (e.g. one camera of a headset set).
    """

    def __init__(self, root: str | Path, split: str, mirror_left: bool = True,
                 cameras: list[str] | None = None):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.split = split
        self.ann = load_annotations(self.root, split)
        self.mirror_left = mirror_left
        keep = np.ones(len(self.ann["image"]), bool)
        if cameras is not None:
            keep &= np.isin(self.ann["camera"], list(cameras))
        self.rows = np.flatnonzero(keep)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        r = int(self.rows[i])
        a = self.ann
        img = read_image(self.root / str(a["image"][r]))
        if img.shape[:2] != (INPUT_SIZE, INPUT_SIZE):
            raise DataError(f"image is {img.shape[:2]}, expected {INPUT_SIZE}x{INPUT_SIZE}: "
                            f"{self.root / str(a['image'][r])}")
        joints = a["joints_cam"][r].astype(np.float32)
        uv = a["uv"][r].astype(np.float32)
        side = str(a["side"][r])
        mirrored = self.mirror_left and side == "left"
        if mirrored:
            img = mirror_image(img)
            uv = mirror_uv(uv, INPUT_SIZE).astype(np.float32)
            joints = joints * np.array([-1, 1, 1], np.float32)
        return {"image": to_tensor(img), "joints": torch.from_numpy(joints),
                "uv": torch.from_numpy(uv), "visible": torch.from_numpy(a["visible"][r].copy()),
                "side": side, "camera": str(a["camera"][r]), "frame": int(a["frame"][r]),
                "mirrored": mirrored}


def headset_cameras(root: str | Path) -> list[str]:
    """Camera names of a generated headset set (rig order)."""
    meta = read_meta(root)
    if meta.get("domain") != "headset" or not meta.get("rig"):
        raise DataError(f"{Path(root) / 'meta.json'}: not a headset data set")
    return [c["name"] for c in meta["rig"]["cameras"]]


def camera_pairs(root: str | Path) -> list[tuple[str, str]]:
    """The unordered camera pairs (cam1, cam2) of a headset set, rig order (6 for 4)."""
    cams = headset_cameras(root)
    return [(cams[i], cams[j]) for i in range(len(cams)) for j in range(i + 1, len(cams))]


def rig_relative_rotation(root: str | Path, cam1: str, cam2: str) -> np.ndarray:
    """The rig's true R (3, 3) with x_cam2 = R @ x_cam1 (+ t), rows J2 ≈ J1 @ R.T, for
    wrist-aligned joints of one frame. For evaluation only: adaptation never sees it."""
    meta = read_meta(root)
    if meta.get("domain") != "headset" or not meta.get("rig"):
        raise DataError(f"{Path(root) / 'meta.json'}: not a headset data set")
    rig = parse_rig(meta["rig"], str(Path(root) / "meta.json"))
    return relative_rotation(rig.camera(cam1).R, rig.camera(cam2).R)


class PairDataset(Dataset):
    """Synchronised crops of two cameras of a generated headset split, one item per frame.

    Item: image1, image2 float32 (3, 128, 128); side str; frame int; cam1, cam2 str;
    mirrored bool. With labels=True (evaluation only) also joints1/2 (21, 3) mm (each in its
    camera frame), uv1/2 (21, 2) crop px, visible1/2 (21,) bool, K1/2 (3, 3) full-image
    intrinsics, crop_affine1/2 (2, 3) full -> crop px. With labels=False those keys do not
    exist. mirror_left (default False: headset sets hold right hands): flip both views of a
    left-hand frame (labels too); the relative rotation then becomes M R M, M = diag(-1,1,1).
    """

    def __init__(self, root: str | Path, split: str, cam1: str, cam2: str,
                 labels: bool = False, mirror_left: bool = False):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        cams = headset_cameras(self.root)
        for c in (cam1, cam2):
            if c not in cams:
                raise DataError(f"{self.root / 'meta.json'}: no camera {c!r} (has {cams})")
        if cam1 == cam2:
            raise ValueError("cam1 and cam2 must differ")
        self.split, self.cam1, self.cam2 = split, cam1, cam2
        self.labels, self.mirror_left = labels, mirror_left
        ann = load_annotations(self.root, split)
        self.ann = ann
        rows1 = {int(f): i for i, (f, c) in enumerate(zip(ann["frame"], ann["camera"]))
                 if c == cam1}
        rows2 = {int(f): i for i, (f, c) in enumerate(zip(ann["frame"], ann["camera"]))
                 if c == cam2}
        if set(rows1) != set(rows2):
            odd = sorted(set(rows1) ^ set(rows2))[:5]
            raise DataError(f"{self.root / split / 'annotations.npz'}: frames {odd} have "
                            f"only one of {cam1!r}, {cam2!r}")
        self.frames = sorted(rows1)
        self.pairs = [(rows1[f], rows2[f]) for f in self.frames]

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, r: int, mirrored: bool):
        a = self.ann
        path = self.root / str(a["image"][r])
        img = read_image(path)
        if img.shape[:2] != (INPUT_SIZE, INPUT_SIZE):
            raise DataError(f"image is {img.shape[:2]}, expected {INPUT_SIZE}x{INPUT_SIZE}: "
                            f"{path}")
        if mirrored:
            img = mirror_image(img)
        return to_tensor(img)

    def __getitem__(self, i: int) -> dict:
        r1, r2 = self.pairs[i]
        a = self.ann
        side = str(a["side"][r1])
        mirrored = self.mirror_left and side == "left"
        item = {"image1": self._view(r1, mirrored), "image2": self._view(r2, mirrored),
                "side": side, "frame": int(a["frame"][r1]), "cam1": self.cam1,
                "cam2": self.cam2, "mirrored": mirrored}
        if self.labels:
            for k, r in (("1", r1), ("2", r2)):
                joints = a["joints_cam"][r].astype(np.float32)
                uv = a["uv"][r].astype(np.float32)
                if mirrored:
                    joints = joints * np.array([-1, 1, 1], np.float32)
                    uv = mirror_uv(uv, INPUT_SIZE).astype(np.float32)
                item["joints" + k] = torch.from_numpy(joints)
                item["uv" + k] = torch.from_numpy(uv)
                item["visible" + k] = torch.from_numpy(a["visible"][r].copy())
                item["K" + k] = torch.from_numpy(a["K"][r].astype(np.float32))
                item["crop_affine" + k] = torch.from_numpy(a["crop_affine"][r].astype(np.float32))
        return item


# ---------------------------------------------------------------------------------------
# AssemblyHands
# ---------------------------------------------------------------------------------------

# AssemblyHands (InterHand2.6M order, per hand): 0-3 thumb tip..base, 4-7 index tip..base,
# 8-11 middle, 12-15 ring, 16-19 little, 20 wrist; right hand 0-20, left 21-41.
# Entry j = the AssemblyHands index (within one hand) of this project's joint j.
ASSEMBLYHANDS_TO_PROJECT = np.array([20, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8,
                                     15, 14, 13, 12, 19, 18, 17, 16])


def assemblyhands_to_project(joints42: np.ndarray, side: str) -> np.ndarray:
    """(..., 42, k) AssemblyHands joints -> (..., 21, k) of one hand, this project's order."""
    offset = 0 if side == "right" else 21
    return np.asarray(joints42)[..., offset + ASSEMBLYHANDS_TO_PROJECT, :]


def _load_json(path: Path, what: str):
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file missing: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"corrupt {what} file: {path} ({exc})") from exc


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
        data = _load_json(Path(ego_data), "AssemblyHands ego_data")
        calib = _load_json(Path(ego_calib), "AssemblyHands ego_calib")
        j3d = _load_json(Path(joint_3d), "AssemblyHands joint_3d")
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
            Rt = np.asarray(self._calib[seq]["extrinsics"]["%06d" % f][cam], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{self._sources[1]}: no calibration for {seq}/{cam}/frame {f}"
                            ) from exc
        if K.shape != (3, 3) or Rt.shape != (3, 4):
            raise DataError(f"{self._sources[1]}: bad calibration shapes for {seq}/{cam}")
        return K, Rt

    def world_joints(self, im: dict) -> np.ndarray:
        seq, f = str(im["seq_name"]), int(im["frame_idx"])
        try:
            w = np.asarray(self._joints[seq]["%06d" % f]["world_coord"], dtype=np.float64)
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
        crop, affine = crop_image(img, square_box(box, self.margin))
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
            uv = mirror_uv(uv, INPUT_SIZE).astype(np.float32)
            joints = joints * np.array([-1, 1, 1], np.float32)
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
                uv = mirror_uv(uv, INPUT_SIZE).astype(np.float32)
                joints = joints * np.array([-1, 1, 1], np.float32)
            item["image" + k] = to_tensor(img)
            if self.labels:
                item["joints" + k] = torch.from_numpy(joints)
                item["uv" + k] = torch.from_numpy(uv)
                item["visible" + k] = torch.from_numpy(d["visible"])
                item["K" + k] = torch.from_numpy(d["K"])
                item["crop_affine" + k] = torch.from_numpy(d["crop_affine"])
        return item


# ---------------------------------------------------------------------------------------
# Unlabelled real pairs
# ---------------------------------------------------------------------------------------

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp")


def _load_boxes(path: Path | None) -> dict:
    """Optional boxes JSON: {NAME: {"view1": [x0, y0, x1, y1], "view2": [...],
    "side": "right"|"left"}} (every field optional)."""
    if path is None:
        return {}
    boxes = _load_json(Path(path), "boxes")
    if not isinstance(boxes, dict):
        raise DataError(f"boxes file must map names to objects: {path}")
    for name, entry in boxes.items():
        if not isinstance(entry, dict):
            raise DataError(f"boxes file entry {name!r} must be an object: {path}")
        for v in ("view1", "view2"):
            b = entry.get(v)
            if b is not None and (not isinstance(b, list) or len(b) != 4
                                  or not b[2] > b[0] or not b[3] > b[1]):
                raise DataError(f"boxes file: {name!r}/{v} must be [x0, y0, x1, y1] with "
                                f"x1 > x0, y1 > y0: {path}")
    return boxes


class FolderPairDataset(Dataset):
    """Unlabelled synchronised pairs: <root>/view1/NAME.png beside <root>/view2/NAME.png.

    boxes (optional JSON, see `_load_boxes`): a per-view hand box in full-image px, cropped
    square (side max(w, h) * margin) to 128x128; without a box the image is taken to be a
    hand crop already and resized to 128x128. side: the hand side for every pair, unless
    the boxes file gives one. Item: image1, image2 (3, 128, 128) float32, side, frame
    (index), name, cam1 'view1', cam2 'view2', mirrored. Never any label.
    """

    def __init__(self, root: str | Path, boxes: str | Path | None = None, side: str = "right",
                 mirror_left: bool = False, margin: float = 1.2,
                 view1: str = "view1", view2: str = "view2"):
        self.root = Path(root)
        self.v1, self.v2 = self.root / view1, self.root / view2
        for d in (self.v1, self.v2):
            if not d.is_dir():
                raise DataError(f"pair folder missing: {d}")
        n1 = {p.stem: p for p in sorted(self.v1.iterdir()) if p.suffix.lower() in _IMAGE_EXT}
        n2 = {p.stem: p for p in sorted(self.v2.iterdir()) if p.suffix.lower() in _IMAGE_EXT}
        lonely = sorted(set(n1) ^ set(n2))
        if lonely:
            name = lonely[0]
            have = n1.get(name) or n2.get(name)
            other = self.v2 if name in n1 else self.v1
            raise DataError(f"{have} has no partner in {other} "
                            f"({len(lonely)} unmatched file(s))")
        if not n1:
            raise DataError(f"no images in {self.v1}")
        self.names = sorted(n1)
        self.paths = [(n1[k], n2[k]) for k in self.names]
        self.boxes = _load_boxes(Path(boxes) if boxes else None)
        self.side, self.mirror_left, self.margin = side, mirror_left, margin
        self.view_names = (view1, view2)

    def __len__(self) -> int:
        return len(self.names)

    def _crop(self, path: Path, box) -> np.ndarray:
        img = read_image(path)
        if box is None:
            return resize_crop(img)
        return crop_image(img, square_box(box, self.margin))[0]

    def __getitem__(self, i: int) -> dict:
        name = self.names[i]
        entry = self.boxes.get(name, {})
        side = entry.get("side", self.side)
        mirrored = self.mirror_left and side == "left"
        out = {"side": side, "frame": i, "name": name, "cam1": self.view_names[0],
               "cam2": self.view_names[1], "mirrored": mirrored}
        for k, path, v in (("1", self.paths[i][0], "view1"), ("2", self.paths[i][1], "view2")):
            img = self._crop(path, entry.get(v))
            out["image" + k] = to_tensor(mirror_image(img) if mirrored else img)
        return out


class VideoPairDataset(IterableDataset):
    """Two synchronised videos read frame by frame with cv2.VideoCapture (iterate; use
    num_workers=0). boxes: None (frames are hand crops, resized), a fixed pair of boxes
    ((x0, y0, x1, y1), (x0, y0, x1, y1)), or a callable frame -> (box1, box2).
    Item: image1, image2, side, frame, cam1 'video1', cam2 'video2', mirrored. Videos whose
    frame counts differ raise DataError naming both, unless truncate=True.
    """

    def __init__(self, video1: str | Path, video2: str | Path, boxes=None, side: str = "right",
                 mirror_left: bool = False, step: int = 1, margin: float = 1.2,
                 truncate: bool = False):
        self.paths = (Path(video1), Path(video2))
        self.counts = []
        for p in self.paths:
            if not p.is_file():
                raise DataError(f"video file missing: {p}")
            cap = cv2.VideoCapture(str(p))
            ok = cap.isOpened()
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
            ok = ok and cap.read()[0]
            cap.release()
            if not ok:
                raise DataError(f"cannot decode video (corrupt or unsupported): {p}")
            self.counts.append(n)
        if self.counts[0] != self.counts[1] and not truncate:
            raise DataError(f"videos differ in length: {self.paths[0]} has {self.counts[0]} "
                            f"frames, {self.paths[1]} has {self.counts[1]}")
        self.boxes, self.side, self.mirror_left = boxes, side, mirror_left
        self.step, self.margin = max(1, int(step)), margin

    def __len__(self) -> int:
        return (min(self.counts) + self.step - 1) // self.step

    def _boxes(self, frame: int):
        if self.boxes is None:
            return None, None
        if callable(self.boxes):
            return self.boxes(frame)
        return self.boxes

    def _crop(self, frame_bgr: np.ndarray, box) -> np.ndarray:
        img = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB) if frame_bgr.ndim == 3 else frame_bgr
        if box is None:
            return resize_crop(img)
        return crop_image(img, square_box(box, self.margin))[0]

    def __iter__(self):
        caps = [cv2.VideoCapture(str(p)) for p in self.paths]
        mirrored = self.mirror_left and self.side == "left"
        try:
            frame = 0
            while True:
                ok1, f1 = caps[0].read()
                ok2, f2 = caps[1].read()
                if not (ok1 and ok2):
                    if ok1 != ok2 and frame < min(self.counts):
                        bad = self.paths[1] if ok1 else self.paths[0]
                        raise DataError(f"video ended early (frame {frame}): {bad}")
                    return
                if frame % self.step == 0:
                    b1, b2 = self._boxes(frame)
                    c1, c2 = self._crop(f1, b1), self._crop(f2, b2)
                    if mirrored:
                        c1, c2 = mirror_image(c1), mirror_image(c2)
                    yield {"image1": to_tensor(c1), "image2": to_tensor(c2),
                           "side": self.side, "frame": frame, "cam1": "video1",
                           "cam2": "video2", "mirrored": mirrored}
                frame += 1
        finally:
            for c in caps:
                c.release()
