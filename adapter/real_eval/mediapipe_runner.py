"""MediaPipe Hands on hand crops: run BY the side environment (.venv-mediapipe, made by
scripts/mediapipe-env: mediapipe==0.10.21, numpy, opencv-python-headless), never imported by
the project's torch side (it imports numpy, cv2 and mediapipe only; adapter.real_eval.
mediapipe_side calls it in a subprocess).

    .venv-mediapipe/bin/python adapter/real_eval/mediapipe_runner.py CROPS.npz OUT.npz

CROPS.npz: `crops` (N, S, S, 3) uint8 RGB (S = 128: the crops every method gets).
OUT.npz: `world` (N, 21, 3) mm (MediaPipe's world landmarks, metres x 1000, its own origin
near the hand's centre, camera axes), `uv` (N, 21, 2) crop px (pixel centres at integers,
the crop spanning -0.5 .. S - 0.5), `handedness` (N,) str 'Left' / 'Right' / '' (MediaPipe's
label, which assumes a mirrored selfie image: on an unmirrored camera 'Left' is a right
hand), `handedness_score` (N,), `found` (N,) bool, `attempt` (N,) int8 (which view of the crop
found it, ATTEMPTS; -1 none), `version` (the mediapipe version). NaN where not found.

The crops are small for MediaPipe's palm detector (it looks for a palm in a 192 x 192 input
and a hand filling the whole frame is hard for it): each crop is tried first upscaled to 256
(cubic), then, where no hand was found, the same upscaled crop centred on a grey canvas of
2x, then 3x its side (the crop's pixels and nothing else: no context from outside the crop,
as every method gets the same crop). On the capture's 372 crops: 218 found upscaled, 69 more
on the 2x canvas, 68 more on the 3x one, 17 not found. Static image mode, at most one hand,
model complexity 1, detection confidence 0.5.
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

UPSCALE = 256  # side of the upscaled crop
CANVAS = (1, 2, 3)  # each attempt's canvas side in upscaled crops
ATTEMPTS = tuple("upscaled to 256" + (f", centred on a {k * UPSCALE} grey canvas" if k > 1 else "") for k in CANVAS)


def attempt_image(crop: np.ndarray, attempt: int) -> tuple[np.ndarray, float, float]:
    """The image MediaPipe sees for one crop (S, S, 3) uint8 RGB and attempt: (image, scale,
    offset) with image edge coordinate e = (crop edge coordinate + offset) * scale."""
    s = crop.shape[0]
    up = cv2.resize(crop, (UPSCALE, UPSCALE), interpolation=cv2.INTER_CUBIC)
    scale = UPSCALE / s
    if CANVAS[attempt] == 1:
        return up, scale, 0.0
    canvas = np.full((CANVAS[attempt] * UPSCALE, CANVAS[attempt] * UPSCALE, 3), 128, np.uint8)
    o = (CANVAS[attempt] - 1) * UPSCALE // 2
    canvas[o:o + UPSCALE, o:o + UPSCALE] = up
    return canvas, scale, o / scale


def run(crops: np.ndarray) -> dict[str, np.ndarray]:
    """MediaPipe Hands on crops (N, S, S, 3) uint8 RGB -> the arrays of OUT.npz (module doc)."""
    import mediapipe as mp

    n, s = len(crops), crops.shape[1]
    out = {"world": np.full((n, 21, 3), np.nan), "uv": np.full((n, 21, 2), np.nan),
           "handedness": np.full(n, "", dtype="<U5"), "handedness_score": np.full(n, np.nan),
           "found": np.zeros(n, bool), "attempt": np.full(n, -1, np.int8)}
    with mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=1, model_complexity=1,
                                  min_detection_confidence=0.5) as hands:
        for i, crop in enumerate(crops):
            for k in range(len(ATTEMPTS)):
                img, scale, offset = attempt_image(np.ascontiguousarray(crop), k)
                res = hands.process(img)
                if not res.multi_hand_landmarks or not res.multi_hand_world_landmarks:
                    continue
                h, w = img.shape[:2]
                lm = np.array([(p.x * w, p.y * h) for p in res.multi_hand_landmarks[0].landmark])
                out["uv"][i] = lm / scale - offset - 0.5
                world = res.multi_hand_world_landmarks[0].landmark
                out["world"][i] = np.array([(p.x, p.y, p.z) for p in world]) * 1000.0  # m -> mm
                cls = res.multi_handedness[0].classification[0]
                out["handedness"][i], out["handedness_score"][i] = cls.label, cls.score
                out["found"][i], out["attempt"][i] = True, k
                break
    out["version"] = np.array(mp.__version__)
    out["size"] = np.array(s)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    with np.load(argv[0], allow_pickle=False) as z:
        crops = np.asarray(z["crops"])
    if crops.ndim != 4 or crops.shape[3] != 3 or crops.shape[1] != crops.shape[2] or crops.dtype != np.uint8:
        print(f"crops must be (N, S, S, 3) uint8 RGB, got {crops.shape} {crops.dtype}", file=sys.stderr)
        return 2
    np.savez(argv[1], **run(crops))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
