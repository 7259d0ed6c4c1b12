"""Rotations and hand-space geometry, numpy in, numpy out, batched over leading dimensions.

Convention (DESIGN.md): R maps view-1 camera coordinates to view-2 for column vectors,
x2 = R @ x1; for the row arrays used everywhere here, J2 ≈ J1 @ R.T. Every function that
takes or returns such an R says so.
"""

from __future__ import annotations

import numpy as np

from handpose.skeleton import REFERENCE_BONE, ROOT

_EPS = 1e-12


def _project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each 3x3 matrix: U diag(1, 1, det(U V^T)) V^T.

    (..., 3, 3) -> (..., 3, 3), det = +1 always. An all-zero matrix gives a valid rotation
    (whatever the SVD returns, reflection-corrected), never NaN.
    """
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)  # det exactly 0 only for a rank-deficient U/V; keep +1
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def kabsch(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None,
           center: bool = True) -> np.ndarray:
    """Least-squares rotation R with b ≈ a @ R.T (x_b = R @ x_a), reflection-corrected.

    a, b: (..., N, 3) point sets in any (common) unit; weights: (..., N) or None, >= 0.
    center: remove each set's (weighted) centroid first, so only the rotation is fitted.
    Returns (..., 3, 3) with det = +1, also for mirrored or flat inputs. Degenerate input
    (identical, collinear or all-zero points) gives some rotation consistent with the data
    that exists (identity where nothing constrains it), never NaN.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if weights is None:
        w = np.ones(a.shape[:-1])
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), a.shape[:-1])
    w = np.clip(np.nan_to_num(w), 0.0, None)
    if center:
        total = np.maximum(w.sum(-1, keepdims=True), _EPS)[..., None]
        a = a - (w[..., None] * a).sum(-2, keepdims=True) / total
        b = b - (w[..., None] * b).sum(-2, keepdims=True) / total
    # Cross-covariance H = sum_i w_i a_i b_i^T; R = V diag(1,1,d) U^T with H = U S V^T.
    h = np.einsum("...n,...ni,...nj->...ij", w, a, b)
    # Fully degenerate H (all zero): nothing constrains R; return the identity explicitly
    # rather than whatever rotation the SVD of a zero matrix happens to produce.
    zero = np.abs(h).sum((-2, -1)) < _EPS
    h = np.where(zero[..., None, None], np.eye(3), h)
    return np.swapaxes(_project_to_so3(h), -1, -2)


def mean_rotation(rotations: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean on SO(3): SVD projection of the weighted sum of matrices.

    rotations: (..., K, 3, 3); weights: (..., K) or None. Returns (..., 3, 3), det = +1.
    Working on matrices, not quaternions, removes the q / -q ambiguity altogether and stays
    correct near 180°, where sign-unaligned quaternion averages fall apart.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    if weights is None:
        m = rotations.sum(-3)
    else:
        w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
        m = np.einsum("...k,...kij->...ij", w, rotations)
    zero = np.abs(m).sum((-2, -1)) < _EPS
    m = np.where(zero[..., None, None], np.eye(3), m)
    return _project_to_so3(m)


def rotation_angle(ra: np.ndarray, rb: np.ndarray | None = None) -> np.ndarray:
    """Geodesic angle between rotations, in degrees: angle of ra^T rb (or of ra alone).

    (..., 3, 3) -> (...). Uses atan2(sin, cos) of the relative rotation, accurate near
    0° and near 180° alike (arccos of the trace loses precision at both ends).
    """
    m = np.asarray(ra, dtype=np.float64)
    if rb is not None:
        m = np.swapaxes(m, -1, -2) @ np.asarray(rb, dtype=np.float64)
    cos = (np.trace(m, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def axis_angle_to_matrix(axis: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation about `axis` (..., 3), any length > 0, by `angle_deg` (...) degrees,
    right-handed. Returns (..., 3, 3)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), _EPS)
    theta = np.radians(np.asarray(angle_deg, dtype=np.float64))[..., None, None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zeros = np.zeros_like(x)
    k = np.stack([np.stack([zeros, -z, y], -1), np.stack([z, zeros, -x], -1),
                  np.stack([-y, x, zeros], -1)], -2)
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z), w >= 0.

    Shepperd's method: the branch is chosen on the largest diagonal term, so it is stable
    for every angle, 180° included.
    """
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=-2, axis2=-1)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], -1), -1)
    for i, (mi, c) in enumerate(zip(m, choice)):
        if c == 0:
            s = np.sqrt(max(1.0 + tr[i], _EPS)) * 2
            q[i] = [0.25 * s, (mi[2, 1] - mi[1, 2]) / s, (mi[0, 2] - mi[2, 0]) / s,
                    (mi[1, 0] - mi[0, 1]) / s]
        else:
            a = c - 1
            b, cc = (a + 1) % 3, (a + 2) % 3
            s = np.sqrt(max(1.0 + mi[a, a] - mi[b, b] - mi[cc, cc], _EPS)) * 2
            v = np.empty(3)
            v[a] = 0.25 * s
            v[b] = (mi[b, a] + mi[a, b]) / s
            v[cc] = (mi[cc, a] + mi[a, cc]) / s
            q[i] = [(mi[cc, b] - mi[b, cc]) / s, *v]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(r.shape[:-2] + (4,))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) as (w, x, y, z), any non-zero norm -> rotations (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def wrist_align(joints: np.ndarray, root: int = ROOT) -> np.ndarray:
    """Translate so the root joint sits at the origin. (..., 21, 3) -> same, same units."""
    joints = np.asarray(joints)
    return joints - joints[..., root:root + 1, :]


def bone_length(joints: np.ndarray, bone: tuple[int, int] = REFERENCE_BONE) -> np.ndarray:
    """Length of one bone (default the reference bone 0 -> 9). (..., 21, 3) -> (...)."""
    joints = np.asarray(joints)
    return np.linalg.norm(joints[..., bone[1], :] - joints[..., bone[0], :], axis=-1)


def scale_to_bone(joints: np.ndarray, length: np.ndarray | float,
                  bone: tuple[int, int] = REFERENCE_BONE) -> np.ndarray:
    """Scale root-relative joints so `bone` has `length` (broadcast over (...)).

    (..., 21, 3) -> same shape, in the unit of `length`. A zero-length bone (a collapsed
    prediction) is left unscaled instead of producing inf/NaN.
    """
    joints = np.asarray(joints, dtype=np.float64)
    current = bone_length(joints, bone)
    factor = np.where(current > _EPS, np.asarray(length, dtype=np.float64) / np.maximum(current, _EPS), 1.0)
    return joints * factor[..., None, None]


def fusion_weights(conf1: np.ndarray | None, conf2: np.ndarray | None,
                   shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint fusion weights w1 + w2 = 1 from confidences (..., 21), or 0.5 each.

    Joints where both confidences are zero fall back to the plain average.
    """
    if conf1 is None or conf2 is None:
        half = np.full(shape, 0.5)
        return half, half
    c1 = np.clip(np.asarray(conf1, dtype=np.float64), 0.0, None)
    c2 = np.clip(np.asarray(conf2, dtype=np.float64), 0.0, None)
    total = c1 + c2
    w1 = np.where(total > _EPS, c1 / np.maximum(total, _EPS), 0.5)
    return np.broadcast_to(w1, shape), np.broadcast_to(1.0 - w1, shape)


def fuse(j1: np.ndarray, j2: np.ndarray, r: np.ndarray,
         conf1: np.ndarray | None = None, conf2: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """Fuse two views' root-relative joints with the relative rotation R.

    j1, j2: (..., 21, 3) root-relative, same unit and scale; R: (..., 3, 3) maps view 1 to
    view 2 (x2 = R @ x1, rows J2 ≈ J1 @ R.T). conf1, conf2: (..., 21) optional per-joint
    confidences (weights c1 / (c1 + c2)); without them the plain average.
    Returns (fused in view 1, fused in view 2), each (..., 21, 3).
    """
    j1 = np.asarray(j1, dtype=np.float64)
    j2 = np.asarray(j2, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    j2_in_1 = j2 @ r  # rows: J1 = J2 @ R, the inverse of J2 = J1 @ R.T
    w1, w2 = fusion_weights(conf1, conf2, j1.shape[:-1])
    fused1 = w1[..., None] * j1 + w2[..., None] * j2_in_1
    return fused1, fused1 @ np.swapaxes(r, -1, -2)
