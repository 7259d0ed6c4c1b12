"""Headset camera rigs stored as JSON files (rigs/*.json), loaded and validated here.

Schema (units: mm, degrees, pixels; every field required unless marked optional):

    {
      "name": "headset1",                      # str
      "description": "...",                    # optional str
      "cameras": [                             # 2 or more, unique names
        {
          "name": "top_left",                  # str, [A-Za-z0-9_-]+
          "image_size": [640, 480],            # width, height in px
          "fx": 270.0, "fy": 270.0,            # focal lengths in px (pinhole)
          "cx": 319.5, "cy": 239.5,            # principal point, pixel-centre convention
          "position_mm": [-70.0, -25.0, 5.0],  # camera centre in headset coordinates
          "yaw_pitch_roll_deg": [-30, 20, 5]   # orientation, or "rotation": 3x3 (below)
        }, ...
      ]
    }

Headset coordinates: origin between the eyes, x right, y down, z forward (the same axes
as a camera looking straight ahead). A camera's orientation is R_hc, whose COLUMNS are the
camera's x, y, z axes in headset coordinates: either given directly as "rotation" (3x3,
orthonormal, det +1) or as yaw/pitch/roll with R_hc = Ry(yaw) @ Rx(pitch) @ Rz(roll):
yaw > 0 turns the optical axis to the right (+x), pitch > 0 tilts it up (-y), roll turns
the image about the optical axis (x toward y). The extrinsic maps headset -> camera:
x_cam = R_ch @ (x_h - position) with R_ch = R_hc^T, i.e. [R_ch | -R_ch @ position].
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapter.errors import RigError
from handpose.geometry import axis_angle_to_matrix


@dataclass(frozen=True)
class Camera:
    name: str
    width: int
    height: int
    K: np.ndarray          # (3, 3) intrinsics, px
    R: np.ndarray          # (3, 3) headset -> camera rotation (x_cam = R x_h + t)
    t: np.ndarray          # (3,) mm

    @property
    def extrinsic(self) -> np.ndarray:
        """(3, 4) [R | t], headset -> camera."""
        return np.concatenate([self.R, self.t[:, None]], 1)

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def fov_deg(self) -> tuple[float, float]:
        fx, fy = self.K[0, 0], self.K[1, 1]
        return (float(np.degrees(2 * np.arctan(self.width / (2 * fx)))),
                float(np.degrees(2 * np.arctan(self.height / (2 * fy)))))


@dataclass(frozen=True)
class Rig:
    name: str
    cameras: tuple[Camera, ...]
    spec: dict  # the JSON as loaded, for copying into meta.json

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"rig {self.name!r} has no camera {name!r} (has {self.names})")

    def relative_rotation(self, cam1: str, cam2: str) -> np.ndarray:
        """R (3, 3) mapping camera-1 coordinates to camera-2 (x2 = R @ x1 + t): R2 R1^T."""
        return relative_rotation(self.camera(cam1).R, self.camera(cam2).R)


def relative_rotation(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Headset->camera rotations of two cameras -> R with x_cam2 = R @ x_cam1 (+ t)."""
    return np.asarray(r2) @ np.asarray(r1).T


def ypr_to_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_hc (columns = camera axes in headset coordinates), see the module docstring."""
    ry = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), yaw)
    rx = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), pitch)
    rz = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), roll)
    return ry @ rx @ rz


_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _number_list(value, n: int, what: str, where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) else None
    if arr is None or arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: {what} must be a list of {n} finite numbers, got {value!r}")
    return arr


def parse_rig(spec: dict, source: str = "<rig>") -> Rig:
    """Validate a rig dict (the JSON schema above) and build a Rig. Errors name `source`."""
    if not isinstance(spec, dict):
        raise RigError(f"{source}: a rig is a JSON object")
    name = spec.get("name")
    if not isinstance(name, str) or not name:
        raise RigError(f"{source}: 'name' must be a non-empty string")
    cams = spec.get("cameras")
    if not isinstance(cams, list) or len(cams) < 2:
        raise RigError(f"{source}: 'cameras' must be a list of at least 2 cameras")
    cameras = []
    for i, c in enumerate(cams):
        where = f"{source}: cameras[{i}]"
        if not isinstance(c, dict):
            raise RigError(f"{where} must be an object")
        cname = c.get("name")
        if not isinstance(cname, str) or not _NAME.match(cname):
            raise RigError(f"{where}: 'name' must match [A-Za-z0-9_-]+, got {cname!r}")
        where = f"{source}: camera {cname!r}"
        size = _number_list(c.get("image_size"), 2, "image_size [width, height]", where)
        if np.any(size < 16) or np.any(size != np.round(size)):
            raise RigError(f"{where}: image_size must be whole numbers >= 16")
        vals = {}
        for key in ("fx", "fy", "cx", "cy"):
            v = c.get(key)
            if not isinstance(v, (int, float)) or not np.isfinite(v):
                raise RigError(f"{where}: {key!r} must be a number")
            vals[key] = float(v)
        if vals["fx"] <= 0 or vals["fy"] <= 0:
            raise RigError(f"{where}: fx, fy must be positive")
        if not (0 <= vals["cx"] < size[0] and 0 <= vals["cy"] < size[1]):
            raise RigError(f"{where}: the principal point must lie inside the image")
        pos = _number_list(c.get("position_mm"), 3, "position_mm", where)
        if ("rotation" in c) == ("yaw_pitch_roll_deg" in c):
            raise RigError(f"{where}: give exactly one of 'rotation' and 'yaw_pitch_roll_deg'")
        if "rotation" in c:
            r_hc = np.asarray(c["rotation"], dtype=np.float64)
            if r_hc.shape != (3, 3) or not np.all(np.isfinite(r_hc)):
                raise RigError(f"{where}: 'rotation' must be a 3x3 list of numbers")
            if (np.abs(r_hc.T @ r_hc - np.eye(3)).max() > 1e-4
                    or np.linalg.det(r_hc) < 0):
                raise RigError(f"{where}: 'rotation' must be orthonormal with det +1")
        else:
            ypr = _number_list(c["yaw_pitch_roll_deg"], 3, "yaw_pitch_roll_deg", where)
            r_hc = ypr_to_matrix(*ypr)
        K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]],
                      [0.0, 0.0, 1.0]])
        R = r_hc.T
        cameras.append(Camera(name=cname, width=int(size[0]), height=int(size[1]), K=K,
                              R=R, t=-R @ pos))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RigError(f"{source}: camera names must be unique, got {names}")
    return Rig(name=name, cameras=tuple(cameras), spec=spec)


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig JSON file; RigError (naming the file) when it is wrong."""
    path = Path(path)
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise RigError(f"rig file not found: {path}") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RigError(f"{path}: not a readable JSON file ({exc})") from exc
    return parse_rig(spec, str(path))


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) mm -> pixels (..., 2) with pinhole intrinsics K."""
    p = np.asarray(points, dtype=np.float64)
    z = p[..., 2:3]
    return (p[..., :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
