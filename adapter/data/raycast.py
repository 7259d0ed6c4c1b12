"""Round cones and the exact ray cast against them: the renderer's geometry.

A *round cone* is a tapered capsule: two spheres (pa, ra), (pb, rb) and the cone tangent to
both. The hand surface (`hand_surface`) and the occluding objects (`scenes`) are unions of
them; `raycast` returns the nearest hit of each camera ray from the origin, so occlusion
is real. Camera frame x right, y down, z forward, mm. All numpy, vectorised over rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Part ids of primitives (for albedo and for the tests).
SKIN, FOREARM, SLEEVE, OBJECT = 0, 2, 3, 4


def unit(v: np.ndarray) -> np.ndarray:
    """Vectors (..., 3) scaled to unit length (zero vectors stay zero)."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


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

    def transform(self, R: np.ndarray, t: np.ndarray) -> Primitives:
        """Rigid transform x -> R x + t of every primitive."""
        return Primitives(self.pa @ R.T + t, self.pb @ R.T + t, self.ra, self.rb,
                          self.part, self.albedo, self.flat_axis @ R.T, self.flat_mode)

    def __len__(self) -> int:
        return len(self.ra)

    @staticmethod
    def concat(items: list[Primitives]) -> Primitives:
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
    primitive. With `cull`, a primitive is intersected only with the rays inside the
    bounding cone of one of a few spheres covering it, front to back, skipping rays already
    hit in front of its nearest possible point; cull=False intersects every ray with every
    primitive (few rays, e.g. one per joint, and the tests).
    """
    rd = np.asarray(rd, dtype=np.float64)
    n, count = rd.shape[0], len(prims)
    t_best = np.full(n, np.inf)
    idx = np.full(n, -1, dtype=np.int64)
    normal = np.zeros((n, 3))
    if count == 0 or n == 0:
        return t_best, idx, normal
    if cull:
        centres, rads = _bounding_spheres(prims)                     # (P, 4, 3), (P, 4)
        dist = np.linalg.norm(centres, axis=-1)
        cos_lim = np.where(dist <= rads, -2.0,
                           np.sqrt(np.clip(1.0 - (rads / np.maximum(dist, 1e-9)) ** 2, 0, 1)))
        dirs = (centres / np.maximum(dist, 1e-9)[..., None]).reshape(-1, 3)
        cand = ((dirs @ rd.T).reshape(count, 4, n) >= cos_lim[..., None] - 1e-9).any(1)
        near = (dist - rads).min(1)
        order = np.argsort(near, kind="stable")
    else:
        order = range(count)
    every = np.arange(n)
    for i in order:
        sel = np.flatnonzero(cand[i] & (t_best > near[i])) if cull else every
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
    the origin with one round cone (spheres (a, ra), (b, rb)): the body, the cone between
    the two tangent circles, and the two end spheres, nearest positive hit of the three."""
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
