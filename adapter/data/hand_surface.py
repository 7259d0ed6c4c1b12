"""The skin of one hand as round cones, and which of its joints a camera sees.

`hand_primitives` builds the surface from the joints and flesh radii (fingers, a palm slab,
thenar pad, thumb web, forearm with an optional sleeve); `occlusion` casts the ray through
each joint's projection: a joint is *occluded* when that ray first hits the surface well
before the joint (more than the flesh around it, plus a tolerance).
"""

from __future__ import annotations

import numpy as np

from .hand_model import hand_frame
from .raycast import FOREARM, SKIN, SLEEVE, Primitives, raycast, unit

VISIBILITY_TOLERANCE_MM = 6.0


def hand_primitives(joints: np.ndarray, radii: np.ndarray, side: str = "right",
                    forearm_dir: np.ndarray | None = None, forearm_length: float = 150.0,
                    sleeve_from: float | None = None) -> Primitives:
    """Surface of one hand from its joints (21, 3) mm (any frame) and flesh radii (21,).

    Fingers: round cones along the bones, the last one shortened so that the fingertip
    joint lies ON the surface. Palm: round cones from the wrist to each MCP plus the knuckle
    row. Thumb: a thenar pad, the thumb bones and a thin web to the index MCP. Forearm: two
    parallel round cones (a flattened wrist) along `forearm_dir` (default: straight back
    from the fingers), the part beyond `sleeve_from` mm marked as sleeve.
    """
    j = np.asarray(joints, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    axes = hand_frame(j, side)
    y_ax = axes[:, 1]
    radial = j[5] - j[17]
    radial = unit(radial - (radial @ y_ax) * y_ax)
    w = j[0]
    r0 = r[0]
    pa, pb, ra, rb, part, flat_axis, flat_mode = [], [], [], [], [], [], []

    def add(p, q, r1, r2, kind=SKIN, mode=0):
        pa.append(p), pb.append(q), ra.append(r1), rb.append(r2), part.append(kind)
        flat_axis.append(radial), flat_mode.append(mode)

    for base in (1, 5, 9, 13, 17):
        for k in range(3):
            c = base + k
            p, q = j[c], j[c + 1]
            if k == 2:  # fingertip on the surface
                q = q - unit(q - p) * r[c + 1]
            add(p, q, r[c], r[c + 1])
    # Palm slab: a fan of round cones from points along the wrist to points along the
    # knuckle row (index -> little MCP), close enough to merge into one smooth slab.
    w_rad = w + radial * 0.75 * r0 + y_ax * 0.3 * r0
    w_uln = w - radial * 0.75 * r0 + y_ax * 0.3 * r0
    row = [j[5], j[9], j[13], j[17]]
    row_r = [r[5], r[9], r[13], r[17]]
    seg = np.array([np.linalg.norm(row[k + 1] - row[k]) for k in range(3)])
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    for i, s in enumerate(np.linspace(0.0, 1.0, 6)):
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, 2)
        f = (s - cum[k]) / max(cum[k + 1] - cum[k], 1e-9)
        knuckle = row[k] * (1 - f) + row[k + 1] * f
        rad = (row_r[k] * (1 - f) + row_r[k + 1] * f) * 1.12
        add(w_rad * (1 - s) + w_uln * s, knuckle, rad * 1.05, rad,
            mode=2 if i == 0 else 3 if i == 5 else 1)
    for k in range(3):
        add(row[k], row[k + 1], row_r[k] * 1.05, row_r[k + 1] * 1.05)
    # Thenar pad and thumb web.
    add(w_rad, j[1], r[1] * 0.95, r[1])
    add(j[1], j[5], r[1] * 0.85, r[5])
    add(0.6 * j[2] + 0.4 * j[1], 0.75 * j[5] + 0.25 * j[2], r[2] * 0.55, r[5] * 0.6)
    # Forearm: flattened (two round cones side by side).
    if forearm_dir is None:
        forearm_dir = -y_ax
    fd = unit(np.asarray(forearm_dir, dtype=np.float64))
    lat = unit(radial - (radial @ fd) * fd)
    split = forearm_length if sleeve_from is None else min(sleeve_from, forearm_length)
    radial = lat  # the forearm pair flattens across its width
    for s in (-1.0, 1.0):
        base = w + lat * s * 0.32 * r0 + y_ax * 0.1 * r0
        mid = base + fd * split
        mode = 3 if s < 0 else 2
        add(base, mid, 0.72 * r0, 0.72 * r0 + 0.04 * split * r0 / 100.0, FOREARM, mode)
        if split < forearm_length:
            end = base + fd * forearm_length
            rs = 0.72 * r0 + 0.04 * split * r0 / 100.0 + 3.0
            add(mid, end, rs, rs + 2.0, SLEEVE, mode)
    return Primitives(np.array(pa), np.array(pb), np.array(ra), np.array(rb),
                      np.array(part, dtype=np.int64), None, np.array(flat_axis),
                      np.array(flat_mode, dtype=np.int64))


def joint_depth_allowance(radii: np.ndarray) -> np.ndarray:
    """(21,) mm: how far in front of a joint the first surface hit may be for the joint to
    count as visible (its own flesh plus a tolerance)."""
    r = np.asarray(radii, dtype=np.float64).copy()
    r[[5, 9, 13, 17]] *= 1.12  # inside the palm slab
    return r + VISIBILITY_TOLERANCE_MM


def occlusion(prims: Primitives, joints_cam: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(21,) bool: True where the ray through a joint's projection first hits the surface
    more than the joint's allowance in front of the joint (another part is in the way)."""
    j = np.asarray(joints_cam, dtype=np.float64)
    dist = np.linalg.norm(j, axis=-1)
    t, _, _ = raycast(prims, j / dist[:, None], cull=False)
    return t < dist - joint_depth_allowance(radii)
