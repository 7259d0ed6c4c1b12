"""Measuring a model's hand-presence rule at export (handpose/presence.py): the crops, the
fit, the threshold, and the rates on crops the fit never saw.

Hand crops and background crops, each tagged with where it came from and its fold
('calibration': the fit and the threshold are chosen on it; 'held_out': the rates are
measured on it):
- the real capture of ../shared/data (real_pairs + multiview_real), where present: every
  `capture_every`-th frame of each camera (export's --presence-every, 4 by default, 1 for
  the shipped bundle), the hand cropped around the detector's box
  (adapter.data.real_pairs) and one background crop of that frame away from the hand (no
  overlap with the hand's box, side 0.6-1.4x the hand's). Folds by camera: cameras 0 and 2
  calibrate, 1 and 3 are held out (other viewpoints, other backgrounds);
- the STB pair the repository carries (assets/stb, a left hand, mirrored): the two hand
  crops and six background crops per image away from the hand; left image calibrates,
  right image is held out;
- synthetic: a headset set rendered now (every camera of `frames` frames, hand crops) and
  the generator's own backgrounds with its sensor model (adapter.data.backgrounds,
  adapter.data.sensor; headset gray and source colour), plus blank crops (a uniform image,
  what a tiny or empty upload becomes); alternate crops calibrate / are held out.
A clone without ../shared has the last two only; the manifest says which sources were used.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handpose.crop import crop_image, normalise_image
from handpose.presence import HandPresence, fit_presence, pick_threshold, presence_features, presence_rates

CALIBRATION, HELD_OUT = "calibration", "held_out"
REAL_SOURCES = ("capture", "stb")


@dataclass(frozen=True)
class PresenceCrops:
    """crops (N, 128, 128, 3) uint8 RGB as the network sees them before mirroring;
    mirrored (N,) bool (flipped before the net, as a left hand is); hand (N,) bool (a hand
    crop, else background); source (N,) str ('capture', 'stb', 'synthetic', 'blank');
    fold (N,) str ('calibration' / 'held_out')."""

    crops: np.ndarray
    mirrored: np.ndarray
    hand: np.ndarray
    source: np.ndarray
    fold: np.ndarray

    def __len__(self) -> int:
        return int(len(self.crops))

    @staticmethod
    def join(parts: list[PresenceCrops]) -> PresenceCrops:
        return PresenceCrops(*(np.concatenate([getattr(p, k) for p in parts])
                               for k in ("crops", "mirrored", "hand", "source", "fold")))


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=-1)
    if image.shape[-1] == 1:
        return np.repeat(image, 3, axis=-1)
    return image


def away_box(hand_box: np.ndarray, width: int, height: int, rng: np.random.Generator,
             scale: tuple[float, float] = (0.6, 1.4), tries: int = 200) -> np.ndarray | None:
    """A square box (4,) px inside a width x height image that does not overlap `hand_box`
    (x0, y0, x1, y1), side `scale` x the hand box's (at least 32 px); None when none fits."""
    side = float(max(hand_box[2] - hand_box[0], hand_box[3] - hand_box[1]))
    for _ in range(tries):
        s = float(np.clip(side * rng.uniform(*scale), 32.0, min(width, height)))
        x0, y0 = rng.uniform(0, width - s), rng.uniform(0, height - s)
        b = np.array([x0, y0, x0 + s, y0 + s])
        if b[2] <= hand_box[0] or b[0] >= hand_box[2] or b[3] <= hand_box[1] or b[1] >= hand_box[3]:
            return b
    return None


def _pack(crops: list, mirrored: list, hand: list, source: str, fold: list) -> PresenceCrops:
    return PresenceCrops(np.stack([_rgb(c) for c in crops]).astype(np.uint8), np.asarray(mirrored, bool),
                         np.asarray(hand, bool), np.full(len(crops), source), np.asarray(fold))


def capture_crops(rng: np.random.Generator, every: int = 2) -> PresenceCrops | None:
    """The real capture's hand and background crops (see the module docstring), None where
    ../shared's capture is not on this machine."""
    from adapter.data.datasets import DataError
    from adapter.data.loading import read_image
    from adapter.data.real_pairs import (
        available_frames,
        capture_npz,
        detector_boxes,
        image_path,
        images_dir,
        load_capture,
    )

    if not capture_npz().is_file() or not images_dir().is_dir():
        return None
    try:
        cap = load_capture()
    except DataError:
        return None
    crops, hand, fold = [], [], []
    for c in range(len(cap.cams)):
        boxes = detector_boxes(cap, c)
        f_c = CALIBRATION if c % 2 == 0 else HELD_OUT
        for f in available_frames(cap, images_dir(), c)[::every]:
            img = read_image(image_path(images_dir(), cap.cams[c], int(f)), gray_ok=False)
            crops.append(crop_image(img, boxes[f])[0])
            hand.append(True)
            fold.append(f_c)
            b = away_box(boxes[f], img.shape[1], img.shape[0], rng)
            if b is not None:
                crops.append(crop_image(img, b)[0])
                hand.append(False)
                fold.append(f_c)
    if not crops:
        return None
    return _pack(crops, [False] * len(crops), hand, "capture", fold)


def stb_crops(rng: np.random.Generator, per_image: int = 6) -> PresenceCrops:
    """The repository's STB pair: its two hand crops (a left hand: mirrored) and
    `per_image` background crops of each image away from the hand."""
    import cv2

    from adapter.demo import STB_IMAGES, stb_frame0
    from adapter.paths import STB_DIR

    boxes, _ = stb_frame0(STB_DIR)
    crops, hand, fold = [], [], []
    for name, box, f in zip(STB_IMAGES, boxes, (CALIBRATION, HELD_OUT)):
        img = cv2.cvtColor(cv2.imread(str(STB_DIR / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        crops.append(crop_image(img, box)[0])
        hand.append(True)
        fold.append(f)
        for _ in range(per_image):
            b = away_box(box, img.shape[1], img.shape[0], rng, scale=(0.3, 0.9))
            if b is not None:
                crops.append(crop_image(img, b)[0])
                hand.append(False)
                fold.append(f)
    return _pack(crops, [True] * len(crops), hand, "stb", fold)


def synthetic_crops(rng: np.random.Generator, frames: int = 4, backgrounds: int = 48, seed: int = 11
                    ) -> tuple[PresenceCrops, PresenceCrops]:
    """(hand and background crops of the generator, blank crops): every camera of `frames`
    headset1 frames rendered now; `backgrounds` of the generator's backgrounds through its
    sensor model, half headset (gray), half source (colour); 8 uniform crops."""
    from adapter.data.backgrounds import background
    from adapter.data.loading import read_image
    from adapter.data.sensor import apply_sensor, sample_sensor
    from adapter.export.crops import generated_headset

    crops, hand = [], []
    with tempfile.TemporaryDirectory(prefix="s2dhand-presence-") as tmp:
        root = generated_headset(Path(tmp) / "h", frames, seed=seed)
        for path in sorted((root / "test" / "images").glob("*.png")):
            crops.append(read_image(path, gray_ok=False))
            hand.append(True)
    for i in range(backgrounds):
        domain = "headset" if i % 2 == 0 else "source"
        gray = domain == "headset"
        img = background(rng, crops[0].shape[0], domain, gray=gray)
        crops.append(apply_sensor(img, sample_sensor(rng, domain), scale=1.0, rng=rng, gray=gray))
        hand.append(False)
    fold = [CALIBRATION if i % 2 == 0 else HELD_OUT for i in range(len(crops))]
    synth = _pack(crops, [i % 4 >= 2 for i in range(len(crops))], hand, "synthetic", fold)
    levels = (0, 20, 60, 100, 128, 170, 220, 255)
    blank = _pack([np.full((128, 128, 3), v, np.uint8) for v in levels], [False] * len(levels), [False] * len(levels),
                  "blank", [CALIBRATION if i % 2 == 0 else HELD_OUT for i in range(len(levels))])
    return synth, blank


def default_presence_crops(seed: int = 0, synthetic_frames: int = 4, capture_every: int = 4) -> PresenceCrops:
    """Every source this machine has: the real capture (where ../shared is; every
    `capture_every`-th frame), the STB pair, synthetic renders and their backgrounds, blank crops."""
    rng = np.random.default_rng(seed)
    parts = [p for p in (capture_crops(rng, capture_every),) if p is not None]
    parts.append(stb_crops(rng))
    parts.extend(synthetic_crops(rng, synthetic_frames))
    return PresenceCrops.join(parts)


def graph_outputs(session, crops: PresenceCrops, batch: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Per-view outputs of a bundle graph (an ORT session) on every crop: (confidence (N, 21),
    joints (N, 21, 3) bone units). Crops are fed two per pair (view1 and view2 are separate
    per-view passes), grouped by `mirrored` since a pair shares it."""
    conf = np.zeros((len(crops), 21), np.float64)
    joints = np.zeros((len(crops), 21, 3), np.float64)
    for m in (False, True):
        idx = np.flatnonzero(crops.mirrored == m)
        if len(idx) == 0:
            continue
        x = normalise_image(crops.crops[idx][:, :, ::-1] if m else crops.crops[idx]).astype(np.float32)
        half = (len(idx) + 1) // 2
        v1, v2 = x[:half], x[half:]
        if len(v2) < len(v1):
            v2 = np.concatenate([v2, x[:1]])
        for s in range(0, half, batch):
            a, b = v1[s:s + batch], v2[s:s + batch]
            out = dict(zip(("confidence1", "joints1", "confidence2", "joints2"),
                           session.run(["confidence1", "joints1", "confidence2", "joints2"],
                                       {"view1": a, "view2": b, "mirrored": np.full(len(a), float(m), np.float32)})))
            i1 = idx[s:s + len(a)]
            conf[i1], joints[i1] = out["confidence1"], out["joints1"]
            i2 = idx[half + s:half + s + len(b)]
            n2 = len(i2)
            conf[i2], joints[i2] = out["confidence2"][:n2], out["joints2"][:n2]
    return conf, joints


def _rates(q: np.ndarray, crops: PresenceCrops, mask: np.ndarray, threshold: float) -> dict[str, Any]:
    hand, bg = mask & crops.hand, mask & ~crops.hand
    out: dict[str, Any] = presence_rates(q[hand], q[bg], threshold)
    for src in np.unique(crops.source[mask]):
        s = crops.source == src
        out[f"{src}"] = presence_rates(q[hand & s], q[bg & s], threshold)
    real = np.isin(crops.source, REAL_SOURCES)
    out["real"] = presence_rates(q[hand & real], q[bg & real], threshold)
    return out


def measure_presence(session, crops: PresenceCrops) -> HandPresence:
    """Fit the statistic's weights and pick its threshold on the calibration fold, then the
    rates on both folds (held_out: crops the fit never saw). Returns the rule with its
    figures (what the manifest's `hand_presence` records)."""
    conf, joints = graph_outputs(session, crops)
    feats = presence_features(conf, joints)
    cal = crops.fold == CALIBRATION
    weights, bias = fit_presence(feats[cal & crops.hand], feats[cal & ~crops.hand])
    rule = HandPresence(weights, bias, 0.0)
    q = rule.quality(conf, joints)
    threshold = pick_threshold(q[cal & crops.hand], q[cal & ~crops.hand])
    sources = sorted({str(s) for s in crops.source})
    figures = {"sources": sources,
               "folds": "calibration: the weights and the threshold are chosen on it; held_out: crops the fit "
                        "never saw (the capture's cameras 1 and 3, STB's right image, alternate synthetic crops)",
               "calibration": _rates(q, crops, cal, threshold),
               "held_out": _rates(q, crops, ~cal, threshold)}
    return HandPresence(weights, bias, threshold, "manifest", figures)

