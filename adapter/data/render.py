"""Ray-cast renderer of a skin-like hand surface, straight into a 128x128 hand crop.

The surface is a union of *round cones* (tapered capsules: two spheres and the cone
tangent to both) along the finger bones, a palm slab of overlapping round cones, a thenar
pad, a thumb web and a forearm (with an optional sleeve), plus optional occluding objects.
Every crop pixel casts one camera ray through the crop intrinsics; the nearest hit over all
primitives is a depth buffer, so occlusion is real: a joint is *occluded* when the ray
through its projection first hits the surface well before the joint (more than the flesh
radius around it, plus a tolerance).

Shading: Lambert (with wrap for soft skin) plus Blinn-Phong specular, a key light and an
ambient term, or a near-infrared "headlight" at the camera with 1/d^2 falloff (headset
cameras). Skin albedo varies smoothly over the hand (a solid texture in hand coordinates, so
all cameras of a frame see the same skin) and between palm and back. Backgrounds are
procedural clutter; the sensor adds resolution loss, blur, motion blur, gain, gamma and
noise. Pixels of the crop outside the full image are black, as a real crop pads them.

Conventions: camera frame x right, y down, z forward, mm; pixel-centre coordinates; the
crop affine maps full-image px to crop px (`crop_affine`). All numpy, vectorised over rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from handpose.crop import INPUT_SIZE, apply_affine
from handpose.crop import box_to_affine as crop_affine

from .hand_model import hand_frame

# Part ids of primitives (for albedo and for the tests).
SKIN, FOREARM, SLEEVE, OBJECT = 0, 2, 3, 4
VISIBILITY_TOLERANCE_MM = 6.0


# ---------------------------------------------------------------------------------------
# Geometry: primitives and ray casting
# ---------------------------------------------------------------------------------------


@dataclass
class Primitives:
    """P round cones: spheres (pa, ra) and (pb, rb) and the cone tangent to both."""

    pa: np.ndarray    # (P, 3) mm
    pb: np.ndarray    # (P, 3) mm
    ra: np.ndarray    # (P,) mm
    rb: np.ndarray    # (P,) mm
    part: np.ndarray  # (P,) int part id
    albedo: np.ndarray = field(default=None)  # (P, 3) in [0, 1], set by the scene
    # Shading-normal flattening across a slab made of several parallel round cones (the
    # palm): the normal's component along flat_axis is damped, so the slab shades as one
    # surface instead of ridges. flat_mode 0 none, 1 always, 2 only where n . axis < 0,
    # 3 only where n . axis > 0 (the slab's outer edges stay round).
    flat_axis: np.ndarray = field(default=None)  # (P, 3)
    flat_mode: np.ndarray = field(default=None)  # (P,) int

    def __post_init__(self):
        if self.flat_axis is None:
            self.flat_axis = np.zeros((len(self.ra), 3))
        if self.flat_mode is None:
            self.flat_mode = np.zeros(len(self.ra), dtype=np.int64)

    def transform(self, R: np.ndarray, t: np.ndarray) -> "Primitives":
        """Rigid transform x -> R x + t of every primitive."""
        return Primitives(self.pa @ R.T + t, self.pb @ R.T + t, self.ra, self.rb,
                          self.part, self.albedo, self.flat_axis @ R.T, self.flat_mode)

    def __len__(self) -> int:
        return len(self.ra)

    @staticmethod
    def concat(items: list["Primitives"]) -> "Primitives":
        return Primitives(np.concatenate([p.pa for p in items]),
                          np.concatenate([p.pb for p in items]),
                          np.concatenate([p.ra for p in items]),
                          np.concatenate([p.rb for p in items]),
                          np.concatenate([p.part for p in items]),
                          np.concatenate([p.albedo for p in items]),
                          np.concatenate([p.flat_axis for p in items]),
                          np.concatenate([p.flat_mode for p in items]))


def raycast(prims: Primitives, rd: np.ndarray, cull: bool = True
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays from the origin along unit directions rd (N, 3).

    Returns t (N,) distance in mm (inf where nothing is hit), the index (N,) of the primitive
    hit (-1 for none) and the outward unit normal (N, 3) there. Exact ray / round-cone
    intersection (after I. Quilez's closed form), the camera assumed outside every
    primitive. Candidate (ray, primitive) pairs come from bounding cones of a few spheres
    covering each primitive (`cull`; False tests every pair, for the tests); all pairs are
    then intersected in one vectorised pass.
    """
    rd = np.asarray(rd, dtype=np.float64)
    n, count = rd.shape[0], len(prims)
    t_best = np.full(n, np.inf)
    idx = np.full(n, -1, dtype=np.int64)
    normal = np.zeros((n, 3))
    if count == 0 or n == 0:
        return t_best, idx, normal
    if not cull:
        ri, pi = np.divmod(np.arange(n * count), count)
        if ri.size:
            t, nrm = _round_cone_pairs(prims, pi, rd[ri])
            np.minimum.at(t_best, ri, t)
            win = np.isfinite(t) & (t == t_best[ri])
            idx[ri[win]] = pi[win]
            normal[ri[win]] = nrm[win]
        return t_best, idx, normal
    # Candidate rays of every primitive: inside the bounding cone of one of its spheres.
    centres, rads = _bounding_spheres(prims)                     # (P, 4, 3), (P, 4)
    dist = np.linalg.norm(centres, axis=-1)
    cos_lim = np.where(dist <= rads, -2.0,
                       np.sqrt(np.clip(1.0 - (rads / np.maximum(dist, 1e-9)) ** 2, 0, 1)))
    dirs = (centres / np.maximum(dist, 1e-9)[..., None]).reshape(-1, 3)
    cand = ((dirs @ rd.T).reshape(count, 4, n) >= cos_lim[..., None] - 1e-9).any(1)
    # Front to back, so that rays already hit in front of a primitive's nearest possible
    # point skip it.
    near = (dist - rads).min(1)
    for i in np.argsort(near, kind="stable"):
        sel = np.flatnonzero(cand[i] & (t_best > near[i]))
        if sel.size == 0:
            continue
        t, nrm = _round_cone(prims.pa[i], prims.pb[i], prims.ra[i], prims.rb[i], rd[sel])
        better = t < t_best[sel]
        rows = sel[better]
        t_best[rows] = t[better]
        idx[rows] = i
        normal[rows] = nrm[better]
    return t_best, idx, normal


def _round_cone(a, b, ra, rb, rd) -> tuple[np.ndarray, np.ndarray]:
    """First intersection t (M,) (inf = miss) and normals (M, 3) of rays rd (M, 3) from
    the origin with one round cone (see `_round_cone_pairs`, the same algebra)."""
    ba = b - a
    rr = ra - rb
    m0 = ba @ ba
    m1 = -(ba @ a)
    m5 = a @ a
    m7 = b @ b
    m2 = rd @ ba
    m3 = -(rd @ a)
    m6 = -(rd @ b)
    d2 = m0 - rr * rr
    t = np.full(rd.shape[0], np.inf)
    nrm = np.zeros_like(rd)
    if d2 > 1e-9:
        k2 = d2 - m2 * m2
        k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
        k0 = d2 * m5 - m1 * m1 + m1 * rr * ra * 2.0 - m0 * ra * ra
        h = k1 * k1 - k0 * k2
        ok = (h > 0.0) & (np.abs(k2) > 1e-12)
        tb = (-np.sqrt(np.where(ok, h, 0.0)) - k1) / np.where(ok, k2, 1.0)
        y = m1 - ra * rr + tb * m2
        body = ok & (y > 0.0) & (y < d2) & (tb > 0.0)
        if body.any():
            t[body] = tb[body]
            p = tb[body, None] * rd[body]
            nb = d2 * (p - a) - ba * y[body, None]
            nrm[body] = nb / np.linalg.norm(nb, axis=-1, keepdims=True)
    for centre, rad, m_o, m_s in ((a, ra, m3, m5), (b, rb, m6, m7)):
        hc = m_o * m_o - m_s + rad * rad
        tc = -m_o - np.sqrt(np.maximum(hc, 0.0))
        better = (hc > 0.0) & (tc > 0.0) & (tc < t)
        if better.any():
            t[better] = tc[better]
            nrm[better] = (tc[better, None] * rd[better] - centre) / rad
    return t, nrm


def _bounding_spheres(prims: Primitives) -> tuple[np.ndarray, np.ndarray]:
    """Four spheres covering each round cone, centred along its axis: (P, 4, 3), (P, 4)."""
    length = np.linalg.norm(prims.pb - prims.pa, axis=-1)
    rmax = np.maximum(prims.ra, prims.rb)
    f = (np.arange(4) + 0.5) / 4.0
    centres = prims.pa[:, None] + (prims.pb - prims.pa)[:, None] * f[None, :, None]
    rads = np.repeat((0.125 * length + rmax + 1e-6)[:, None], 4, 1)
    return centres, rads


def _round_cone_pairs(prims: Primitives, pi: np.ndarray, rd: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """First intersection t (M,) (inf = miss) and normals (M, 3) of rays rd (M, 3) from the
    origin with primitives pi (M,): the body (the cone between the two tangent circles)
    and the two end spheres, nearest positive hit of the three."""
    a, b = prims.pa[pi], prims.pb[pi]
    ra, rb = prims.ra[pi], prims.rb[pi]
    ba = b - a
    rr = ra - rb
    m0 = np.einsum("ij,ij->i", ba, ba)
    m1 = -np.einsum("ij,ij->i", ba, a)
    m5 = np.einsum("ij,ij->i", a, a)
    m7 = np.einsum("ij,ij->i", b, b)
    m2 = np.einsum("ij,ij->i", rd, ba)
    m3 = -np.einsum("ij,ij->i", rd, a)
    m6 = -np.einsum("ij,ij->i", rd, b)
    d2 = m0 - rr * rr
    t = np.full(rd.shape[0], np.inf)
    nrm = np.zeros_like(rd)
    k2 = d2 - m2 * m2
    k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
    k0 = d2 * m5 - m1 * m1 + m1 * rr * ra * 2.0 - m0 * ra * ra
    h = k1 * k1 - k0 * k2
    ok = (h > 0.0) & (np.abs(k2) > 1e-12) & (d2 > 1e-9)
    tb = (-np.sqrt(np.where(ok, h, 0.0)) - k1) / np.where(ok, k2, 1.0)
    y = m1 - ra * rr + tb * m2
    body = ok & (y > 0.0) & (y < d2) & (tb > 0.0)
    if body.any():
        t[body] = tb[body]
        p = tb[body, None] * rd[body]
        nb = d2[body, None] * (p - a[body]) - ba[body] * y[body, None]
        nrm[body] = nb / np.linalg.norm(nb, axis=-1, keepdims=True)
    for centre, rad, m_o, m_s in ((a, ra, m3, m5), (b, rb, m6, m7)):
        hc = m_o * m_o - m_s + rad * rad
        tc = -m_o - np.sqrt(np.maximum(hc, 0.0))
        better = (hc > 0.0) & (tc > 0.0) & (tc < t)
        if better.any():
            t[better] = tc[better]
            nrm[better] = (tc[better, None] * rd[better] - centre[better]) / rad[better, None]
    return t, nrm


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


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
    radial = _unit(radial - (radial @ y_ax) * y_ax)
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
                q = q - _unit(q - p) * r[c + 1]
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
    fd = _unit(np.asarray(forearm_dir, dtype=np.float64))
    lat = _unit(radial - (radial @ fd) * fd)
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


# ---------------------------------------------------------------------------------------
# Crops
# ---------------------------------------------------------------------------------------


def crop_intrinsics(K: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Intrinsics of the crop: [affine; 0 0 1] @ K."""
    a = np.vstack([affine, [0.0, 0.0, 1.0]])
    return a @ K


def sample_box(uv_full: np.ndarray, rng: np.random.Generator, min_side: float = 0.0,
               margin: tuple[float, float] = (1.15, 1.6), jitter: float = 0.07
               ) -> np.ndarray:
    """Square crop box (x0, y0, x1, y1) around projected joints (21, 2): side = the
    larger extent times a random margin (at least `min_side`), centre jittered by a
    normal of `jitter` x side; fingers may leave the crop, as with a real detector."""
    lo, hi = uv_full.min(0), uv_full.max(0)
    side = max(float((hi - lo).max()) * rng.uniform(*margin), min_side)
    centre = 0.5 * (lo + hi) + np.clip(rng.normal(0.0, jitter, 2), -2.5 * jitter,
                                       2.5 * jitter) * side
    return np.array([centre[0] - side / 2, centre[1] - side / 2,
                     centre[0] + side / 2, centre[1] + side / 2])


_GRID = None


def crop_rays(K_crop: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    """(size*size, 3) unit ray directions through the crop's pixel centres, row-major."""
    global _GRID
    if _GRID is None or _GRID.shape[0] != size * size:
        v, u = np.mgrid[0:size, 0:size].astype(np.float64)
        _GRID = np.stack([u.ravel(), v.ravel(), np.ones(size * size)], -1)
    return rays_through(K_crop, _GRID[:, :2])


def rays_through(K_crop: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, 3) unit ray directions through crop pixel positions uv (M, 2)."""
    uv1 = np.concatenate([uv, np.ones((uv.shape[0], 1))], 1)
    return _unit(uv1 @ np.linalg.inv(K_crop).T)


_SUBPIXEL = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])


def _edges(depth: np.ndarray, jump: float = 4.0) -> np.ndarray:
    """(S, S) bool: pixels on a silhouette or a depth discontinuity (a step of more than
    `jump` mm to a 4-neighbour); seams between touching primitives are left alone."""
    e = np.zeros(depth.shape, bool)
    with np.errstate(invalid="ignore"):
        dv = ~(np.abs(depth[1:] - depth[:-1]) <= jump)
        dh = ~(np.abs(depth[:, 1:] - depth[:, :-1]) <= jump)
    both_bg = np.isinf(depth)
    dv &= ~(both_bg[1:] & both_bg[:-1])
    dh &= ~(both_bg[:, 1:] & both_bg[:, :-1])
    e[1:] |= dv
    e[:-1] |= dv
    e[:, 1:] |= dh
    e[:, :-1] |= dh
    return e


# ---------------------------------------------------------------------------------------
# Appearance
# ---------------------------------------------------------------------------------------

SKIN_TONES = np.array([  # RGB in [0, 1], light to dark
    [0.96, 0.80, 0.69], [0.91, 0.72, 0.60], [0.84, 0.63, 0.50], [0.74, 0.53, 0.40],
    [0.60, 0.42, 0.30], [0.46, 0.31, 0.22], [0.34, 0.23, 0.16],
])


@dataclass
class Appearance:
    """Per-frame look of the hand (shared by every camera of a frame)."""

    skin: np.ndarray           # (3,) base albedo
    palm_tint: np.ndarray      # (3,) multiplier on the palmar side
    sleeve: np.ndarray         # (3,) albedo of the sleeve
    objects: np.ndarray        # (K, 3) albedo of occluding objects
    waves: np.ndarray          # (W, 3) solid-texture wave vectors, rad/mm (hand frame)
    phases: np.ndarray         # (W,)
    amps: np.ndarray           # (W,)
    gray: bool


def sample_appearance(rng: np.random.Generator, gray: bool, n_objects: int = 0
                      ) -> Appearance:
    if gray:  # near-infrared: skin tones differ little, skin is fairly bright
        g = rng.uniform(0.5, 0.85)
        skin = np.full(3, g)
        palm = np.full(3, rng.uniform(1.0, 1.08))
        sleeve = np.full(3, rng.uniform(0.05, 0.9))
        objects = np.repeat(rng.uniform(0.1, 0.95, (n_objects, 1)), 3, 1)
    else:
        x = rng.uniform(0, len(SKIN_TONES) - 1)
        i = int(x)
        f = x - i
        skin = SKIN_TONES[i] * (1 - f) + SKIN_TONES[min(i + 1, len(SKIN_TONES) - 1)] * f
        skin = np.clip(skin * rng.uniform(0.93, 1.07, 3), 0, 1)
        palm = np.array([1.08, 1.0, 0.98]) * rng.uniform(1.0, 1.1)
        sleeve = rng.uniform(0.05, 0.95, 3)
        objects = rng.uniform(0.05, 0.95, (n_objects, 3))
    nw = 8
    wavelength = rng.uniform(15.0, 70.0, nw)
    waves = _unit(rng.normal(size=(nw, 3))) * (2 * np.pi / wavelength)[:, None]
    return Appearance(skin=skin, palm_tint=palm, sleeve=sleeve, objects=objects,
                      waves=waves, phases=rng.uniform(0, 2 * np.pi, nw),
                      amps=rng.uniform(0.004, 0.02, nw), gray=gray)


@dataclass
class Lighting:
    key_dir: np.ndarray      # (3,) unit, toward the light, camera frame
    key: np.ndarray          # (3,) colour x intensity of the key light
    ambient: np.ndarray      # (3,)
    headlight: float         # intensity of a light at the camera (IR illuminator), 0 = off
    wrap: float              # diffuse wrap (soft, subsurface-looking skin)
    spec: float              # specular strength
    shininess: float


def sample_lighting(rng: np.random.Generator, domain: str) -> Lighting:
    d = _unit(rng.normal(size=3))
    d[2] = -abs(d[2])  # toward the camera's side of the scene, mostly
    d = _unit(d + np.array([0.0, -0.4, -0.6]))
    if domain == "headset":
        head = rng.uniform(0.6, 1.0)
        key = np.full(3, rng.uniform(0.0, 0.45))
        amb = np.full(3, rng.uniform(0.05, 0.2))
    else:
        head = 0.0
        tint = np.clip(1.0 + rng.normal(0.0, 0.12, 3), 0.7, 1.3)
        key = tint * rng.uniform(0.6, 1.05)
        amb = np.clip(1.0 + rng.normal(0.0, 0.1, 3), 0.7, 1.3) * rng.uniform(0.15, 0.4)
    return Lighting(key_dir=d, key=key, ambient=amb, headlight=head,
                    wrap=rng.uniform(0.1, 0.5), spec=rng.uniform(0.04, 0.3),
                    shininess=rng.uniform(8.0, 40.0))


def shade(t: np.ndarray, idx: np.ndarray, normal: np.ndarray, rd: np.ndarray,
          prims: Primitives, hand_axes: np.ndarray, wrist: np.ndarray, look: Appearance,
          light: Lighting, depth_ref: float) -> np.ndarray:
    """Colour (N, 3) in [0, ~1.3] of hit rays (rows with idx >= 0), camera frame inputs.

    hand_axes: (3, 3) columns X, Y, Z of the hand frame in camera coordinates (Z palmar);
    wrist: (3,) mm. depth_ref: distance at which the headlight has unit intensity.
    """
    hit = idx >= 0
    out = np.zeros((rd.shape[0], 3))
    if not hit.any():
        return out
    n = normal[hit]
    d = rd[hit]
    p = t[hit, None] * d
    part = prims.part[idx[hit]]
    albedo = prims.albedo[idx[hit]].copy()
    skin = (part == SKIN) | (part == FOREARM)
    mode = prims.flat_mode[idx[hit]]
    if mode.any():
        ax = prims.flat_axis[idx[hit]]
        c = (n * ax).sum(-1)
        damp = (mode == 1) | ((mode == 2) & (c < 0)) | ((mode == 3) & (c > 0))
        n = np.where(damp[:, None], _unit(n - 0.97 * c[:, None] * ax), n)
    # Palm side lighter / pinker, and a solid texture so every camera sees the same skin.
    palmar = np.clip((n @ hand_axes[:, 2]) * 1.5 + 0.5, 0.0, 1.0)
    tint = 1.0 + palmar[:, None] * (look.palm_tint - 1.0)
    local = (p - wrist) @ hand_axes
    tex = 1.0 + (np.sin(local @ look.waves.T + look.phases) * look.amps).sum(-1)
    albedo[skin] *= tint[skin] * tex[skin, None]
    v = -d
    n = np.where(((n * v).sum(-1) < 0)[:, None], -n, n)
    ndl = n @ light.key_dir
    diff = np.clip((ndl + light.wrap) / (1 + light.wrap), 0.0, None)[:, None] * light.key
    h = _unit(light.key_dir + v)
    spec = np.clip(n @ h.T if h.ndim == 1 else (n * h).sum(-1), 0.0, None) ** light.shininess
    spec = spec[:, None] * light.key * light.spec * (ndl > 0)[:, None]
    col = albedo * (light.ambient + diff) + spec
    if light.headlight > 0:
        ndv = np.clip((n * v).sum(-1), 0.0, None)
        fall = (depth_ref / t[hit]) ** 2
        head = light.headlight * fall * ((ndv + light.wrap) / (1 + light.wrap))
        col += albedo * head[:, None] + light.spec * 0.6 * (ndv ** (light.shininess * 2)
                                                            * fall)[:, None]
    out[hit] = col
    return out


def _fractal(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        res = 2 ** (o + 2)
        small = rng.uniform(-1, 1, (res, res)).astype(np.float32)
        out += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    return out / total


def background(rng: np.random.Generator, size: int, domain: str, gray: bool | None = None
               ) -> np.ndarray:
    """(size, size, 3) float32 in [0, 1]: a procedural cluttered scene. Headset: grey and
    dim (the IR illuminator lights the near hand, not the room); source: colourful."""
    dim = domain == "headset"
    gray = dim if gray is None else gray
    if gray:
        base = np.full(3, rng.uniform(0.03, 0.45) if dim else rng.uniform(0.05, 0.95))
    else:
        base = rng.uniform(0.05, 0.95, 3)
    img = np.empty((size, size, 3), np.float32)
    img[:] = base
    # Smooth variation (walls, tables, shading) and a linear gradient.
    f = _fractal(rng, size)
    tint = np.full(3, 1.0) if gray else rng.uniform(0.3, 1.0, 3)
    img += (f[..., None] * tint * rng.uniform(0.05, 0.35)).astype(np.float32)
    gx, gy = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size))
    g = (gx * rng.normal() + gy * rng.normal()) * rng.uniform(0.0, 0.15)
    img += g[..., None].astype(np.float32)
    # Clutter: polygons, discs, bars, in random colours, then out-of-focus blur.
    for _ in range(rng.integers(0, 14)):
        col = (np.full(3, rng.uniform(0, 1)) if gray else rng.uniform(0, 1, 3))
        if gray:
            col = col * rng.uniform(0.3, 1.0) + base * 0.5
        col = tuple(float(c) for c in col)
        kind = rng.integers(0, 4)
        c = rng.uniform(-0.2, 1.2, 2) * size
        s = rng.uniform(0.05, 0.6) * size
        if kind == 0:
            ang = rng.uniform(0, 2 * np.pi) + np.array([0, 0.5 * np.pi, np.pi, 1.5 * np.pi])
            ang += rng.normal(0, 0.2, 4)
            pts = (c + s * np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(0.4, 1, (4, 1)))
            cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], col, cv2.LINE_AA, 4)
        elif kind == 1:
            cv2.circle(img, tuple(np.round(c * 16).astype(int)), int(s * 8), col, -1,
                       cv2.LINE_AA, 4)
        elif kind == 2:
            e = c + rng.normal(0, 1, 2) * s
            cv2.line(img, tuple(np.round(c * 16).astype(int)), tuple(np.round(e * 16).astype(int)),
                     col, max(1, int(rng.uniform(1, 0.15 * size))), cv2.LINE_AA, 4)
        else:  # stripes / texture patch
            period = rng.uniform(3, 20)
            ang = rng.uniform(0, np.pi)
            wave = 0.5 + 0.5 * np.sign(np.sin((gx * np.cos(ang) + gy * np.sin(ang))
                                               * size / period))
            mask = (((gx * size / 2 - c[0] + size / 2) ** 2 + (gy * size / 2 - c[1] + size / 2)
                     ** 2) < s * s)
            w = (wave * mask * rng.uniform(0.1, 0.4))[..., None].astype(np.float32)
            img = img * (1 - w) + np.asarray(col, np.float32) * w
    sigma = rng.uniform(0.0, 2.5)
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.clip(img, 0.0, 1.0)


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


# ---------------------------------------------------------------------------------------
# One view of a scene
# ---------------------------------------------------------------------------------------


@dataclass
class Scene:
    """Everything about one frame that every camera shares, in world (headset) coordinates."""

    joints: np.ndarray        # (21, 3) mm
    radii: np.ndarray         # (21,) mm flesh radius per joint
    side: str                 # 'right' / 'left'
    prims: Primitives         # hand (+ objects), albedo set
    look: Appearance
    scale: float              # subject size (reference bone / template)


@dataclass
class View:
    """One rendered crop with its labels (see docs/data.md for each field)."""

    image: np.ndarray         # (128, 128) uint8 gray or (128, 128, 3) RGB
    joints_cam: np.ndarray    # (21, 3) mm, camera frame
    uv: np.ndarray            # (21, 2) crop px
    uv_full: np.ndarray       # (21, 2) full-image px
    box: np.ndarray           # (4,) x0, y0, x1, y1 full-image px
    crop_affine: np.ndarray   # (2, 3)
    K: np.ndarray             # (3, 3) full-image intrinsics
    extrinsic: np.ndarray     # (3, 4) world -> camera
    visible: np.ndarray       # (21,) bool: inside the crop and not occluded
    occluded: np.ndarray      # (21,) bool: hidden by the surface (wherever it projects)
    depth: np.ndarray         # (128, 128) float32 mm along the ray (inf = background)


def render_view(scene: Scene, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                image_size: tuple[int, int], domain: str, rng: np.random.Generator,
                size: int = INPUT_SIZE, box: np.ndarray | None = None) -> View:
    """Render the crop of `scene` seen by a camera (x_cam = R x_world + t, intrinsics K,
    full image (width, height)), with a random box, lighting, background and sensor."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    joints = scene.joints @ R.T + t
    prims = scene.prims.transform(R, t)
    uv_full = joints[:, :2] / joints[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    if box is None:
        hand_px = K[0, 0] * 95.0 * scene.scale / max(float(np.median(joints[:, 2])), 1.0)
        box = sample_box(uv_full, rng, min_side=hand_px)
    affine = crop_affine(box, size)
    K_crop = crop_intrinsics(K, affine)
    rd = crop_rays(K_crop, size)
    t_hit, idx, normal = raycast(prims, rd)
    axes = hand_frame(joints, scene.side)
    light = sample_lighting(rng, domain)
    depth_ref = float(np.median(joints[:, 2]))
    col = shade(t_hit, idx, normal, rd, prims, axes, joints[0], scene.look, light, depth_ref)
    bg = background(rng, size, domain, gray=scene.look.gray)
    hit = (idx >= 0).reshape(size, size)
    img = bg.copy()
    img[hit] = col.reshape(size, size, 3)[hit].astype(np.float32)
    # Anti-aliasing: 4 sub-pixel rays on silhouette and occlusion edges.
    edge = _edges(t_hit.reshape(size, size))
    if edge.any():
        ev, eu = np.nonzero(edge)
        sub = (np.stack([eu, ev], -1)[:, None, :] + _SUBPIXEL[None]).reshape(-1, 2)
        rs = rays_through(K_crop, sub)
        ts, ids, ns = raycast(prims, rs)
        cs = shade(ts, ids, ns, rs, prims, axes, joints[0], scene.look, light, depth_ref)
        cs = np.where((ids >= 0)[:, None], cs, np.repeat(bg[ev, eu], 4, 0))
        img[ev, eu] = cs.reshape(-1, 4, 3).mean(1).astype(np.float32)
    sensor = sample_sensor(rng, domain)
    out = apply_sensor(img, sensor, scale=float(affine[0, 0]), rng=rng,
                       gray=scene.look.gray)
    # Crop pixels outside the full image are padding: black.
    inv = cv2.invertAffineTransform(affine)
    grid = np.arange(size, dtype=np.float64)
    fu = inv[0, 0] * grid + inv[0, 2]
    fv = inv[1, 1] * grid + inv[1, 2]
    outside = ((fv < -0.5) | (fv > image_size[1] - 0.5))[:, None] | \
              ((fu < -0.5) | (fu > image_size[0] - 0.5))[None, :]
    out[outside] = 0
    uv = apply_affine(affine, uv_full)
    occl = occlusion(prims, joints, scene.radii)
    in_crop = np.all((uv >= -0.5) & (uv <= size - 0.5), -1)
    in_image = np.all((uv_full >= -0.5) & (uv_full <= np.asarray(image_size) - 0.5), -1)
    return View(image=out, joints_cam=joints, uv=uv, uv_full=uv_full, box=np.asarray(box),
                crop_affine=affine, K=np.asarray(K, dtype=np.float64),
                extrinsic=np.concatenate([R, t[:, None]], 1),
                visible=in_crop & in_image & ~occl, occluded=occl,
                depth=t_hit.reshape(size, size).astype(np.float32))
