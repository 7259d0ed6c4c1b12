"""Scene sampling for the two domains: a subject, a pose, a placement seen by the cameras,
an optional occluding object, and the per-frame appearance (docs/data.md).

`headset`: a hand 25-60 cm in front of / below the head, rejection-sampled until every
joint projects inside every camera of the rig (so all six camera pairs see it).
`source`: one virtual camera per sample, either third-person (any hand orientation,
30-90 cm away, 40-90 deg field of view) or egocentric (a head camera looking down at a
hand held as in the headset domain).
"""

from __future__ import annotations

import numpy as np

from adapter.errors import PlacementError
from handpose.geometry import axis_angle_to_matrix
from handpose.skeleton import mirror_joints

from .hand_model import (
    HandShape,
    egocentric_orientation,
    egocentric_position,
    place,
    random_rotation,
    sample_pose,
    sample_shape,
)
from .hand_surface import hand_primitives
from .raycast import FOREARM, OBJECT, SLEEVE, Primitives
from .render import Scene
from .rig import Rig, ypr_to_matrix
from .shading import sample_appearance

SOURCE_IMAGE_SIZE = (640, 480)


def _in_view(pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
             size: tuple[int, int], margin: float) -> np.ndarray:
    """pts (n, J, 3) world -> (n,) bool: every point in front and inside the image."""
    cam = pts @ R.T + t
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam[..., 0] / z * K[0, 0] + K[0, 2]
        v = cam[..., 1] / z * K[1, 1] + K[1, 2]
    ok = (z > 80.0) & (u >= margin) & (u <= size[0] - 1 - margin) & \
         (v >= margin) & (v <= size[1] - 1 - margin)
    return ok.all(-1)


def _forearm_dirs(rng: np.random.Generator, axes: np.ndarray) -> np.ndarray:
    """(n, 3) forearm directions (wrist -> elbow) for hand axes (n, 3, 3): straight back
    from the fingers, bent by a wrist flexion of -45..55 deg and a deviation of +-20 deg."""
    n = axes.shape[0]
    flex = rng.uniform(-45.0, 55.0, n)
    dev = rng.uniform(-20.0, 20.0, n)
    rx = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), flex)
    rz = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), dev)
    local = np.einsum("nij,njk,k->ni", rx, rz, np.array([0.0, -1.0, 0.0]))
    return np.einsum("nij,nj->ni", axes, local)


def _objects(rng: np.random.Generator, centre: np.ndarray, toward: np.ndarray,
             prob: float) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """0 or 1 occluding object near the hand: a rod, a ball or a handle (a round cone),
    shifted part of the way toward the cameras so that it hides parts of the hand."""
    if rng.uniform() >= prob:
        return []
    toward = toward / np.linalg.norm(toward)
    c = centre + rng.normal(0.0, 35.0, 3) + toward * rng.uniform(0.0, 70.0)
    length = rng.uniform(0.0, 170.0)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    r1 = rng.uniform(4.0, 16.0)
    r2 = float(np.clip(r1 * rng.uniform(0.6, 1.4), 3.0, 20.0))
    return [(c - d * length / 2, c + d * length / 2, r1, r2)]


def build_scene(joints: np.ndarray, shape: HandShape, side: str, forearm_dir: np.ndarray,
                rng: np.random.Generator, gray: bool, objects=()) -> Scene:
    sleeve = rng.uniform(40.0, 160.0) if rng.uniform() < 0.5 else None
    prims = hand_primitives(joints, shape.radii, side, forearm_dir,
                            forearm_length=rng.uniform(120.0, 200.0), sleeve_from=sleeve)
    look = sample_appearance(rng, gray, n_objects=len(objects))
    albedo = np.tile(look.skin, (len(prims), 1))
    albedo[prims.part == SLEEVE] = look.sleeve
    albedo[prims.part == FOREARM] *= 0.97
    prims.albedo = albedo
    if objects:
        obj = Primitives(np.array([o[0] for o in objects]), np.array([o[1] for o in objects]),
                         np.array([o[2] for o in objects]), np.array([o[3] for o in objects]),
                         np.full(len(objects), OBJECT), look.objects)
        prims = Primitives.concat([prims, obj])
    return Scene(joints=joints, radii=shape.radii, side=side, prims=prims, look=look,
                 scale=shape.scale)


def sample_headset_scene(rng: np.random.Generator, rig: Rig, side: str = "right",
                         stb_fraction: float = 0.5, object_prob: float = 0.2,
                         margin: float = 6.0, tries: int = 60, gray: bool = True
                         ) -> tuple[Scene, str]:
    """One synchronised frame of the rig: (scene in headset coordinates, pose kind).

    The placement is rejection-sampled (batches of 32 candidates, hand orientation and
    position redrawn, the pose kept) until all 21 joints are inside every camera's image
    with `margin` px to spare and the forearm runs back toward the body.
    """
    shape = sample_shape(rng)
    for _ in range(4):  # a pose that no placement fits (rare) is redrawn
        hand, kind = sample_pose(rng, shape, stb_fraction)
        if side == "left":
            hand = mirror_joints(hand)
        for _ in range(tries):
            n = 32
            axes = egocentric_orientation(rng, n, side)
            pos = egocentric_position(rng, n, side)
            fore = _forearm_dirs(rng, axes)
            cand = place(hand, axes, pos)
            ok = (fore[:, 1] > -0.15) & (fore[:, 2] < 0.6)
            elbow = cand[:, 0] + fore * 150.0
            for cam in rig.cameras:
                ok &= _in_view(cand, cam.R, cam.t, cam.K, (cam.width, cam.height), margin)
                cz = elbow @ cam.R.T + cam.t
                ok &= np.linalg.norm(cz, axis=-1) > 120.0
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                joints = cand[i]
                centre = 0.5 * (joints[0] + joints[9])
                objs = _objects(rng, centre, -centre, object_prob)
                objs = [o for o in objs if all(
                    _clear_of_camera(o, cam.centre) for cam in rig.cameras)]
                scene = build_scene(joints, shape, side, fore[i], rng, gray=gray,
                                    objects=objs)
                return scene, kind
    raise PlacementError(f"no placement of the hand fits every camera of rig {rig.name!r}")


def _clear_of_camera(obj, centre: np.ndarray, clearance: float = 60.0) -> bool:
    a, b, r1, r2 = obj
    ab = b - a
    s = np.clip((centre - a) @ ab / max(ab @ ab, 1e-9), 0.0, 1.0)
    return float(np.linalg.norm(a + s * ab - centre)) > max(r1, r2) + clearance


def sample_source_camera(rng: np.random.Generator) -> np.ndarray:
    """Intrinsics (3, 3) of a virtual source camera, 640x480, horizontal FoV 40-90 deg."""
    hfov = np.radians(rng.uniform(40.0, 90.0))
    f = SOURCE_IMAGE_SIZE[0] / 2 / np.tan(hfov / 2)
    return np.array([[f, 0.0, (SOURCE_IMAGE_SIZE[0] - 1) / 2],
                     [0.0, f, (SOURCE_IMAGE_SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])


def sample_source_scene(rng: np.random.Generator, side: str, stb_fraction: float = 0.5,
                        object_prob: float = 0.15, ego_fraction: float = 0.4,
                        tries: int = 60, gray: bool = False
                        ) -> tuple[Scene, np.ndarray, str, str]:
    """One source sample: (scene in camera coordinates, K, pose kind, view kind).

    view kind 'third' (any orientation, 30-90 cm away, anywhere in the image) or 'ego'
    (a head camera yawed +-25, pitched -50..15, rolled +-20 deg, hand held as in the
    headset domain). Rejection-sampled until every joint is inside the 640x480 image.
    """
    shape = sample_shape(rng)
    K = sample_source_camera(rng)
    ego = rng.uniform() < ego_fraction
    for _ in range(4):
        hand, kind = sample_pose(rng, shape, stb_fraction)
        if side == "left":
            hand = mirror_joints(hand)
        for _ in range(tries):
            n = 32
            if ego:
                axes = egocentric_orientation(rng, n, side)
                pos = egocentric_position(rng, n, side)
                fore = _forearm_dirs(rng, axes)
                r_hc = ypr_to_matrix(rng.uniform(-25, 25), rng.uniform(-50, 15),
                                     rng.uniform(-20, 20))
                R = r_hc.T
                axes = np.einsum("ij,njk->nik", R, axes)
                pos = pos @ R.T
                fore = fore @ R.T
            else:
                axes = random_rotation(rng, n)
                depth = rng.uniform(300.0, 900.0, n)
                u = rng.uniform(100, SOURCE_IMAGE_SIZE[0] - 100, n)
                v = rng.uniform(80, SOURCE_IMAGE_SIZE[1] - 80, n)
                pos = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                                np.ones(n)], -1) * depth[:, None]
                fore = _forearm_dirs(rng, axes)
            cand = place(hand, axes, pos)
            ok = _in_view(cand, np.eye(3), np.zeros(3), K, SOURCE_IMAGE_SIZE, 2.0)
            elbow = cand[:, 0] + fore * 150.0
            ok &= np.linalg.norm(elbow, axis=-1) > 150.0
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                joints = cand[i]
                centre = 0.5 * (joints[0] + joints[9])
                objs = [o for o in _objects(rng, centre, -centre, object_prob)
                        if _clear_of_camera(o, np.zeros(3))]
                scene = build_scene(joints, shape, side, fore[i], rng, gray=gray,
                                    objects=objs)
                return scene, K, kind, "ego" if ego else "third"
    raise PlacementError("no placement of the hand fits the source camera")
