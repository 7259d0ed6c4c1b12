"""Contact sheets: a PNG grid of crops with the labelled 2D skeleton drawn on them.

    python -m adapter.data sheet --root data/source --split train --out docs/contact_source.png
    python -m adapter.data sheet --root data/h1 --split test --by-camera --rows 4 --out docs/contact_4cams.png

Bones are coloured by finger (thumb red, index orange, middle yellow, ring green, little
blue); a filled dot is a visible joint, a hollow one a joint that is occluded or outside
the crop. --by-camera puts one frame per row and its cameras side by side.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from handpose.skeleton import BONES, finger_of

FINGER_BGR = {"thumb": (60, 60, 230), "index": (40, 150, 255), "middle": (40, 220, 230),
              "ring": (80, 200, 60), "little": (230, 140, 40), None: (255, 255, 255)}


def draw_skeleton(image: np.ndarray, uv: np.ndarray, visible: np.ndarray,
                  scale: float = 1.0) -> np.ndarray:
    """BGR uint8 image (H, W, 3) scaled by `scale` with the skeleton uv (21, 2) drawn."""
    img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    img = img.copy()
    pts = (np.asarray(uv, dtype=np.float64) + 0.5) * scale - 0.5
    p16 = np.round(pts * 16).astype(np.int64)
    for a, b in BONES:
        cv2.line(img, tuple(int(x) for x in p16[a]), tuple(int(x) for x in p16[b]),
                 FINGER_BGR[finger_of(b)], 1, cv2.LINE_AA, 4)
    for j in range(len(pts)):
        col = FINGER_BGR[finger_of(j)]
        cv2.circle(img, tuple(int(x) for x in p16[j]), int(2.2 * 16), col,
                   -1 if visible[j] else 1, cv2.LINE_AA, 4)
    return img


def _tile(images: list[np.ndarray], cols: int, pad: int = 2) -> np.ndarray:
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        sheet[pad + r * (h + pad):pad + r * (h + pad) + h,
              pad + c * (w + pad):pad + c * (w + pad) + w] = im
    return sheet


def _label(img: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def contact_sheet(root: str | Path, split: str, out: str | Path, count: int = 24,
                  cols: int = 6, scale: float = 1.5, by_camera: bool = False,
                  rows: int = 4, start: int = 0) -> Path:
    """Write a contact sheet of a generated split (labels read straight from
    annotations.npz, images as stored, left hands NOT mirrored). Returns the path."""
    root = Path(root)
    with np.load(root / split / "annotations.npz") as z:
        ann = {k: z[k] for k in ("image", "frame", "camera", "side", "uv", "visible")}
    n = len(ann["image"])
    if n == 0:
        raise ValueError(f"{root / split}: no samples")
    if by_camera:
        cams = list(dict.fromkeys(ann["camera"].tolist()))
        frames = list(dict.fromkeys(ann["frame"].tolist()))[start:start + rows]
        order = []
        for f in frames:
            for c in cams:
                hit = np.flatnonzero((ann["frame"] == f) & (ann["camera"] == c))
                order += hit[:1].tolist()
        cols = len(cams)
    else:
        order = list(range(start, min(n, start + count)))
    tiles = []
    for i in order:
        img = cv2.imread(str(root / ann["image"][i]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FileNotFoundError(f"cannot read {root / ann['image'][i]}")
        tile = draw_skeleton(img, ann["uv"][i], ann["visible"][i], scale)
        text = f"{ann['frame'][i]} {ann['camera'][i]}" if by_camera else \
            f"{ann['frame'][i]} {ann['side'][i][0].upper()}"
        tiles.append(_label(tile, text))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), _tile(tiles, cols), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return out


def main_sheet(args) -> int:
    path = contact_sheet(args.root, args.split, args.out, count=args.count, cols=args.cols,
                         scale=args.scale, by_camera=args.by_camera, rows=args.rows,
                         start=args.start)
    print(f"wrote {path}")
    return 0
