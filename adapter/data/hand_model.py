"""Articulated 21-joint right hand: subjects, anatomical limits, a pose sampler, placement.

Joint order and units follow DESIGN.md (0 wrist; 1-4 thumb MCP..tip; 5-8 index; 9-12 middle;
13-16 ring; 17-20 little; millimetres).

The *hand frame* (used by every function here that says "hand frame"): origin at the wrist;
+Y from the wrist to the middle MCP; +Z the palm normal on the palmar side (the side the
fingers flex toward); +X = Y x Z, toward the thumb for a right hand. A right hand is
right-handed in this frame; a left hand is its mirror image (x -> -x,
`handpose.skeleton.mirror_joints`).

Poses come from two sources, mixed by `sample_pose`:
(a) forward kinematics of random joint angles inside anatomical limits (MCP flexion and
    abduction, PIP flexion with the DIP coupled to it, a 2-DOF thumb CMC plus MCP and IP);
(b) the 1500 real articulations of STB B1Counting (`assets/stb`, copied from the development data), retargeted onto the
    subject's bone lengths (bone directions kept, lengths replaced).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapter.paths import STB_DIR
from handpose.geometry import axis_angle_to_matrix
from handpose.skeleton import NUM_JOINTS, PARENTS, mirror_joints

# ---------------------------------------------------------------------------------------
# Shared data
# ---------------------------------------------------------------------------------------

# STB order -> this project's order. STB: 0 palm centre, 1-4 little, 5-8 ring, 9-12 middle,
# 13-16 index, 17-20 thumb, MCP first, tip last. Entry j is the STB index of our joint j
# (joint 0, the wrist, is not in STB: wrist = 2 * palm centre - middle MCP).
STB_TO_PROJECT = np.array([0, 17, 18, 19, 20, 13, 14, 15, 16, 9, 10, 11, 12,
                           5, 6, 7, 8, 1, 2, 3, 4])


def stb_to_project(hand_para: np.ndarray) -> np.ndarray:
    """STB `handPara` (3, 21, F) mm, LEFT hand, STB order -> (F, 21, 3) mm, RIGHT hand,
    this project's order, in the same (left STB) camera frame with x negated.

    STB has no wrist joint; wrist = 2 * palm centre - middle MCP (a wrist -> middle-MCP
    bone of about 78 mm). The sequence shows a left hand, so x is negated to get a right
    hand (a mirror image in the mirrored camera: fine for articulations).
    """
    j = np.asarray(hand_para, dtype=np.float64).transpose(2, 1, 0)  # (F, 21, 3)
    out = j[:, STB_TO_PROJECT].copy()
    out[:, 0] = 2.0 * j[:, 0] - j[:, 9]
    return mirror_joints(out)


@functools.lru_cache(maxsize=2)
def _load_stb_cached(path: str) -> np.ndarray:
    import scipy.io

    try:
        mat = scipy.io.loadmat(path)
    except (OSError, ValueError) as exc:
        raise FileNotFoundError(f"cannot read STB articulations {path}: {exc}") from exc
    if "handPara" not in mat or mat["handPara"].shape[:2] != (3, 21):
        raise ValueError(f"{path}: expected variable handPara of shape (3, 21, F)")
    return canonicalise(stb_to_project(mat["handPara"]))


def load_stb_poses(path: str | os.PathLike | None = None) -> np.ndarray:
    """The STB articulations as (F, 21, 3) mm right hands in the hand frame (cached)."""
    path = Path(path) if path is not None else STB_DIR / "B1Counting_BB.mat"
    return _load_stb_cached(str(path))


# ---------------------------------------------------------------------------------------
# Hand frame
# ---------------------------------------------------------------------------------------


def hand_frame(joints: np.ndarray, side: str = "right") -> np.ndarray:
    """Hand-frame axes of joints (..., 21, 3): (..., 3, 3) whose COLUMNS are X, Y, Z
    (see the module docstring) in the joints' coordinates.

    Y: wrist -> middle MCP. Z: palmar normal, from the index/little MCP plane (for a left
    hand the sign flips, so Z is palmar for both sides). X = Y x Z (toward the thumb for
    a right hand, away from it for a left one, whose frame is a mirror image).
    """
    j = np.asarray(joints, dtype=np.float64)
    y = j[..., 9, :] - j[..., 0, :]
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    z = np.cross(j[..., 5, :] - j[..., 0, :], j[..., 17, :] - j[..., 0, :])
    if side == "left":
        z = -z
    z = z - (z * y).sum(-1, keepdims=True) * y
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], -1)


def canonicalise(joints: np.ndarray) -> np.ndarray:
    """Right-hand joints (..., 21, 3) in any frame -> the same hand in the hand frame."""
    j = np.asarray(joints, dtype=np.float64)
    axes = hand_frame(j)
    return np.einsum("...ji,...kj->...ki", axes, j - j[..., :1, :])


# ---------------------------------------------------------------------------------------
# Subjects
# ---------------------------------------------------------------------------------------

# Template right hand (hand frame, mm): palm layout and bone lengths of the STB fit
# (wrist -> middle MCP 78 mm), the palm joints from its mean, in the Z = 0 plane.
TEMPLATE_PALM = {
    1: (25.6, 21.5, 0.0),   # thumb root (CMC region)
    5: (18.9, 76.4, 0.0),   # index MCP
    9: (0.0, 78.1, 0.0),    # middle MCP
    13: (-16.5, 74.2, 0.0),  # ring MCP
    17: (-31.3, 58.4, 0.0),  # little MCP
}
# Lengths of the finger bones (child joint -> length), STB fit.
TEMPLATE_BONES = {
    2: 30.0, 3: 28.0, 4: 26.0,
    6: 34.0, 7: 22.0, 8: 20.0,
    10: 40.0, 11: 25.0, 12: 21.0,
    14: 37.0, 15: 23.0, 16: 20.0,
    18: 32.0, 19: 17.0, 20: 19.0,
}
# Flesh radius around each joint (mm) for the surface model; fingertips sit ON the surface.
TEMPLATE_RADII = np.array([
    21.0,                    # wrist (forearm)
    13.0, 10.5, 9.0, 7.5,    # thumb: root (thenar), MCP, IP, tip
    9.5, 8.6, 7.6, 6.6,      # index
    9.8, 8.9, 7.9, 6.8,      # middle
    9.3, 8.4, 7.4, 6.4,      # ring
    8.5, 7.5, 6.6, 5.8,      # little
])


@dataclass(frozen=True)
class HandShape:
    """One subject's hand: palm joint positions (hand frame), bone lengths, flesh radii."""

    palm: np.ndarray        # (21, 3) mm; rows 1, 5, 9, 13, 17 used (hand frame, right hand)
    bones: np.ndarray       # (21,) mm; bones[j] = length of bone parent(j) -> j
    radii: np.ndarray       # (21,) mm flesh radius at each joint
    scale: float            # overall size relative to the template

    @property
    def reference_bone(self) -> float:
        return float(np.linalg.norm(self.palm[9]))


def template_shape() -> HandShape:
    palm = np.zeros((NUM_JOINTS, 3))
    for j, p in TEMPLATE_PALM.items():
        palm[j] = p
    bones = np.zeros(NUM_JOINTS)
    for j in TEMPLATE_PALM:
        bones[j] = np.linalg.norm(palm[j])
    for j, length in TEMPLATE_BONES.items():
        bones[j] = length
    return HandShape(palm=palm, bones=bones, radii=TEMPLATE_RADII.copy(), scale=1.0)


def sample_shape(rng: np.random.Generator) -> HandShape:
    """A random adult subject: overall scale 0.82-1.12 of the template (reference bone
    about 64-87 mm), palm width +-7 %, each finger bone +-5 %, flesh +-12 %."""
    t = template_shape()
    scale = rng.uniform(0.82, 1.12)
    width = rng.uniform(0.93, 1.07)
    palm = t.palm * scale
    palm[:, 0] *= width
    bones = t.bones * scale * rng.uniform(0.95, 1.05, NUM_JOINTS)
    for j in TEMPLATE_PALM:
        bones[j] = np.linalg.norm(palm[j])
    radii = t.radii * scale * rng.uniform(0.88, 1.12) * rng.uniform(0.96, 1.04, NUM_JOINTS)
    return HandShape(palm=palm, bones=bones, radii=radii, scale=float(scale))


# ---------------------------------------------------------------------------------------
# Anatomical limits and forward kinematics
# ---------------------------------------------------------------------------------------

# Degrees. Flexion positive toward the palm; abduction positive toward the thumb.
LIMITS = {
    "mcp_flex": (-25.0, 90.0),
    "pip_flex": (0.0, 110.0),
    "dip_flex": (-5.0, 85.0),
    "abduction": {5: (-10.0, 22.0), 9: (-12.0, 12.0), 13: (-18.0, 10.0), 17: (-30.0, 10.0)},
    "thumb_cmc_flex": (-20.0, 50.0),
    "thumb_cmc_abd": (-25.0, 35.0),
    "thumb_mcp_flex": (-10.0, 60.0),
    "thumb_ip_flex": (-20.0, 85.0),
}
# Rest direction of each finger in the palm plane, degrees from +Y toward the thumb.
REST_SPREAD = {5: 5.0, 9: 0.0, 13: -6.0, 17: -13.0}
DIP_COUPLING = 2.0 / 3.0  # DIP flexion follows about two thirds of the PIP's
FINGER_BASES_NO_THUMB = (5, 9, 13, 17)


@dataclass(frozen=True)
class Articulation:
    """Joint angles in degrees. finger arrays are indexed by (index, middle, ring, little)."""

    mcp_flex: np.ndarray   # (4,)
    abduction: np.ndarray  # (4,)
    pip_flex: np.ndarray   # (4,)
    dip_flex: np.ndarray   # (4,)
    thumb: np.ndarray      # (4,) CMC flexion, CMC abduction, MCP flexion, IP flexion
    cup: float             # palm arch, 0 flat .. 1 cupped (ring/little MCPs move palmar)


def clip_to_limits(a: Articulation) -> Articulation:
    lo_abd = np.array([LIMITS["abduction"][b][0] for b in FINGER_BASES_NO_THUMB])
    hi_abd = np.array([LIMITS["abduction"][b][1] for b in FINGER_BASES_NO_THUMB])
    th_lim = np.array([LIMITS["thumb_cmc_flex"], LIMITS["thumb_cmc_abd"],
                       LIMITS["thumb_mcp_flex"], LIMITS["thumb_ip_flex"]])
    return Articulation(
        mcp_flex=np.clip(a.mcp_flex, *LIMITS["mcp_flex"]),
        abduction=np.clip(a.abduction, lo_abd, hi_abd),
        pip_flex=np.clip(a.pip_flex, *LIMITS["pip_flex"]),
        dip_flex=np.clip(a.dip_flex, *LIMITS["dip_flex"]),
        thumb=np.clip(a.thumb, th_lim[:, 0], th_lim[:, 1]),
        cup=float(np.clip(a.cup, 0.0, 1.0)),
    )


def _rot_x(deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), deg)


def _rot_z(deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), deg)


def _chain(origin: np.ndarray, frame: np.ndarray, lengths, flexions) -> list[np.ndarray]:
    """Positions along a planar flexion chain: each segment rotates the frame about its
    local X by the flexion, then advances along its local Y."""
    points = []
    p = origin
    for length, flex in zip(lengths, flexions):
        frame = frame @ _rot_x(flex)
        p = p + frame[:, 1] * length
        points.append(p)
    return points


# Thumb base frame (hand frame): Y_t the rest direction of the thumb metacarpal (radial,
# distal, a little palmar); Z_t its bending direction (across the palm, palmar);
# X_t = Y_t x Z_t, the flexion axis of CMC, MCP and IP.
_THUMB_Y = np.array([0.72, 0.58, 0.38])
_THUMB_Y /= np.linalg.norm(_THUMB_Y)
_THUMB_Z = np.array([-0.55, 0.0, 0.83])
_THUMB_Z -= _THUMB_Z @ _THUMB_Y * _THUMB_Y
_THUMB_Z /= np.linalg.norm(_THUMB_Z)
THUMB_FRAME = np.stack([np.cross(_THUMB_Y, _THUMB_Z), _THUMB_Y, _THUMB_Z], -1)


def forward_kinematics(shape: HandShape, a: Articulation) -> np.ndarray:
    """Joint positions (21, 3) mm of a right hand in the hand frame for articulation `a`
    (call `clip_to_limits` first to stay anatomical)."""
    j = np.zeros((NUM_JOINTS, 3))
    palm = shape.palm.copy()
    # Palm arch: the ring and little metacarpals fold toward the palm.
    palm[13, 2] += 5.0 * a.cup * shape.scale
    palm[17, 2] += 13.0 * a.cup * shape.scale
    palm[5, 2] += 2.0 * a.cup * shape.scale
    for b in (5, 13, 17):  # the metacarpals rotate, they do not stretch
        palm[b] *= shape.bones[b] / np.linalg.norm(palm[b])
    for i, base in enumerate(FINGER_BASES_NO_THUMB):
        j[base] = palm[base]
        frame = _rot_z(-(REST_SPREAD[base] + a.abduction[i]))  # +Z rotation moves Y toward -X
        pts = _chain(palm[base], frame, shape.bones[base + 1:base + 4],
                     (a.mcp_flex[i], a.pip_flex[i], a.dip_flex[i]))
        j[base + 1:base + 4] = pts
    # Thumb: CMC (2 DOF) at joint 1, then MCP and IP flexion.
    j[1] = palm[1]
    cmc_flex, cmc_abd, mcp, ip = a.thumb
    frame = THUMB_FRAME @ _rot_z(-cmc_abd)
    # Opposition twists the thumb about its own axis as it flexes across the palm.
    frame = frame @ axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), -0.4 * cmc_flex)
    pts = _chain(palm[1], frame, shape.bones[2:5], (cmc_flex, mcp, ip))
    j[2:5] = pts
    return j


def sample_articulation(rng: np.random.Generator) -> Articulation:
    """Random joint angles within the limits. A global curl (open hand .. fist) is shared
    by the fingers most of the time, so fists, open hands, pointing and pinching shapes
    all occur; otherwise each finger curls independently."""
    curl = rng.uniform(0.0, 1.0)
    mode = rng.uniform()
    if mode < 0.6:
        c = np.clip(curl + rng.normal(0.0, 0.18, 4), 0.0, 1.0)
    elif mode < 0.8:
        c = rng.uniform(0.0, 1.0, 4)
    else:  # one or two fingers extended, the others curled (pointing, "V" sign, ...)
        c = rng.uniform(0.65, 1.0, 4)
        c[rng.permutation(4)[:rng.integers(1, 3)]] = rng.uniform(0.0, 0.2)
    mcp = -15.0 + 100.0 * c + rng.normal(0.0, 8.0, 4)
    pip = 105.0 * c + rng.normal(0.0, 10.0, 4)
    dip = DIP_COUPLING * pip + rng.normal(0.0, 7.0, 4)
    spread = rng.uniform(0.0, 1.0) * (1.0 - 0.8 * c)  # curled fingers do not spread
    abd = np.array([16.0, 0.0, -10.0, -22.0]) * spread + rng.normal(0.0, 3.0, 4)
    tc = np.clip(rng.uniform(-0.2, 1.0) if rng.uniform() < 0.5 else curl + rng.normal(0, 0.2),
                 -0.2, 1.0)
    thumb = np.array([-5.0 + 45.0 * tc, rng.uniform(-25.0, 35.0),
                      55.0 * tc + rng.normal(0.0, 8.0), 70.0 * tc + rng.normal(0.0, 12.0)])
    return clip_to_limits(Articulation(mcp, abd, pip, dip, thumb, rng.uniform(0.0, 1.0) * curl))


def retarget(joints: np.ndarray, shape: HandShape) -> np.ndarray:
    """Replace the bone lengths of a hand-frame right hand (21, 3) with `shape`'s, keeping
    every bone's direction (palm bones included)."""
    j = np.asarray(joints, dtype=np.float64)
    out = np.zeros_like(j)
    for c in range(1, NUM_JOINTS):
        p = PARENTS[c]
        d = j[c] - j[p]
        out[c] = out[p] + d / max(np.linalg.norm(d), 1e-9) * shape.bones[c]
    return out


def sample_pose(rng: np.random.Generator, shape: HandShape, stb_fraction: float = 0.5,
                stb: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """A right hand (21, 3) mm in the hand frame, and where it came from ('stb' / 'random').

    With probability `stb_fraction` one of the real STB articulations (retargeted to the
    subject); else random angles through `forward_kinematics`.
    """
    if stb_fraction > 0 and rng.uniform() < stb_fraction:
        poses = load_stb_poses() if stb is None else stb
        j = retarget(poses[rng.integers(len(poses))], shape)
        return canonicalise(j), "stb"
    return canonicalise(forward_kinematics(shape, sample_articulation(rng))), "random"


# ---------------------------------------------------------------------------------------
# Global placement
# ---------------------------------------------------------------------------------------


def random_rotation(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    from handpose.geometry import quaternion_to_matrix

    return quaternion_to_matrix(rng.normal(size=(n, 4)))


def _cap_direction(rng: np.random.Generator, mean: np.ndarray, max_deg: float, n: int
                   ) -> np.ndarray:
    """(n, 3) unit vectors uniform on the spherical cap of half-angle max_deg about mean."""
    mean = mean / np.linalg.norm(mean)
    cos_t = rng.uniform(np.cos(np.radians(max_deg)), 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    helper = np.array([1.0, 0.0, 0.0]) if abs(mean[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(mean, helper)
    u /= np.linalg.norm(u)
    v = np.cross(mean, u)
    return (cos_t[:, None] * mean + sin_t[:, None] * (np.cos(phi)[:, None] * u
                                                     + np.sin(phi)[:, None] * v))


def egocentric_orientation(rng: np.random.Generator, n: int, side: str = "right"
                           ) -> np.ndarray:
    """(n, 3, 3) hand-frame axes (columns X, Y, Z) in head coordinates (x right, y down,
    z forward) for hands held in front of the face: the fingers point forward, a little up
    and across the body (within 65 deg of that), any roll about the finger axis, so the
    palm and the back are both seen."""
    mean = np.array([-0.35 if side == "right" else 0.35, -0.2, 1.0])
    y = _cap_direction(rng, mean, 65.0, n)
    helper = rng.normal(size=(n, 3))
    x = np.cross(y, helper)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], -1)


def egocentric_position(rng: np.random.Generator, n: int, side: str = "right"
                        ) -> np.ndarray:
    """(n, 3) mm palm-centre positions in head coordinates: 25-60 cm from the head,
    0-50 deg below eye level, -30..40 deg to the side of the hand."""
    dist = rng.uniform(250.0, 600.0, n)
    az = np.radians(rng.uniform(-30.0, 40.0, n)) * (1.0 if side == "right" else -1.0)
    el = np.radians(rng.uniform(0.0, 50.0, n))
    return np.stack([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)],
                    -1) * dist[:, None]


def place(hand: np.ndarray, axes: np.ndarray, palm_centre: np.ndarray) -> np.ndarray:
    """Hand-frame joints (21, 3) -> (n, 21, 3) in the target frame given (n, 3, 3) axes
    (columns = hand X, Y, Z) and (n, 3) positions of the palm centre (wrist + middle MCP)/2.
    """
    pts = np.einsum("nij,kj->nki", axes, hand)
    centre = 0.5 * (pts[:, 0] + pts[:, 9])
    return pts - centre[:, None] + palm_centre[:, None]
