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

Modules: `raycast` (round cones, the ray cast), `hand_surface` (the hand's primitives,
occlusion), `crops` (the box, crop intrinsics and rays), `shading` (appearance, lighting),
`backgrounds`, `sensor`; this module puts them together for one view (`render_view`).

Conventions: camera frame x right, y down, z forward, mm; pixel-centre coordinates; the
crop affine maps full-image px to crop px (`crop_affine`). All numpy, vectorised over rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from handpose.crop import INPUT_SIZE, apply_affine
from handpose.crop import box_to_affine as crop_affine

from .backgrounds import background
from .crops import crop_intrinsics, crop_rays, rays_through, sample_box
from .hand_model import hand_frame
from .hand_surface import occlusion
from .raycast import Primitives, raycast
from .sensor import apply_sensor, sample_sensor
from .shading import Appearance, sample_lighting, shade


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
