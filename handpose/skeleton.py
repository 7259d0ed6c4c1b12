"""The 21-joint hand skeleton shared by every module (DESIGN.md, "Conventions").

Order: 0 wrist; 1-4 thumb (MCP, PIP, DIP, tip); 5-8 index; 9-12 middle; 13-16 ring;
17-20 little. Parent of joint j: 0 for 1, 5, 9, 13, 17; j - 1 otherwise.
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 21
ROOT = 0
REFERENCE_BONE = (0, 9)  # wrist -> middle MCP
DEFAULT_REFERENCE_BONE_MM = 80.0  # an adult hand; bundles record their own

FINGERS = ("thumb", "index", "middle", "ring", "little")
_SEGMENTS = ("mcp", "pip", "dip", "tip")
JOINT_NAMES: tuple[str, ...] = ("wrist",) + tuple(
    f"{finger}_{seg}" for finger in FINGERS for seg in _SEGMENTS
)
FINGER_BASES = (1, 5, 9, 13, 17)
FINGERTIPS = (4, 8, 12, 16, 20)

PARENTS: np.ndarray = np.array(
    [-1] + [0 if j in FINGER_BASES else j - 1 for j in range(1, NUM_JOINTS)], dtype=np.int64
)
"""(21,) parent index of each joint; -1 for the root."""

BONES: tuple[tuple[int, int], ...] = tuple((int(PARENTS[j]), j) for j in range(1, NUM_JOINTS))
"""(parent, child) for the 20 bones, in child order."""


def finger_of(joint: int) -> str | None:
    """Name of the finger joint `joint` belongs to; None for the wrist."""
    return None if joint == ROOT else FINGERS[(joint - 1) // 4]


def mirror_joints(joints: np.ndarray) -> np.ndarray:
    """Mirror 3D joints left <-> right by negating x. (..., 21, 3) -> same shape, same units."""
    joints = np.asarray(joints)
    out = np.array(joints, dtype=np.result_type(joints.dtype, np.float32))
    out[..., 0] = -out[..., 0]
    return out


def mirror_uv(uv: np.ndarray, width: float) -> np.ndarray:
    """Mirror 2D points of an image `width` pixels wide (pixel-centre convention:
    u -> width - 1 - u). (..., 2) px -> same shape."""
    uv = np.asarray(uv)
    out = np.array(uv, dtype=np.result_type(uv.dtype, np.float32))
    out[..., 0] = (width - 1) - out[..., 0]
    return out
