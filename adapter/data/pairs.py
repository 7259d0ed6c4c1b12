"""torch Datasets over unlabelled synchronised pairs a user brings: a folder of image pairs
or two videos (docs/data.md, "Loaders"). Never any label.

A folder of pairs comes from devices, so a pair that cannot be used (a file without its
partner, an unreadable or undecodable image) is skipped and recorded in `skipped`, up to
`max_skipped` of the pairs; beyond that the folder is refused with one DataError line.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
from torch.utils.data import Dataset, IterableDataset

from .loading import DataError, load_json, mirror_image, read_image, to_tensor, view_crop

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
MAX_SKIPPED = 0.05  # share of a folder's pairs that may be skipped before it is refused


class SkippedPair(NamedTuple):
    """A pair left out of a folder: its name, the file at fault and why (one line that
    names the file)."""

    name: str
    path: Path
    reason: str


def load_boxes(path: Path | None) -> dict:
    """Optional boxes JSON: {NAME: {"view1": [x0, y0, x1, y1], "view2": [...],
    "side": "right"|"left"}} (every field optional)."""
    if path is None:
        return {}
    boxes = load_json(Path(path), "boxes")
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

    boxes (optional JSON, see `load_boxes`): a per-view hand box in full-image px, cropped
    square (side max(w, h) * margin) to 128x128; without a box the whole image is the crop,
    padded square (`loading.view_crop`). side: the hand side for every pair, unless the
    boxes file gives one. Item: image1, image2 (3, 128, 128) float32, side, frame (index),
    name, cam1 'view1', cam2 'view2', mirrored. Never any label.

    Every pair is decoded once when the folder is opened, so that a bad pair is known
    before a run starts: pairs with a missing partner or an unreadable image are left out
    and listed in `skipped` (SkippedPair: name, file, reason). More than `max_skipped`
    (a share of the folder's pairs, 0 = none allowed) or no usable pair at all: DataError.
    """

    def __init__(self, root: str | Path, boxes: str | Path | None = None, side: str = "right",
                 mirror_left: bool = False, margin: float = 1.2,
                 view1: str = "view1", view2: str = "view2",
                 max_skipped: float = MAX_SKIPPED):
        if not 0.0 <= max_skipped <= 1.0:
            raise ValueError(f"max_skipped is a share of the pairs in [0, 1], got {max_skipped}")
        self.root = Path(root)
        self.v1, self.v2 = self.root / view1, self.root / view2
        for d in (self.v1, self.v2):
            if not d.is_dir():
                raise DataError(f"pair folder missing: {d}")
        n1, n2 = _images(self.v1), _images(self.v2)
        if not n1 and not n2:
            raise DataError(f"no images in {self.v1} or {self.v2}")
        self.boxes = load_boxes(Path(boxes) if boxes else None)
        self.side, self.mirror_left, self.margin = side, mirror_left, margin
        self.view_names = (view1, view2)
        skipped = [SkippedPair(name, n1.get(name) or n2[name],
                               f"{n1.get(name) or n2[name]} has no partner in "
                               f"{self.v2 if name in n1 else self.v1}")
                   for name in set(n1) ^ set(n2)]
        self.names, self.paths = [], []
        for name in sorted(set(n1) & set(n2)):
            bad = _unreadable(name, (n1[name], n2[name]))
            if bad is not None:
                skipped.append(bad)
                continue
            self.names.append(name)
            self.paths.append((n1[name], n2[name]))
        self.skipped = sorted(skipped)
        total = len(set(n1) | set(n2))
        if len(self.skipped) > max_skipped * total or not self.names:
            first = self.skipped[0]
            raise DataError(f"{len(self.skipped)} of {total} pairs in {self.root} cannot be "
                            f"used, more than max_skipped={max_skipped:g} allows (fix or "
                            f"remove them); first: {first.reason}")

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> dict:
        name = self.names[i]
        entry = self.boxes.get(name, {})
        side = entry.get("side", self.side)
        mirrored = self.mirror_left and side == "left"
        out = {"side": side, "frame": i, "name": name, "cam1": self.view_names[0],
               "cam2": self.view_names[1], "mirrored": mirrored}
        for k, path, v in (("1", self.paths[i][0], "view1"), ("2", self.paths[i][1], "view2")):
            img = view_crop(read_image(path), entry.get(v), self.margin)
            out["image" + k] = to_tensor(mirror_image(img) if mirrored else img)
        return out


def _images(folder: Path) -> dict[str, Path]:
    """NAME -> path of the images in `folder` (by extension)."""
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_EXTENSIONS}


def _unreadable(name: str, paths: tuple[Path, Path]) -> SkippedPair | None:
    """The first view of a pair that cannot be read or decoded, else None."""
    for path in paths:
        try:
            read_image(path)
        except DataError as exc:
            return SkippedPair(name, path, str(exc))
    return None


class VideoPairDataset(IterableDataset):
    """Two synchronised videos read frame by frame with cv2.VideoCapture (iterate; use
    num_workers=0). boxes: None (each frame is the crop, padded square, `loading.view_crop`),
    a fixed pair of boxes ((x0, y0, x1, y1), (x0, y0, x1, y1)), or a callable frame ->
    (box1, box2). Item: image1, image2, side, frame, cam1 'video1', cam2 'video2', mirrored.
    Videos whose frame counts differ raise DataError naming both, unless truncate=True.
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

    def _crop(self, frame_bgr, box):
        img = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB) if frame_bgr.ndim == 3 else frame_bgr
        return view_crop(img, box, self.margin)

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
