"""torch Datasets over the generated sets (`python -m adapter.data synth`, docs/data.md).

- `SingleViewDataset(root, split)`: labelled crops, one at a time, left hands mirrored.
- `PairDataset(root, split, cam1, cam2, labels=False)`: the two cameras' crops of each
  frame; without labels=True no label key exists in the items at all.
- `headset_cameras(root)`, `camera_pairs(root)`, `rig_relative_rotation(root, cam1, cam2)`:
  the set's cameras and the rig's true R (x_cam2 = R @ x_cam1, rows J2 ≈ J1 @ R.T), for
  evaluation.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from handpose.crop import INPUT_SIZE, LABEL_FRAMES, camera_to_ray, crop_ray_rotation

from .loading import DataError, mirror_image, mirror_labels, read_image, to_tensor
from .rig import parse_rig, relative_rotation

REQUIRED_ANNOTATIONS = ("image", "frame", "camera", "side", "joints_cam", "uv", "uv_full",
                        "box", "crop_affine", "K", "extrinsic", "visible")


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

    mirror_left: left hands are flipped to right ones (`mirror_image`, `mirror_labels`)
    and `mirrored` is True.
    cameras: keep only these camera names (e.g. one camera of a headset set).
    label_frame: 'camera' (joints as captured) or 'ray': the joints rotated into the crop's
    ray frame (`handpose.crop.crop_ray_rotation` of the crop's K and box), the frame the
    crop itself determines; the rotation is also given as `ray_rotation` (3, 3) float64.
    """

    def __init__(self, root: str | Path, split: str, mirror_left: bool = True,
                 cameras: list[str] | None = None, label_frame: str = "camera"):
        if label_frame not in LABEL_FRAMES:
            raise ValueError(f"unknown label frame {label_frame!r}; expected one of {LABEL_FRAMES}")
        self.label_frame = label_frame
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
        ray_rotation = crop_ray_rotation(a["K"][r], a["box"][r])
        if self.label_frame == "ray":
            joints = camera_to_ray(joints.astype(np.float64), ray_rotation).astype(np.float32)
        uv = a["uv"][r].astype(np.float32)
        side = str(a["side"][r])
        mirrored = self.mirror_left and side == "left"
        if mirrored:
            img = mirror_image(img)
            uv, joints = mirror_labels(uv, joints)
        return {"image": to_tensor(img), "joints": torch.from_numpy(joints),
                "uv": torch.from_numpy(uv), "visible": torch.from_numpy(a["visible"][r].copy()),
                "side": side, "camera": str(a["camera"][r]), "frame": int(a["frame"][r]),
                "mirrored": mirrored, "ray_rotation": torch.from_numpy(ray_rotation)}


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

    def ray_rotations(self, i: int) -> np.ndarray:
        """(2, 3, 3) float64: each view's `crop_ray_rotation` (camera -> the crop's ray frame)
        from its intrinsics and crop box, camera parameters rather than labels (the ray frame
        of a mirrored pair's crops is M R M). Kept out of the items: S2DHand proper reads no
        camera parameter; `adapt --frame ray` asks for these."""
        a = self.ann
        side = str(a["side"][self.pairs[i][0]])
        out = np.stack([crop_ray_rotation(a["K"][r], a["box"][r]) for r in self.pairs[i]])
        if self.mirror_left and side == "left":
            m = np.diag([-1.0, 1.0, 1.0])
            out = m @ out @ m
        return out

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
                    uv, joints = mirror_labels(uv, joints)
                item["joints" + k] = torch.from_numpy(joints)
                item["uv" + k] = torch.from_numpy(uv)
                item["visible" + k] = torch.from_numpy(a["visible"][r].copy())
                item["K" + k] = torch.from_numpy(a["K"][r].astype(np.float32))
                item["crop_affine" + k] = torch.from_numpy(a["crop_affine"][r].astype(np.float32))
        return item
