"""Synthetic camera pairs with realistic hand predictions, to measure the estimators of
handpose.rotation (and the coverage of their predicted error) where no real pair exists yet:
research code for bench.bench_rotation_sweep and tests/handpose/test_rotation_quality.py, not the product's.

A procedural 21-joint hand (palm, five articulated fingers) moves smoothly (sums of
sinusoids in position, orientation and finger flexion) in front of two cameras; view 2 may
capture with a delay. The "predictions" carry the errors measured on real MediaPipe output
(../shared/data/multiview_real): about 7 px in 2D against the truth, made of a pose error
both views share (a misjudged finger; no epipolar error), a per-view, per-joint bias fixed in
the hand's frame (each camera sees a slightly different hand), a slowly drifting per-frame
shift of the whole hand and white noise per joint; the view-inconsistent part is sized so
that the Sampson errors match the real capture's (measured: median_sampson_all_px in
bench/results/rotation_real.json, python -m bench.bench_rotation)), and 3D hands
tilted by a fixed per-view rotation of 15-35 degrees (mostly about the camera's y axis),
with per-frame jitter; some frames are outliers (2D thrown off, 3D in a random orientation)
and some are wrong-hand detections in one view (the other hand, 15-25 cm away). Each camera
has a small radial distortion that the estimator is not told about (the real capture's
source gives none either). Confidences
are informative but fallible: bad frames score lower on average, not always.

All numpy; every draw from the caller's Generator, so a seed gives the same pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handpose.geometry import axis_angle_to_matrix
from handpose.rotation.so3 import so3_exp


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: K (3, 3) px; R (3, 3), t (3,) world -> camera, x_cam = R @ x_w + t (mm)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int = 640
    height: int = 480


@dataclass(frozen=True)
class Noise:
    """The prediction errors (see the module docstring); px, degrees, mm, fractions of frames."""
    white_px: float = 2.5          # per joint, per coordinate
    bias_mm: float = 3.0           # fixed per view and joint, in the hand's frame, per axis
    drift_px: float = 2.0          # per frame shift of the whole hand, slowly varying
    shared_mm: float = 4.0         # per frame and joint, the same 3D error seen by both views
    tilt_deg: tuple[float, float] = (15.0, 35.0)  # fixed per-view 3D tilt
    jitter_deg: float = 4.0        # per frame 3D rotation noise
    joint_mm: float = 6.0          # per joint 3D noise
    outlier_frac: float = 0.08     # frames thrown off in one view
    wrong_hand_frac: float = 0.05  # frames where one view detects the other hand
    max_delay_frames: float = 0.5  # |capture delay of view 2|, uniform
    max_k1: float = 0.08           # |radial distortion k1| per camera, uniform, not given to the estimator


@dataclass(frozen=True)
class SyntheticPair:
    """One pair's inputs to `estimate_rotation` and the truth. j*: (N, 21, 3) predicted 3D, mm,
    camera axes; uv*: (N, 21, 2) predicted full-image pixels; conf*: (N, 21); K*: (3, 3);
    frame_times: (N,) frame numbers; R_true: x2 = R_true @ x1; delay: view 2's capture delay
    in frames; kind: 'generator' or a rig name."""
    j1: np.ndarray
    j2: np.ndarray
    uv1: np.ndarray
    uv2: np.ndarray
    conf1: np.ndarray
    conf2: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    frame_times: np.ndarray
    R_true: np.ndarray
    angle_deg: float
    delay: float
    kind: str

    def inputs(self) -> dict:
        """Keyword arguments of `estimate_rotation` (frame_times included)."""
        return dict(j1=self.j1, j2=self.j2, conf1=self.conf1, conf2=self.conf2, uv1=self.uv1,
                    uv2=self.uv2, K1=self.K1, K2=self.K2, frame_times=self.frame_times)


# --------------------------------------------------------------------------- the hand

# Hand frame: x across the palm (thumb side +), y from the wrist toward the fingers, z out of
# the back of the hand. MCP positions (mm) and bone lengths (proximal, middle, distal) of an
# adult hand; the thumb's base sits low on the palm and points outward.
_BASES = np.array([[22.0, 22.0, -8.0], [24.0, 88.0, 0.0], [4.0, 92.0, 0.0],
                   [-15.0, 86.0, 0.0], [-32.0, 76.0, 0.0]])
_BONES = np.array([[38.0, 32.0, 28.0], [42.0, 25.0, 20.0], [46.0, 28.0, 21.0],
                   [43.0, 27.0, 21.0], [34.0, 20.0, 18.0]])
_DIRS = np.array([[0.8, 0.6, -0.1], [0.05, 1.0, 0.0], [0.0, 1.0, 0.0], [-0.08, 1.0, 0.0],
                  [-0.18, 1.0, 0.0]])


def hand_joints(flexion_deg: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Joints (T, 21, 3) mm in the hand frame from flexion angles (T, 5, 3) degrees per finger
    and joint (0 = straight; positive bends toward the palm, -z)."""
    flex = np.radians(np.asarray(flexion_deg, dtype=np.float64))
    t = flex.shape[0]
    out = np.zeros((t, 21, 3))
    for f in range(5):
        d0 = _DIRS[f] / np.linalg.norm(_DIRS[f])
        side = np.cross(d0, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        pos = np.broadcast_to(_BASES[f], (t, 3)).copy()
        out[:, 1 + 4 * f] = pos
        ang = np.zeros(t)
        for k in range(3):
            ang = ang + flex[:, f, k]
            # Bending about `side` turns the bone from d0 toward -z.
            d = np.cos(ang)[:, None] * d0 - np.sin(ang)[:, None] * np.cross(side, d0)
            pos = pos + _BONES[f, k] * d
            out[:, 2 + 4 * f + k] = pos
    return out * scale


def _smooth(rng: np.random.Generator, times: np.ndarray, dims: int, amp: float,
            periods: tuple[float, float] = (40.0, 160.0)) -> np.ndarray:
    """(T, dims) sum of three sinusoids per dimension, amplitude ~amp, periods in frames."""
    out = np.zeros((len(times), dims))
    for _ in range(3):
        w = 2 * np.pi / rng.uniform(*periods, size=dims)
        phase = rng.uniform(0, 2 * np.pi, dims)
        out += rng.normal(scale=amp / np.sqrt(3), size=dims) * np.sin(np.outer(times, w) + phase)
    return out


def _motion(rng: np.random.Generator, centre: np.ndarray, facing: np.ndarray):
    """A function time (T,) -> (world joints (T, 21, 3) mm, hand orientation (T, 3, 3)) of
    one moving hand."""
    r_base = _look(facing, rng.uniform(0, 360)) @ axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, 50))
    seeds = rng.integers(0, 2 ** 31, 3)
    flex_mean = rng.uniform(5, 45, size=(5, 3))
    scale = rng.uniform(0.9, 1.1)

    def at(times: np.ndarray) -> np.ndarray:
        times = np.asarray(times, dtype=np.float64)
        pos = centre + _smooth(np.random.default_rng(seeds[0]), times, 3, 50.0)
        rot = so3_exp(_smooth(np.random.default_rng(seeds[1]), times, 3, 0.35))
        flex = np.clip(flex_mean + _smooth(np.random.default_rng(seeds[2]), times, 15, 20.0).reshape(-1, 5, 3),
                       -5, 90)
        local = hand_joints(flex, scale) - np.array([0.0, 45.0, 0.0])  # about the palm centre
        orient = r_base @ rot
        return np.einsum("tij,tkj->tki", orient, local) + pos[:, None, :], orient
    return at


def _look(direction: np.ndarray, roll_deg: float) -> np.ndarray:
    """Rotation (3, 3) whose z column is `direction` (unit) and with the given roll."""
    z = direction / np.linalg.norm(direction)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    m = np.stack([x, np.cross(z, x), z], 1)
    return m @ axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), roll_deg)


# --------------------------------------------------------------------------- cameras

def generator_cameras(rng: np.random.Generator, angle_deg: float) -> tuple[Camera, Camera, np.ndarray]:
    """Two third-person cameras like the generator's source cameras (640x480, horizontal
    field of view 40-90 deg, the hand filling a good part of the image), both aimed near
    the world origin, their relative rotation exactly angle_deg about an axis mostly
    across the optical axis (a rotation about the optical axis alone would leave no
    baseline). Returns (camera 1, camera 2, the hand's centre (3,) mm)."""
    cams = []
    r1 = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, 180))
    axis_c1 = np.r_[rng.normal(size=2), 0.3 * rng.normal()]
    r_rel = axis_angle_to_matrix(axis_c1, angle_deg)
    for r in (r1, r_rel @ r1):
        hfov = np.radians(rng.uniform(40, 90))
        f = 320.0 / np.tan(hfov / 2)
        k = np.array([[f, 0, 319.5 + rng.normal(scale=3)], [0, f, 239.5 + rng.normal(scale=3)], [0, 0, 1]])
        dist = np.clip(rng.uniform(1.3, 2.0) * 170.0 / np.tan(hfov / 2), 250.0, 1500.0)
        aim = rng.normal(scale=20.0, size=3)
        centre = aim - dist * r[2]  # r's rows are the camera axes in world: row 2 = optical axis
        cams.append(Camera(k, r, -r @ centre))
    return cams[0], cams[1], np.zeros(3)


def headset_camera(k: np.ndarray, r_world_to_cam: np.ndarray, t: np.ndarray, width: int = 640,
                   height: int = 480) -> Camera:
    """A rig camera (e.g. adapter.data.rig.Camera's K, R, t) as a synthetic Camera."""
    return Camera(np.asarray(k, float), np.asarray(r_world_to_cam, float), np.asarray(t, float), width, height)


def _rotation_angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


# --------------------------------------------------------------------------- the pair

def synthetic_pair(rng: np.random.Generator, cam1: Camera, cam2: Camera, hand_centre: np.ndarray,
                   n_frames: int, noise: Noise = Noise(), kind: str = "generator",
                   max_tries: int = 20) -> SyntheticPair:
    """n_frames co-visible frames (all 21 joints inside both images, 5 cm or more in front)
    of a hand moving about hand_centre (3,) mm world, and their predictions.

    Raises ValueError when no motion keeps the hand in both views often enough."""
    r_true = cam2.R @ cam1.R.T
    c1, c2 = -cam1.R.T @ cam1.t, -cam2.R.T @ cam2.t
    facing = 0.5 * (c1 + c2) - hand_centre  # the back of the hand roughly toward the cameras
    for _ in range(max_tries):
        at = _motion(rng, hand_centre, facing if np.linalg.norm(facing) > 1 else np.array([0, 0, -1.0]))
        delay = rng.uniform(-noise.max_delay_frames, noise.max_delay_frames)
        times = np.arange(10 * n_frames + 60, dtype=np.float64)
        (w1, o1), (w2, o2) = at(times), at(times + delay)
        shared = rng.normal(scale=noise.shared_mm, size=w1.shape)
        w1, w2 = w1 + shared, w2 + shared
        x1, x2 = w1 @ cam1.R.T + cam1.t, w2 @ cam2.R.T + cam2.t
        uv1, ok1 = _view(x1, cam1)
        uv2, ok2 = _view(x2, cam2)
        vis = np.nonzero(ok1 & ok2)[0]
        if len(vis) >= n_frames:
            break
    else:
        raise ValueError(f"no hand motion stays in both views for {n_frames} frames")
    # The first n_frames co-visible frames; a camera pair meets the hand in stretches.
    sel = vis[:n_frames]
    x1, x2, o1, o2 = x1[sel], x2[sel], o1[sel], o2[sel]
    n = len(sel)
    k1s = rng.uniform(-noise.max_k1, noise.max_k1, 2)
    p1 = _distort(_predict_2d(rng, x1, cam1.R @ o1, cam1, noise), cam1.K, k1s[0])
    p2 = _distort(_predict_2d(rng, x2, cam2.R @ o2, cam2, noise), cam2.K, k1s[1])
    q1, q2 = _predict_3d(rng, x1, noise), _predict_3d(rng, x2, noise)
    conf1, conf2 = rng.uniform(0.7, 1.0, n), rng.uniform(0.7, 1.0, n)
    # Outlier frames: one view's detection thrown off (2D shifted and scrambled, 3D anywhere).
    bad = np.nonzero(rng.random(n) < noise.outlier_frac)[0]
    for i in bad:
        p, q, conf = (p1, q1, conf1) if rng.random() < 0.5 else (p2, q2, conf2)
        centre_i = p[i].mean(0)
        p[i] = centre_i + rng.normal(scale=40.0, size=2) + rng.permutation(p[i] - centre_i) * rng.uniform(0.5, 1.5)
        q[i] = (q[i] - q[i, :1]) @ axis_angle_to_matrix(rng.normal(size=3), rng.uniform(30, 180)).T
        conf[i] = rng.uniform(0.3, 0.9)
    # Wrong hand: one view reports the other hand (mirrored, 15-25 cm to the side), coherent
    # in itself, so its joints look like ordinary correspondences to RANSAC.
    wrong = np.nonzero(rng.random(n) < noise.wrong_hand_frac)[0]
    if len(wrong):
        offset = rng.normal(size=3)
        offset *= rng.uniform(150, 250) / np.linalg.norm(offset)
        w_other, o_other = at(times[sel][wrong])
        other = w_other * np.array([-1.0, 1.0, 1.0]) + offset + 2 * np.array([hand_centre[0], 0, 0])
        for j, i in enumerate(wrong):
            view2 = rng.random() < 0.5
            cam, p, q, conf = (cam2, p2, q2, conf2) if view2 else (cam1, p1, q1, conf1)
            xo = other[j] @ cam.R.T + cam.t
            p[i] = _distort(_predict_2d(rng, xo[None], cam.R @ o_other[j:j + 1], cam, noise),
                            cam.K, k1s[1 if view2 else 0])[0]
            q[i] = _predict_3d(rng, xo[None], noise)[0]
            conf[i] = rng.uniform(0.4, 0.95)
    jc1 = np.clip(conf1[:, None] + rng.normal(scale=0.05, size=(n, 21)), 0.05, 1.0)
    jc2 = np.clip(conf2[:, None] + rng.normal(scale=0.05, size=(n, 21)), 0.05, 1.0)
    return SyntheticPair(q1, q2, p1, p2, jc1, jc2, cam1.K, cam2.K, times[sel], r_true,
                         _rotation_angle_deg(r_true), float(delay), kind)


def _distort(uv: np.ndarray, k: np.ndarray, k1: float) -> np.ndarray:
    """Pixels (..., 2) through a radial distortion x_d = x (1 + k1 r^2) in normalised coordinates."""
    c, f = k[:2, 2], np.array([k[0, 0], k[1, 1]])
    xn = (uv - c) / f
    return c + f * xn * (1.0 + k1 * (xn ** 2).sum(-1, keepdims=True))


def _view(x: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame joints (T, 21, 3) -> pixels (T, 21, 2), and whether the whole hand is in view (T,)."""
    z = x[..., 2:]
    p = x @ cam.K.T
    uv = p[..., :2] / np.where(np.abs(p[..., 2:]) > 1e-9, p[..., 2:], 1e-9)
    inside = (z[..., 0] > 50.0) & (uv[..., 0] >= 0) & (uv[..., 0] < cam.width) \
        & (uv[..., 1] >= 0) & (uv[..., 1] < cam.height)
    return uv, inside.all(-1)


def _predict_2d(rng: np.random.Generator, x: np.ndarray, orient: np.ndarray, cam: Camera,
                noise: Noise) -> np.ndarray:
    """Predicted pixels (T, 21, 2) of camera-frame joints x (T, 21, 3) mm; orient (T, 3, 3):
    the hand's axes in camera coordinates, which carry this view's joint bias."""
    n = len(x)
    bias = rng.normal(scale=noise.bias_mm, size=(21, 3))
    uv, _ = _view(x + np.einsum("tij,kj->tki", orient, bias), cam)
    drift = _smooth(rng, np.arange(n, dtype=float), 2, noise.drift_px, (5.0, 30.0))[:, None, :]
    return uv + drift + rng.normal(scale=noise.white_px, size=uv.shape)


def _predict_3d(rng: np.random.Generator, x: np.ndarray, noise: Noise) -> np.ndarray:
    """Wrist-relative camera-frame joints, tilted as a monocular estimator does."""
    n = len(x)
    axis = np.array([0.0, 1.0, 0.0]) + 0.4 * rng.normal(size=3)
    tilt = axis_angle_to_matrix(axis, rng.uniform(*noise.tilt_deg))
    jitter = so3_exp(np.radians(noise.jitter_deg) * rng.normal(size=(n, 3)))
    rel = x - x[:, :1]
    out = np.einsum("nij,nkj->nki", jitter @ tilt, rel) * rng.uniform(0.9, 1.1)
    return out + rng.normal(scale=noise.joint_mm, size=out.shape)
