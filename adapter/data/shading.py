"""How the hand looks: per-frame skin (albedo, palm tint, a solid texture in hand coordinates,
so all cameras of a frame see the same skin), lighting, and the shading of ray hits.

Lambert (with wrap for soft skin) plus Blinn-Phong specular, a key light and an ambient
term, or a near-infrared "headlight" at the camera with 1/d^2 falloff (headset cameras).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import FOREARM, SKIN, Primitives, unit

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
    waves = unit(rng.normal(size=(nw, 3))) * (2 * np.pi / wavelength)[:, None]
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
    d = unit(rng.normal(size=3))
    d[2] = -abs(d[2])  # toward the camera's side of the scene, mostly
    d = unit(d + np.array([0.0, -0.4, -0.6]))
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
        n = np.where(damp[:, None], unit(n - 0.97 * c[:, None] * ax), n)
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
    h = unit(light.key_dir + v)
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
