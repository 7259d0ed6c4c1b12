"""Layout-change alarm: does the camera pair still look like the one the active bundle was
adapted to? numpy only (the service imports it); its settings are service.config.AlarmConfig.

Two routes, both per request and both summarised by a robust running statistic over the last
K confident requests, compared with a reference window (the first K confident requests after
the bundle or layout was set, taken to be the layout the bundle belongs to):

- 3D (no camera parameters): the rotation between the two views' predicted joints, Kabsch
  per request. Today's teacher is 44-84° off per frame, so single requests say little; the
  statistic is the angle between the robust SO(3) mean of the recent window and that of the
  reference window (a turned camera moves the mean by about the turn; the per-camera bias
  stays). The angle between each request's rotation and the bundle's R is reported too.
- 2D (intrinsics known, 2D peaks in full-image px): the epipolar (Sampson) error of the 21
  joints' peaks under the bundle's R and the translation direction fitted once on the
  reference window (x2 = R @ x1 + t). The statistic is the median over the recent window of
  the per-request median error, against the same figure on the reference window.

The alarm fires when either statistic crosses its threshold on ``confirm`` consecutive
confident requests, and stays raised (with the time and request number it was first seen)
until `reset` (a new bundle activated or the layout registered again).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from handpose.clock import utc_now
from handpose.epipolar import epipolar_errors, translation_given_rotation
from handpose.geometry import kabsch, rotation_angle
from handpose.rotation import robust_mean_rotation
from service.config import AlarmConfig


def request_rotation(j1: np.ndarray, j2: np.ndarray, conf1: np.ndarray | None = None,
                     conf2: np.ndarray | None = None) -> np.ndarray:
    """Kabsch rotation (3, 3) with J2 ≈ J1 @ R.T (x2 = R @ x1) between one request's two views'
    wrist-aligned joints (21, 3) mm, weighted by the joints' joint confidence c1 * c2."""
    w = None if conf1 is None or conf2 is None else np.asarray(conf1) * np.asarray(conf2)
    return kabsch(j1, j2, w)


@dataclass(frozen=True)
class Observation:
    """What one request said: counted (confident enough), its rotation's angle to R (deg),
    its median epipolar error (px, None without intrinsics or before the reference exists)."""

    counted: bool
    disagreement_deg: float
    epipolar_px: float | None


class LayoutAlarm:
    """The running alarm for one active bundle. Not thread-safe: the caller serialises
    `observe` (the service calls it from its single batching worker)."""

    def __init__(self, rotation: np.ndarray, config: AlarmConfig | None = None,
                 intrinsics: tuple[np.ndarray, np.ndarray] | None = None):
        self.config = config or AlarmConfig()
        self.reset(rotation, intrinsics)

    def reset(self, rotation: np.ndarray, intrinsics: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Start over for bundle rotation R (3, 3), x2 = R @ x1, and optional intrinsics
        (K1, K2) (3, 3) each in full-image px."""
        k = self.config.window
        self.rotation = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        self.intrinsics = None if intrinsics is None else tuple(np.asarray(m, float).reshape(3, 3) for m in intrinsics)
        self.requests = 0
        self.counted = 0
        self._ref_rot: list[np.ndarray] = []
        self._ref_uv: list[tuple[np.ndarray, np.ndarray]] = []
        self._ref_mean: np.ndarray | None = None
        self._t: np.ndarray | None = None
        self._ref_epi: float | None = None
        self._ref_epi_list: list[float] = []
        self._recent_rot: deque[np.ndarray] = deque(maxlen=k)
        self._recent_epi: deque[float] = deque(maxlen=k)
        self._recent_dis: deque[float] = deque(maxlen=k)
        self._over = 0
        self.changed = False
        self.since: str | None = None
        self.since_request: int | None = None
        self.route: str | None = None
        self.shift_deg: float | None = None
        self.rotation_threshold_deg: float | None = None
        self.epipolar_recent_px: float | None = None
        self.reset_at = utc_now()

    def observe(self, j1: np.ndarray, j2: np.ndarray, conf1: np.ndarray, conf2: np.ndarray,
                uv1: np.ndarray | None = None, uv2: np.ndarray | None = None) -> Observation:
        """One request: joints j1, j2 (21, 3) mm wrist-aligned in each view's frame,
        confidences (21,), 2D peaks uv1, uv2 (21, 2) full-image px (for the 2D route)."""
        cfg = self.config
        self.requests += 1
        conf1, conf2 = np.asarray(conf1, float), np.asarray(conf2, float)
        rot = request_rotation(j1, j2, conf1, conf2)
        dis = float(rotation_angle(self.rotation, rot))
        confident = min(conf1.mean(), conf2.mean()) >= cfg.min_confidence
        if not confident:
            return Observation(False, dis, None)
        self.counted += 1
        two_d = self.intrinsics is not None and uv1 is not None and uv2 is not None
        joints = (conf1 > cfg.min_joint_confidence) & (conf2 > cfg.min_joint_confidence)
        if len(self._ref_rot) < cfg.window:  # still building the reference window
            self._ref_rot.append(rot)
            if two_d and joints.sum() >= 6:
                self._ref_uv.append((np.asarray(uv1, float)[joints], np.asarray(uv2, float)[joints]))
            if len(self._ref_rot) == cfg.window:
                self._close_reference()
            return Observation(True, dis, None)
        epi = None
        if two_d and self._t is not None and joints.sum() >= 6:
            k1, k2 = self.intrinsics
            epi = float(np.median(epipolar_errors(np.asarray(uv1, float)[joints], np.asarray(uv2, float)[joints],
                                                  k1, k2, self.rotation, self._t)))
            self._recent_epi.append(epi)
        self._recent_rot.append(rot)
        self._recent_dis.append(dis)
        self._update()
        return Observation(True, dis, epi)

    def _close_reference(self) -> None:
        self._ref_mean = robust_mean_rotation(np.stack(self._ref_rot))
        # Per-axis spread of single requests about the mean (an angle's RMS over 3 axes); the
        # difference of two K-request means has per-axis sd sigma * sqrt(2 / K), and its norm
        # (chi, 3 dof) passes 4.0 sd once in a thousand.
        ang = rotation_angle(self._ref_mean[None], np.stack(self._ref_rot))
        sigma = float(np.sqrt(np.mean(ang ** 2) / 3.0))
        self.rotation_threshold_deg = max(self.config.threshold_deg,
                                          self.config.noise_z * sigma * np.sqrt(2.0 / self.config.window))
        if self._ref_uv and self.intrinsics is not None:
            k1, k2 = self.intrinsics
            u1 = np.concatenate([u for u, _ in self._ref_uv])
            u2 = np.concatenate([u for _, u in self._ref_uv])
            self._t = translation_given_rotation(u1, u2, k1, k2, self.rotation)
            self._ref_epi_list = [float(np.median(epipolar_errors(a, b, k1, k2, self.rotation, self._t)))
                                  for a, b in self._ref_uv]
            self._ref_epi = float(np.median(self._ref_epi_list))

    def _update(self) -> None:
        cfg = self.config
        routes = []
        if len(self._recent_rot) == cfg.window:
            if self.shift_deg is None or self.counted % cfg.stride_3d == 0:
                recent = robust_mean_rotation(np.stack(self._recent_rot), tol=1e-6)
                self.shift_deg = float(rotation_angle(self._ref_mean, recent))
            if self.shift_deg > self.rotation_threshold_deg:
                routes.append("3d")
        if self._ref_epi is not None and len(self._recent_epi) == cfg.window:
            self.epipolar_recent_px = float(np.median(self._recent_epi))
            if self.epipolar_recent_px > cfg.epipolar_ratio * self._ref_epi + cfg.epipolar_margin_px:
                routes.append("2d")
        self._over = self._over + 1 if routes else 0
        if self._over >= cfg.confirm and not self.changed:
            self.changed, self.since, self.since_request = True, utc_now(), self.requests
            self.route = "+".join(sorted(routes))  # "2d", "3d" or "2d+3d"

    def status(self) -> dict[str, Any]:
        """JSON-ready: whether the layout looks changed, since when, and the figures."""
        cfg = self.config
        return {
            "changed": self.changed, "since": self.since, "since_request": self.since_request,
            "route": self.route, "requests": self.requests, "confident_requests": self.counted,
            "reference_ready": self._ref_mean is not None, "reset_at": self.reset_at,
            "rotation_shift_deg": self.shift_deg, "rotation_threshold_deg": self.rotation_threshold_deg,
            "median_disagreement_deg": float(np.median(self._recent_dis)) if self._recent_dis else None,
            "epipolar_px": self.epipolar_recent_px, "epipolar_reference_px": self._ref_epi,
            "epipolar_threshold_px": (None if self._ref_epi is None
                                      else cfg.epipolar_ratio * self._ref_epi + cfg.epipolar_margin_px),
            "intrinsics": self.intrinsics is not None, "window": cfg.window,
        }
