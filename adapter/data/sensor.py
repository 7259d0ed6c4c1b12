"""The camera sensor: resolution loss, blur, motion blur, gain, gamma, colour and noise, from
a float rendering to the stored uint8 crop."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Sensor:
    gain: float
    gamma: float
    noise: float        # read noise, std in [0, 1] units
    shot: float         # shot noise factor
    blur: float         # Gaussian sigma in full-image px
    motion: float       # motion-blur length in crop px (0 = none)
    motion_angle: float
    colour_jitter: np.ndarray  # (3,) white-balance multipliers


def sample_sensor(rng: np.random.Generator, domain: str) -> Sensor:
    if domain == "headset":
        return Sensor(gain=rng.uniform(0.75, 1.45), gamma=rng.uniform(0.8, 1.2),
                      noise=rng.uniform(0.004, 0.03), shot=rng.uniform(0.0, 0.03),
                      blur=rng.uniform(0.3, 1.1),
                      motion=rng.uniform(2.0, 7.0) if rng.uniform() < 0.25 else 0.0,
                      motion_angle=rng.uniform(0, 180), colour_jitter=np.ones(3))
    return Sensor(gain=rng.uniform(0.85, 1.2), gamma=rng.uniform(0.85, 1.15),
                  noise=rng.uniform(0.0, 0.012), shot=rng.uniform(0.0, 0.01),
                  blur=rng.uniform(0.2, 0.8),
                  motion=rng.uniform(2.0, 5.0) if rng.uniform() < 0.1 else 0.0,
                  motion_angle=rng.uniform(0, 180),
                  colour_jitter=np.clip(1 + rng.normal(0, 0.05, 3), 0.85, 1.15))


def apply_sensor(img: np.ndarray, sensor: Sensor, scale: float, rng: np.random.Generator,
                 gray: bool) -> np.ndarray:
    """Float image (S, S, 3) in [0, ~1] -> uint8 (S, S) gray or (S, S, 3) RGB.

    scale: crop px per full-image px. Below 1 (the crop upsamples the camera) the image is
    reduced to the camera's resolution and back, so crops never look sharper than the
    sensor that took them.
    """
    size = img.shape[0]
    if gray:
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
        img = img[..., None]
    if scale > 1.02:  # the crop magnifies the camera: lose the detail it never had
        low = max(8, int(round(size / scale)))
        img = cv2.resize(cv2.resize(img, (low, low), interpolation=cv2.INTER_AREA),
                         (size, size), interpolation=cv2.INTER_LINEAR)
        if img.ndim == 2:
            img = img[..., None]
    sigma = sensor.blur * max(scale, 1.0) * 0.8
    if sigma > 0.25:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
        if img.ndim == 2:
            img = img[..., None]
    if sensor.motion >= 1.5:
        k = int(np.ceil(sensor.motion)) | 1
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), sensor.motion_angle, 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        kernel /= max(kernel.sum(), 1e-6)
        img = cv2.filter2D(img, -1, kernel)
        if img.ndim == 2:
            img = img[..., None]
    img = np.clip(img * sensor.gain, 0, None)
    if not gray:
        img = img * sensor.colour_jitter.astype(np.float32)
    img = np.clip(img, 0, 1) ** sensor.gamma
    std = np.sqrt(sensor.noise ** 2 + sensor.shot ** 2 * img)
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32) * std
    out = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    return out[..., 0] if gray else out
