"""The real multi-camera capture of ../shared/data (real_pairs + multiview_real): unlabeled
synchronised pairs of real RealSense colour cameras, and a multi-view 3D reference.

Layout (see both READMEs): `<shared>/data/real_pairs/<serial>/color_NNNNNN.jpg` (640x480,
frames 0-99 of four cameras) and `<shared>/data/multiview_real/mediapipe_4cams.npz`
(intrinsics K, calibrated relative rotations pair_a_b_R with x_b = R @ x_a, MediaPipe Hands'
2D image landmarks and 3D world landmarks per camera and frame, det_mask).

Two separate things come out of it, never mixed:
- `RealPairDataset`: the unlabeled pairs of one camera pair, cropped around a hand box made
  from MediaPipe's 2D landmarks of that camera and frame. That box is a hand detector's
  output (the product has no detector of its own), not a label: no reference, no rotation,
  no 3D is read for it, and its items carry none (image1, image2, frame, name, cam1, cam2,
  side, mirrored: the keys of adapter.data.datasets.FolderPairDataset).
  `export_pair_folder` writes those crops as a plain folder of pairs (view1/NAME.png,
  view2/NAME.png) that `python -m adapter adapt --data FOLDER` opens as it is.
- `triangulated_reference`: 3D joints from MediaPipe's 2D over the four calibrated cameras
  (camera centres recovered from the 2D with the calibrated rotations, DLT, worst views
  dropped). It is MediaPipe's own 2D, so it flatters MediaPipe: a method whose 2D errors
  agree with MediaPipe's is rewarded for it. It is for evaluation only.

Joint order: MediaPipe's order is this project's (0 wrist, then four points per finger,
thumb first); its first thumb point is named CMC, this project's thumb root is the same
point (hand_model: "thumb root (CMC region)"), so no reordering is needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from torch.utils.data import Dataset

from adapter.data.datasets import DataError, read_image, to_tensor
from adapter.paths import shared_dir
from handpose.crop import INPUT_SIZE, box_to_affine, crop_image, square_box
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM, REFERENCE_BONE

NPZ_NAME = "mediapipe_4cams.npz"
# Crops are cut like the generator's (render.sample_box: the 2D joints' larger extent times
# a margin drawn from 1.15-1.6): here the middle of that range, around the detector's 2D.
BOX_MARGIN = 1.375
SIDE = "right"  # the README: one right hand, so nothing is mirrored


def images_dir() -> Path:
    """<shared>/data/real_pairs (the JPEGs)."""
    return shared_dir() / "data" / "real_pairs"


def capture_npz() -> Path:
    """<shared>/data/multiview_real/mediapipe_4cams.npz (calibration + MediaPipe)."""
    return shared_dir() / "data" / "multiview_real" / NPZ_NAME


@dataclass(frozen=True)
class Capture:
    """What the capture's npz says per camera c (C of them) and frame f (F of them).

    cams (C,) serials; K (C, 3, 3) intrinsics; size_wh (width, height) px; det_mask (C, F)
    MediaPipe found and kept the hand; uv (C, F, 21, 2) MediaPipe's 2D landmarks in
    full-image px (NaN where not detected); rotations (C, 3, 3) calibrated, camera 0 to
    camera c (x_c = R_c @ x_0), None when the file has no calibration; path: the npz."""

    cams: tuple[str, ...]
    K: np.ndarray
    size_wh: tuple[int, int]
    det_mask: np.ndarray
    uv: np.ndarray
    rotations: np.ndarray | None
    path: Path

    def camera(self, cam: int | str) -> int:
        """Index of a camera given by index (int) or serial (str)."""
        if isinstance(cam, str):
            if cam in self.cams:
                return self.cams.index(cam)
            if not (cam.isdigit() and int(cam) < len(self.cams)):
                raise DataError(f"camera {cam!r} not in {self.path} (cameras {list(self.cams)})")
        c = int(cam)
        if not 0 <= c < len(self.cams):
            raise DataError(f"camera index {c} out of range 0-{len(self.cams) - 1} in {self.path}")
        return c

    def require_calibration(self) -> None:
        if self.rotations is None:
            raise DataError(f"{self.path} has no calibrated rotations (pair_0_c_R): needed for the reference")

    def pair_rotation(self, a: int, b: int) -> np.ndarray:
        """Calibrated R of the pair (a, b): x_b = R @ x_a. (3, 3)"""
        self.require_calibration()
        return self.rotations[b] @ self.rotations[a].T


_NPZ_KEYS = ("cams", "K", "image_size_wh", "det_mask", "img_landmarks_norm", "pairs")


def load_capture(path: str | Path | None = None) -> Capture:
    """Read the capture's npz (default `capture_npz()`), checked; DataError naming the file
    and the key otherwise. Reads the 2D landmarks, intrinsics and, where present, the
    calibrated rotations; never the 3D world landmarks (`mediapipe_world` does)."""
    path = Path(path) if path is not None else capture_npz()
    if not path.is_file():
        raise DataError(f"capture file missing: {path} (see ../shared/data/multiview_real/README.md)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _NPZ_KEYS if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing keys {missing}")
            cams = tuple(str(c) for c in z["cams"])
            n = len(cams)
            # Camera c's rotation from camera 0 via the pair (0, c); the calibration's pairs
            # close exactly (checked below), so any spanning set gives the same rotations.
            # Optional: the unlabeled pairs need none of it, only the reference does.
            names = [f"pair_0_{c}_R" for c in range(1, n)]
            have_r = all(k in z.files for k in names)
            rots = [np.eye(3)] + [np.asarray(z[k], dtype=np.float64) for k in names] if have_r else None
            pair_r = {(int(a), int(b)): np.asarray(z[f"pair_{int(a)}_{int(b)}_R"], dtype=np.float64)
                      for a, b in z["pairs"] if f"pair_{int(a)}_{int(b)}_R" in z.files} if have_r else {}
            K = np.asarray(z["K"], dtype=np.float64)
            w, h = (int(v) for v in z["image_size_wh"])
            det = np.asarray(z["det_mask"], dtype=bool)
            lm = np.asarray(z["img_landmarks_norm"], dtype=np.float64)
    except DataError:
        raise
    except KeyError as exc:
        raise DataError(f"{path}: missing key {exc}") from exc
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, EOFError ...
        raise DataError(f"corrupt capture file: {path} ({exc})") from exc
    if K.shape != (n, 3, 3) or det.shape[0] != n or lm.shape != det.shape + (21, 3):
        raise DataError(f"{path}: K {K.shape}, det_mask {det.shape}, img_landmarks_norm {lm.shape} "
                        f"do not match {n} cameras")
    rotations = np.stack(rots) if rots is not None else None
    for (a, b), r in pair_r.items():
        gap = np.linalg.norm(r - rotations[b] @ rotations[a].T)
        if gap > 1e-6:
            raise DataError(f"{path}: pair_{a}_{b}_R disagrees with pairs (0, {a}), (0, {b}) by {gap:.2e}")
    uv = lm[..., :2] * np.array([w, h], dtype=np.float64)
    uv[~det] = np.nan
    return Capture(cams, K, (w, h), det, uv, rotations, path)


# --------------------------------------------------------------------- unlabeled pairs


def detector_boxes(capture: Capture, cam: int, margin: float = BOX_MARGIN) -> np.ndarray:
    """Square hand boxes (F, 4) x0, y0, x1, y1 px of one camera from MediaPipe's 2D
    landmarks (a detector's output); NaN rows where it found no hand."""
    boxes = np.full((capture.uv.shape[1], 4), np.nan)
    for f in np.flatnonzero(capture.det_mask[cam]):
        boxes[f] = square_box(capture.uv[cam, f], margin)
    return boxes


def image_path(root: Path, serial: str, frame: int) -> Path:
    return Path(root) / serial / f"color_{frame:06d}.jpg"


def available_frames(capture: Capture, root: str | Path, cam: int) -> np.ndarray:
    """Frames of camera `cam` with a detected hand and a JPEG on disk, sorted. (N,) int"""
    frames = np.flatnonzero(capture.det_mask[cam])
    return np.array([f for f in frames if image_path(Path(root), capture.cams[cam], int(f)).is_file()],
                    dtype=np.int64)


def crop_frame(capture: Capture, root: str | Path, cam: int, frame: int,
               margin: float = BOX_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """The hand crop (128, 128, 3) uint8 RGB of one camera and frame, and its affine
    full-image px -> crop px (2, 3)."""
    if not capture.det_mask[cam, frame]:
        raise DataError(f"no detector box for camera {capture.cams[cam]} frame {frame}")
    path = image_path(Path(root), capture.cams[cam], frame)
    img = read_image(path, gray_ok=False)
    if img.ndim != 2 and img.shape[:2] != (capture.size_wh[1], capture.size_wh[0]):
        raise DataError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the capture's cameras are "
                        f"{capture.size_wh[0]}x{capture.size_wh[1]}")
    box = square_box(capture.uv[cam, frame], margin)
    return crop_image(img, box, INPUT_SIZE)


class RealPairDataset(Dataset):
    """The unlabeled pairs of cameras (cam1, cam2) of the capture: the frames where the
    detector found the hand in both views and both JPEGs exist.

    root: the images folder (default `images_dir()`); capture: a `Capture` or its npz path.
    Item: image1, image2 (3, 128, 128) float32 in [-0.5, 0.5], frame (capture frame
    number), name ('NNNNNN'), cam1, cam2 (serials), side 'right', mirrored False. No label,
    reference, rotation or 3D key exists in the items. `frames`, `affines1`, `affines2`
    ((N, 2, 3) full -> crop px, from the detector's boxes) are attributes for evaluation.
    """

    def __init__(self, cam1: int | str, cam2: int | str, root: str | Path | None = None,
                 capture: Capture | str | Path | None = None, margin: float = BOX_MARGIN,
                 limit: int = 0):
        self.capture = capture if isinstance(capture, Capture) else load_capture(capture)
        self.root = Path(root) if root is not None else images_dir()
        if not self.root.is_dir():
            raise DataError(f"images folder missing: {self.root} (see ../shared/data/real_pairs/README.md)")
        self.c1, self.c2 = self.capture.camera(cam1), self.capture.camera(cam2)
        if self.c1 == self.c2:
            raise DataError(f"a pair needs two cameras, got {self.capture.cams[self.c1]} twice")
        frames = np.intersect1d(available_frames(self.capture, self.root, self.c1),
                                available_frames(self.capture, self.root, self.c2))
        if limit:
            frames = frames[:limit]
        if len(frames) == 0:
            raise DataError(f"no frame with a hand in both {self.capture.cams[self.c1]} and "
                            f"{self.capture.cams[self.c2]} under {self.root}")
        self.frames = frames
        self.margin = margin
        b1, b2 = detector_boxes(self.capture, self.c1, margin), detector_boxes(self.capture, self.c2, margin)
        self.affines1 = np.stack([box_to_affine(b1[f]) for f in frames])
        self.affines2 = np.stack([box_to_affine(b2[f]) for f in frames])

    def __len__(self) -> int:
        return len(self.frames)

    def crops(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The two uint8 crops (128, 128, 3) of pair i."""
        f = int(self.frames[i])
        return (crop_frame(self.capture, self.root, self.c1, f, self.margin)[0],
                crop_frame(self.capture, self.root, self.c2, f, self.margin)[0])

    def __getitem__(self, i: int) -> dict:
        im1, im2 = self.crops(i)
        f = int(self.frames[i])
        return {"image1": to_tensor(im1), "image2": to_tensor(im2), "frame": f, "name": f"{f:06d}",
                "cam1": self.capture.cams[self.c1], "cam2": self.capture.cams[self.c2],
                "side": SIDE, "mirrored": False}


def export_pair_folder(ds: RealPairDataset, out: str | Path) -> Path:
    """Write the pairs' crops as a plain folder of pairs, out/view1/NNNNNN.png beside
    out/view2/NNNNNN.png (lossless), the layout FolderPairDataset and
    `python -m adapter adapt --data out` read. Existing identical files are kept. Returns out."""
    out = Path(out)
    for v in ("view1", "view2"):
        (out / v).mkdir(parents=True, exist_ok=True)
    for i in range(len(ds)):
        for v, im in zip(("view1", "view2"), ds.crops(i)):
            path = out / v / f"{int(ds.frames[i]):06d}.png"
            if not path.is_file():
                tmp = path.with_suffix(".tmp.png")
                if not cv2.imwrite(str(tmp), cv2.cvtColor(im, cv2.COLOR_RGB2BGR)):
                    raise DataError(f"cannot write {tmp}")
                tmp.replace(path)
    return out


# --------------------------------------------------------------------- the 3D reference


def _bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit rays (..., 3) in the camera frame through pixels uv (..., 2)."""
    x = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def camera_centres(capture: Capture, iters: int = 20) -> np.ndarray:
    """Camera centres (C, 3) in camera 0's frame, up to one global scale (mean distance from
    camera 0 = 1), from MediaPipe's 2D with the calibrated rotations (the npz has none).

    Every pair's 2D correspondences give one linear coplanarity equation
    (d_a x d_b) . (C_b - C_a) = 0 with d the rays in camera 0's axes; C_0 = 0, solved by
    SVD with Cauchy-reweighted rows; the sign puts the hand in front of the cameras."""
    capture.require_calibration()
    n = len(capture.cams)
    rays = np.stack([_bearings(np.nan_to_num(capture.uv[c]), capture.K[c]) @ capture.rotations[c]
                     for c in range(n)])  # (C, F, 21, 3) rows in camera 0's axes: R_c^T d
    rows = []
    for a in range(n):
        for b in range(a + 1, n):
            ok = capture.det_mask[a] & capture.det_mask[b]
            m = np.cross(rays[a, ok], rays[b, ok]).reshape(-1, 3)
            row = np.zeros((len(m), 3 * n))
            row[:, 3 * b:3 * b + 3] += m
            row[:, 3 * a:3 * a + 3] -= m
            rows.append(row)
    a_mat = np.concatenate(rows)[:, 3:]  # C_0 = 0
    w = np.ones(len(a_mat))
    for _ in range(iters):
        x = np.linalg.svd(a_mat * w[:, None], full_matrices=False)[2][-1]
        r = a_mat @ x
        s = max(1.4826 * float(np.median(np.abs(r))), 1e-12) * 2.0
        w = 1.0 / np.sqrt(1.0 + (r / s) ** 2)  # sqrt: weights on rows of a least-squares fit
    centres = np.vstack([np.zeros(3), x.reshape(n - 1, 3)])
    centres /= np.mean(np.linalg.norm(centres[1:], axis=-1))
    pts, _, _ = triangulate(capture, centres)
    depth = np.stack([((pts - centres[c]) @ capture.rotations[c].T)[..., 2] for c in range(n)])
    if np.nanmedian(depth) < 0:  # the mirrored solution puts the hand behind every camera
        centres = -centres
    return centres


def triangulate(capture: Capture, centres: np.ndarray, max_px: float = 15.0,
                min_views: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DLT triangulation of every frame's 21 MediaPipe 2D landmarks over the cameras that
    detected the hand; while a point seen by more than `min_views` cameras reprojects worse
    than `max_px` in one, that worst view is dropped and the point re-triangulated.

    centres: (C, 3) in camera 0's frame. Returns points (F, 21, 3) in camera 0's frame (unit
    of `centres`; NaN where fewer than min_views views remain), the reprojection error
    (C, F, 21) px (NaN for views not used) and the views used (C, F, 21) bool."""
    capture.require_calibration()
    n, f = capture.det_mask.shape
    proj = np.stack([np.hstack([capture.rotations[c], -(capture.rotations[c] @ centres[c])[:, None]])
                     for c in range(n)])  # (C, 3, 4) normalised-coordinate cameras
    xn = np.stack([np.concatenate([np.nan_to_num(capture.uv[c]), np.ones((f, 21, 1))], -1)
                   @ np.linalg.inv(capture.K[c]).T for c in range(n)])  # (C, F, 21, 3)
    used = np.broadcast_to(capture.det_mask[:, :, None], (n, f, 21)).copy()
    for _ in range(n):
        rows = np.concatenate([xn[..., :1, None] * proj[:, None, None, 2:3] - proj[:, None, None, 0:1],
                               xn[..., 1:2, None] * proj[:, None, None, 2:3] - proj[:, None, None, 1:2]],
                              -2)  # (C, F, 21, 2, 4)
        rows = rows * used[..., None, None]
        a_mat = np.moveaxis(rows, 0, 2).reshape(f, 21, 2 * n, 4)
        enough = used.sum(0) >= min_views
        hom = np.linalg.svd(a_mat)[2][..., -1, :]
        pts = hom[..., :3] / np.where(np.abs(hom[..., 3:]) > 1e-12, hom[..., 3:], np.nan)
        pts[~enough] = np.nan
        err = np.full((n, f, 21), np.nan)
        for c in range(n):
            cam = (pts - centres[c]) @ capture.rotations[c].T @ capture.K[c].T
            uv = cam[..., :2] / cam[..., 2:]
            err[c] = np.where(used[c], np.linalg.norm(uv - capture.uv[c], axis=-1), np.nan)
        worst = np.nanargmax(np.where(np.isnan(err), -1.0, err), axis=0)  # (F, 21)
        bad = (np.nanmax(np.where(np.isnan(err), -1.0, err), axis=0) > max_px) & (used.sum(0) > min_views)
        if not bad.any():
            break
        fi, ji = np.nonzero(bad)
        used[worst[fi, ji], fi, ji] = False
    return pts, err, used


@dataclass(frozen=True)
class Reference:
    """The triangulated reference. joints (C, F, 21, 3) mm in each camera's frame, NaN
    where a frame has no full reference; valid (F,) every joint triangulated from >= 2
    views; reprojection_px (C, F, 21); views (F, 21) how many views each point used; scale:
    mm per unit of `centres` (the global scale is not observable from the data: it is set so
    that the median wrist -> middle-MCP bone is `bone_mm`); centres (C, 3) mm in camera 0."""

    joints: np.ndarray
    valid: np.ndarray
    reprojection_px: np.ndarray
    views: np.ndarray
    scale: float
    bone_mm: float
    centres: np.ndarray

    def summary(self) -> dict:
        e = self.reprojection_px[np.isfinite(self.reprojection_px)]
        return {"frames_valid": int(self.valid.sum()), "frames": int(len(self.valid)),
                "reprojection_px_median": float(np.median(e)), "reprojection_px_p90": float(np.percentile(e, 90)),
                "mean_views_per_point": float(self.views[self.valid].mean()),
                "bone_mm": self.bone_mm, "camera_centres_mm": np.round(self.centres, 1).tolist()}


def triangulated_reference(capture: Capture, bone_mm: float = DEFAULT_REFERENCE_BONE_MM,
                           max_px: float = 15.0) -> Reference:
    """3D joints from MediaPipe's 2D over all calibrated cameras (`camera_centres`, then
    `triangulate`), in every camera's frame. It is MediaPipe's own 2D: it flatters
    MediaPipe. bone_mm: the scale (the data fix shape, not size); every method is scored
    against the same reference, so the choice scales all errors alike."""
    centres = camera_centres(capture)
    pts, err, used = triangulate(capture, centres, max_px=max_px)
    valid = np.isfinite(pts).all(axis=(-1, -2))
    i, j = REFERENCE_BONE
    bone = np.linalg.norm(pts[valid, j] - pts[valid, i], axis=-1)
    if not valid.any():
        raise DataError(f"{capture.path}: no frame could be triangulated")
    scale = bone_mm / float(np.median(bone))
    pts = pts * scale
    joints = np.stack([(pts - centres[c] * scale) @ capture.rotations[c].T for c in range(len(capture.cams))])
    joints[:, ~valid] = np.nan
    return Reference(joints, valid, err, used.sum(0), scale, float(bone_mm), centres * scale)


def mediapipe_world(path: str | Path, cam: int) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe Hands' own 3D of one camera: (frames (N,), world landmarks (N, 21, 3) mm in
    that camera's axes, wrist-aligned), from any pair holding the camera (they agree)."""
    with np.load(path, allow_pickle=False) as z:
        for a, b in z["pairs"]:
            a, b = int(a), int(b)
            if cam in (a, b):
                world = np.asarray(z[f"pair_{a}_{b}_world_{1 if cam == a else 2}"], dtype=np.float64)
                frames = np.asarray(z[f"pair_{a}_{b}_frames"], dtype=np.int64)
                break
        else:
            raise DataError(f"{path}: no pair holds camera {cam}")
        # The other pairs of this camera add frames its partner missed.
        by_frame = dict(zip(frames.tolist(), world))
        for a, b in z["pairs"]:
            a, b = int(a), int(b)
            if cam in (a, b):
                w = z[f"pair_{a}_{b}_world_{1 if cam == a else 2}"]
                for f, x in zip(z[f"pair_{a}_{b}_frames"].tolist(), w):
                    by_frame.setdefault(int(f), np.asarray(x, dtype=np.float64))
    frames = np.array(sorted(by_frame), dtype=np.int64)
    world = np.stack([by_frame[f] for f in frames])
    return frames, world - world[:, :1]
