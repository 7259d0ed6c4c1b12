"""What every loader shares: its error, image decoding, the network's tensor form, boxes and
the mirroring of a left hand's view (docs/data.md, "Loaders").

Every image reaches the network as float32 (3, 128, 128) in [-0.5, 0.5]
(handpose.crop.normalise_image); grayscale is replicated to 3 channels.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from adapter.errors import AdapterError
from handpose.crop import INPUT_SIZE, crop_image, full_image_box, normalise_image, square_box
from handpose.skeleton import mirror_joints, mirror_uv


class DataError(AdapterError):
    """A data file that is missing, unreadable or inconsistent; the message names it."""


def read_image(path: Path, gray_ok: bool = True) -> np.ndarray:
    """uint8 image as RGB (H, W, 3) or gray (H, W); DataError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"image file missing: {path}")
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise DataError(f"cannot read image file: {path} ({exc.strerror or exc})") from exc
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


def view_crop(img: np.ndarray, box=None, margin: float = 1.0) -> np.ndarray:
    """The 128x128 crop (uint8) of a view (H, W[, 3]): its hand box (x0, y0, x1, y1)
    full-image px made square (side max(w, h) * margin), or without a box the whole image,
    padded to a square and never stretched (`handpose.crop.full_image_box`, the service's
    rule, so a job adapts on the crops that serving sees)."""
    square = full_image_box(*img.shape[:2]) if box is None else square_box(np.reshape(box, (2, 2)), margin)
    return crop_image(img, square)[0]


def mirror_image(img: np.ndarray) -> np.ndarray:
    """A crop (H, W[, 3]) flipped left-right (a left hand becomes a right one)."""
    return np.ascontiguousarray(img[:, ::-1])


def mirror_labels(uv: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The labels of a crop flipped by `mirror_image`: uv (21, 2) crop px and joints
    (21, 3) mm camera frame -> float32 labels of the right hand in the mirrored camera.

    Root-relative shape and 2D labels are exact; the mirrored joints' absolute projection
    matches the flipped uv only for a crop centred on the principal axis (the network
    uses root-relative 3D, so this is fine)."""
    return (mirror_uv(uv, INPUT_SIZE).astype(np.float32),
            mirror_joints(joints).astype(np.float32))


def load_json(path: Path, what: str):
    """The parsed JSON file `path` (`what` names it in errors); DataError if missing or
    corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file missing: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"corrupt {what} file: {path} ({exc})") from exc
