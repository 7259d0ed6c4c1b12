"""Network input conventions shared by training and serving (DESIGN.md, "Network input").

A hand crop is RGB, INPUT_SIZE x INPUT_SIZE, float32 in [-0.5, 0.5] (pixel / 255 - 0.5);
heatmaps are HEATMAP_SIZE x HEATMAP_SIZE. Pixel coordinates use the pixel-centre
convention: pixel (u, v) covers [u - 0.5, u + 0.5].
"""

from __future__ import annotations

import numpy as np

INPUT_SIZE = 128
HEATMAP_SIZE = 32
NORMALISATION = {"scale": 1.0 / 255.0, "offset": -0.5}  # x = pixel * scale + offset
# The frames a crop's 3D joints can be expressed in: the camera's, or the crop's ray frame
# (`crop_ray_rotation`).
LABEL_FRAMES = ("camera", "ray")


def normalise_image(image: np.ndarray) -> np.ndarray:
    """uint8 crop (H, W, 3) RGB or (H, W) gray -> float32 (3, H, W) in [-0.5, 0.5].

    Grayscale is replicated to three channels (headset cameras are monochrome).
    Batched: (..., H, W[, 3]) -> (..., 3, H, W).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    if image.ndim >= 3 and image.shape[-1] == 3:
        rgb = image
    elif image.ndim >= 2:
        rgb = np.repeat(image[..., None], 3, axis=-1)
    else:
        raise ValueError(f"expected (H, W) or (H, W, 3), got shape {image.shape}")
    x = rgb.astype(np.float32) * np.float32(NORMALISATION["scale"]) + np.float32(NORMALISATION["offset"])
    return np.moveaxis(x, -1, -3)


def crop_to_heatmap(uv: np.ndarray, input_size: int = INPUT_SIZE,
                    heatmap_size: int = HEATMAP_SIZE) -> np.ndarray:
    """Crop pixel coordinates (..., 2) -> heatmap cell coordinates (..., 2)."""
    s = input_size / heatmap_size
    return (np.asarray(uv, dtype=np.float64) + 0.5) / s - 0.5


def heatmap_to_crop(cells: np.ndarray, input_size: int = INPUT_SIZE,
                    heatmap_size: int = HEATMAP_SIZE) -> np.ndarray:
    """Heatmap cell coordinates (..., 2) -> crop pixel coordinates (..., 2)."""
    s = input_size / heatmap_size
    return (np.asarray(cells, dtype=np.float64) + 0.5) * s - 0.5


def square_box(points: np.ndarray, margin: float) -> np.ndarray:
    """A square box (x0, y0, x1, y1) in px centred on the extent of 2D points (N, 2), with
    side = margin x the larger extent (the reference pipeline's hand box at margin 1.5). A
    box's own square: its two corners as the points, `square_box(np.reshape(box, (2, 2)), m)`."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(0), points.max(0)
    centre, side = (lo + hi) / 2.0, max(float((hi - lo).max()) * margin, 1.0)
    return np.concatenate([centre - side / 2.0, centre + side / 2.0])


def box_to_affine(box: np.ndarray, size: int = INPUT_SIZE) -> np.ndarray:
    """2x3 affine mapping full-image px into a size x size crop of `box` (x0, y0, x1, y1).

    Pixel-centre convention: the box's edges map to the crop's edges (-0.5, size - 0.5).
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"empty box {box}")
    sx, sy = size / (x1 - x0), size / (y1 - y0)
    return np.array([[sx, 0.0, -0.5 - x0 * sx], [0.0, sy, -0.5 - y0 * sy]])


def apply_affine(affine: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Apply a 2x3 affine (..., 2, 3) to points (..., N, 2)."""
    affine = np.asarray(affine, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    return uv @ np.swapaxes(affine[..., :, :2], -1, -2) + affine[..., None, :, 2]


def invert_affine(affine: np.ndarray) -> np.ndarray:
    """Inverse of a 2x3 affine (crop px -> full-image px for a crop transform)."""
    affine = np.asarray(affine, dtype=np.float64)
    a_inv = np.linalg.inv(affine[..., :, :2])
    return np.concatenate([a_inv, -(a_inv @ affine[..., :, 2:])], -1)


def crop_to_full(uv_crop: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Crop px (..., N, 2) -> full-image px, inverting each sample's full -> crop affine
    (..., 2, 3). Epipolar geometry lives in the full image, never in the crop."""
    return apply_affine(invert_affine(affine), uv_crop)


def crop_image(image: np.ndarray, box: np.ndarray, size: int = INPUT_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Cut and resize the box of an image (H, W[, C]) uint8 to size x size (bilinear,
    black outside the image). Returns (crop, affine full -> crop)."""
    import cv2  # local: keeps `import handpose` light for callers that never crop

    affine = box_to_affine(box, size)
    crop = cv2.warpAffine(np.ascontiguousarray(image), affine, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return crop, affine


def full_image_box(height: int, width: int) -> np.ndarray:
    """The box (x0, y0, x1, y1) px used when a caller gives none: the centred square of side
    max(height, width), so the whole image is inside the crop (padded black, never
    stretched). The service and the adapter's folder-of-pairs loader share this rule, so a
    job adapts on the same crops that serving sees."""
    side = float(max(height, width))
    # Pixel-centre convention: the image spans [-0.5, width - 0.5] x [-0.5, height - 0.5],
    # so a crop-sized image maps onto the crop pixel for pixel (no half-pixel resampling).
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    return np.array([cx - side / 2.0, cy - side / 2.0, cx + side / 2.0, cy + side / 2.0])


def crop_ray_rotation(K: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The rotation from a camera's frame to its crop's ray frame: the virtual camera that
    looks straight through the crop's centre. K (..., 3, 3) the full image's intrinsics;
    box (..., 4) the crop's (x0, y0, x1, y1) in full-image px. Returns R (..., 3, 3) with
    R @ ray = +z for the crop-centre ray, the smallest such rotation (its axis is
    perpendicular to both, so the image's up stays up for a crop on either axis).

    Why it matters: a crop shows the hand as seen along its ray, not along the optical axis;
    a hand at the edge of a wide camera (the headsets' are 104 deg across) is seen about 45
    deg off axis, and the crop alone cannot say by how much. Joints in the ray frame are what
    the crop determines; x_cam = R.T @ x_ray takes them back (`ray_to_camera`).
    Mirroring commutes with it: with M = diag(-1, 1, 1), the mirrored crop's rotation is
    M R M, so a left hand's x can be negated before or after.
    """
    K = np.asarray(K, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    centre = np.stack([(box[..., 0] + box[..., 2]) / 2.0, (box[..., 1] + box[..., 3]) / 2.0,
                       np.ones(box.shape[:-1])], -1)
    ray = np.einsum("...ij,...j->...i", np.linalg.inv(K), centre)
    ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    # Rodrigues for the rotation taking unit r to z: v = r x z, R = I + [v]x + [v]x^2 / (1 + r.z);
    # a camera ray has r.z > 0, so the denominator stays above 1.
    x, y, z = ray[..., 0], ray[..., 1], ray[..., 2]
    zero = np.zeros_like(x)
    vx = np.stack([np.stack([zero, zero, -x], -1), np.stack([zero, zero, -y], -1),
                   np.stack([x, y, zero], -1)], -2)  # [v]x for v = (y, -x, 0)
    return np.eye(3) + vx + vx @ vx / (1.0 + z)[..., None, None]


def ray_to_camera(joints: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Joints (..., 21, 3) in a crop's ray frame -> the camera frame, with that crop's
    `crop_ray_rotation` (..., 3, 3) (rows: J_cam = J_ray @ R)."""
    return np.asarray(joints) @ np.asarray(rotation)


def camera_to_ray(joints: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The inverse of `ray_to_camera`: J_ray = J_cam @ R.T."""
    return np.asarray(joints) @ np.swapaxes(np.asarray(rotation), -1, -2)
