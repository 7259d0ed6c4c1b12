"""The real 4-camera capture's loader (adapter.data.real_pairs): unlabeled pairs cropped
around detector boxes, never a label; the triangulated reference, on synthetic cameras
(always) and on the shared capture (skipped with a reason where ../shared is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from adapter.data import real_pairs as rp
from adapter.data.datasets import DataError, FolderPairDataset

HAVE_SHARED = rp.capture_npz().is_file() and rp.images_dir().is_dir()
needs_shared = pytest.mark.skipif(not HAVE_SHARED, reason=f"real capture not here: {rp.capture_npz()} / "
                                  f"{rp.images_dir()} (adapter.paths.shared_dir(); set S2DHAND_SHARED)")
ITEM_KEYS = {"image1", "image2", "frame", "name", "cam1", "cam2", "side", "mirrored"}
# Every label / reference key a loader of this project has used (generated pairs, STB,
# AssemblyHands) and the reference's own names: none may be in an adaptation item.
LABEL_KEYS = {"joints", "uv", "visible", "joints1", "joints2", "uv1", "uv2", "visible1", "visible2",
              "K", "K1", "K2", "crop_affine", "crop_affine1", "crop_affine2", "R", "rotation",
              "reference", "reference1", "reference2", "world1", "world2", "box1", "box2"}


# --------------------------------------------------------------------- synthetic cameras


def _look_at(centre: np.ndarray) -> np.ndarray:
    """Rotation world -> camera of a camera at `centre` looking at the origin (y roughly down)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _synthetic_capture(rng: np.random.Generator, frames: int = 12) -> tuple[rp.Capture, np.ndarray, np.ndarray]:
    """Four cameras around a hand-sized cloud of 21 points per frame, projected exactly.
    Returns (capture, true points (F, 21, 3) in camera 0's frame, true centres (C, 3) in camera 0)."""
    centres_w = np.array([[600.0, -300, 0], [0, -350, 650], [-620, -250, 50], [50, -300, -640]])
    rw = np.stack([_look_at(c) for c in centres_w])
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    pts_w = rng.normal(0.0, 40.0, (frames, 21, 3)) + rng.normal(0.0, 30.0, (frames, 1, 3))
    uv = np.stack([((pts_w - centres_w[c]) @ rw[c].T @ K.T) for c in range(4)])
    uv = uv[..., :2] / uv[..., 2:]
    # Camera 0's frame is the reference frame, as in the capture: x_c = R_c @ x_0.
    rotations = np.stack([rw[c] @ rw[0].T for c in range(4)])
    cap = rp.Capture(cams=("a", "b", "c", "d"), K=np.stack([K] * 4), size_wh=(640, 480),
                     det_mask=np.ones((4, frames), bool), uv=uv, rotations=rotations, path=rp.capture_npz())
    pts0 = (pts_w - centres_w[0]) @ rw[0].T
    centres0 = (centres_w - centres_w[0]) @ rw[0].T
    return cap, pts0, centres0


def test_camera_centres_and_triangulation_recover_synthetic_cameras():
    cap, pts, centres = _synthetic_capture(np.random.default_rng(0))
    est = rp.camera_centres(cap)
    scale = np.mean(np.linalg.norm(centres[1:], axis=-1))
    np.testing.assert_allclose(est * scale, centres, atol=1e-6 * scale)
    got, err, used = rp.triangulate(cap, centres)
    np.testing.assert_allclose(got, pts, atol=1e-6)
    assert np.nanmax(err) < 1e-6 and used.all()


def test_triangulation_drops_a_wrong_view_and_reference_has_the_bone_it_was_given():
    cap, pts, centres = _synthetic_capture(np.random.default_rng(1))
    uv = cap.uv.copy()
    uv[2, 3, 7] += 80.0  # one detection of one joint far off: the worst view must go
    bad = rp.Capture(cap.cams, cap.K, cap.size_wh, cap.det_mask, uv, cap.rotations, cap.path)
    got, err, used = rp.triangulate(bad, centres, max_px=5.0)
    assert not used[2, 3, 7] and used.sum() == used.size - 1
    np.testing.assert_allclose(got[3, 7], pts[3, 7], atol=1e-6)
    ref = rp.triangulated_reference(cap, bone_mm=80.0)
    assert ref.valid.all()
    bone = np.linalg.norm(ref.joints[:, :, 9] - ref.joints[:, :, 0], axis=-1)
    assert np.median(bone) == pytest.approx(80.0)
    # Each camera's reference is the same shape, seen through that camera's rotation.
    np.testing.assert_allclose((ref.joints[1] - ref.joints[1][:, :1]),
                               (ref.joints[0] - ref.joints[0][:, :1]) @ cap.rotations[1].T, atol=1e-6)


def test_a_capture_without_calibration_refuses_the_reference():
    cap, _, _ = _synthetic_capture(np.random.default_rng(2))
    blind = rp.Capture(cap.cams, cap.K, cap.size_wh, cap.det_mask, cap.uv, None, cap.path)
    with pytest.raises(DataError, match="no calibrated rotations"):
        rp.triangulated_reference(blind)


def test_missing_or_corrupt_capture_file_names_it(tmp_path):
    with pytest.raises(DataError, match="capture file missing"):
        rp.load_capture(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="corrupt capture file"):
        rp.load_capture(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, cams=np.array(["x"]))
    with pytest.raises(DataError, match="missing keys"):
        rp.load_capture(partial)


# --------------------------------------------------------------------- the shared capture


@needs_shared
def test_pairs_of_the_capture_are_crops_without_any_label():
    ds = rp.RealPairDataset(0, "141122079464", limit=3)
    assert len(ds) == 3 and ds.c2 == 2
    for i in range(len(ds)):
        item = ds[i]
        assert set(item) == ITEM_KEYS  # no label, reference, rotation or 3D key at all
        assert not set(item) & LABEL_KEYS
        for k in ("image1", "image2"):
            x = item[k].numpy()
            assert x.shape == (3, 128, 128) and x.dtype == np.float32
            assert x.min() >= -0.5 and x.max() <= 0.5 and x.std() > 0.02  # a real image, not padding
        assert item["side"] == "right" and not item["mirrored"]
    assert ds.affines1.shape == (3, 2, 3)


@needs_shared
def test_pairs_open_from_2d_detections_alone(tmp_path):
    """The pair loader needs no calibration and no 3D: a capture file stripped to the
    detector's 2D and the intrinsics gives the very same crops."""
    with np.load(rp.capture_npz()) as z:
        keep = {k: z[k] for k in ("cams", "K", "image_size_wh", "det_mask", "img_landmarks_norm", "pairs")}
    stripped = tmp_path / "detections_only.npz"
    np.savez(stripped, **keep)
    blind = rp.RealPairDataset(1, 3, capture=stripped, limit=2)
    full = rp.RealPairDataset(1, 3, limit=2)
    assert blind.capture.rotations is None
    for i in range(2):
        a, b = blind[i], full[i]
        assert a["frame"] == b["frame"]
        assert np.array_equal(a["image1"].numpy(), b["image1"].numpy())
        assert np.array_equal(a["image2"].numpy(), b["image2"].numpy())


@needs_shared
def test_exported_folder_is_what_adaptation_opens_and_it_has_no_label(tmp_path):
    from adapter.adapt import open_pairs

    ds = rp.RealPairDataset(2, 3, limit=4)
    out = rp.export_pair_folder(ds, tmp_path / "pair_2_3")
    opened = open_pairs(str(out), "adapt", ("top_left", "top_right"))
    assert isinstance(opened, FolderPairDataset) and len(opened) == 4
    for i in range(4):
        item, want = opened[i], ds[i]
        assert not set(item) & LABEL_KEYS
        assert item["name"] == want["name"]
        # Lossless: the adapter trains on exactly the crops the evaluation predicts.
        assert np.array_equal(item["image1"].numpy(), want["image1"].numpy())
        assert np.array_equal(item["image2"].numpy(), want["image2"].numpy())


@needs_shared
def test_unknown_camera_and_same_camera_twice_are_refused():
    with pytest.raises(DataError, match="not in"):
        rp.RealPairDataset(0, "123456789abc")
    with pytest.raises(DataError, match="two cameras"):
        rp.RealPairDataset(1, "141722071222")


@needs_shared
def test_reference_on_the_capture_reprojects_within_pixels():
    cap = rp.load_capture()
    ref = rp.triangulated_reference(cap)
    s = ref.summary()
    assert s["frames_valid"] >= 140 and s["reprojection_px_median"] < 8.0
    # The hand is in front of every camera, at table distance (tens of centimetres).
    depth = ref.joints[:, ref.valid, 0, 2]
    assert (np.median(depth, axis=1) > 200.0).all() and (np.median(depth, axis=1) < 2000.0).all()
    frames, world = rp.mediapipe_world(cap.path, 3)
    assert world.shape == (len(frames), 21, 3) and np.allclose(world[:, 0], 0.0)


def test_real_eval_pair_row_scores_a_perfect_prediction_zero():
    """adapter.real_eval's per-pair figures on the synthetic cameras: the reference itself, as
    a prediction, has no error and its rotations come back (checks the R conventions)."""
    from adapter.real_eval.rows import camera_row, pair_row

    cap, _, _ = _synthetic_capture(np.random.default_rng(3), frames=30)
    ref = rp.triangulated_reference(cap)
    a, b = 0, 2
    preds = {c: {"joints": ref.joints[c] - ref.joints[c][:, :1], "conf": None, "uv": cap.uv[c]} for c in (a, b)}
    row = pair_row(preds[a], preds[b], ref.joints[a], ref.joints[b], cap.pair_rotation(a, b),
                    cap.K[a], cap.K[b], r_learned=cap.pair_rotation(a, b))
    for k in ("mono_m", "dual_m_paper_r", "dual_m_estimated_r", "dual_m_calibrated_r", "dual_m_learned_r"):
        assert row[k] == pytest.approx(0.0, abs=1e-6), k
    assert row["r_paper_error_deg"] < 1e-4 and row["r_estimated_error_deg"] < 0.1
    cam = camera_row(preds[a], ref.joints[a], cap.K[a])
    assert cam["mono"] == pytest.approx(0.0, abs=1e-6) and cam["px_2d_median"] < 1e-6
