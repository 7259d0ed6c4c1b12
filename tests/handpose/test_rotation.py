"""handpose.rotation: 3D, 2D epipolar and combined relative rotation (x2 = R @ x1)."""

import json

import cv2
import numpy as np
import pytest

from handpose.crop import apply_affine, crop_to_full, invert_affine
from handpose.geometry import axis_angle_to_matrix, mean_rotation, rotation_angle
from handpose.rotation import (
    estimate_rotation,
    robust_mean_rotation,
    rotation_from_3d,
    rotation_from_epipolar,
    so3_exp,
    so3_log,
    uncertainty,
)

K1 = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
K2 = np.array([[550.0, 0.0, 330.0], [0.0, 552.0, 236.0], [0.0, 0.0, 1.0]])
R_TRUE = axis_angle_to_matrix(np.array([0.2, 1.0, -0.1]), 40.0)


def _hand(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 21, 3) hand-sized point sets in mm, wrist at the origin."""
    pts = rng.normal(scale=40.0, size=(n, 21, 3))
    pts[:, 0] = 0.0
    return pts


def _scene(rng: np.random.Generator, n: int = 12, t: np.ndarray | None = None,
           r: np.ndarray = R_TRUE, depth: float = 600.0):
    """Hands at random places in front of camera 1, seen by camera 2 at x2 = R x1 + t (mm).

    Returns view-1 and view-2 camera-frame joints (n, 21, 3) and pixels (n, 21, 2).
    """
    if t is None:
        # Camera 2 sits 300 mm to the side, turned toward the hands.
        t = -r @ np.array([-300.0, 20.0, 40.0])
    centres = np.stack([rng.uniform(-120, 120, n), rng.uniform(-90, 90, n),
                        rng.uniform(depth - 150, depth + 150, n)], -1)
    x1 = _hand(rng, n) + centres[:, None, :]
    x2 = x1 @ r.T + t
    return x1, x2, _project(x1, K1), _project(x2, K2)


def _project(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    p = x @ k.T
    return p[..., :2] / p[..., 2:]


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return np.stack([axis_angle_to_matrix(v[1:], np.degrees(2 * np.arccos(abs(v[0]) / np.linalg.norm(v))))
                     for v in q])


# ----------------------------------------------------------------------------- 3D route

def test_3d_route_exact_on_noise_free_predictions(rng):
    x1, x2, _, _ = _scene(rng)
    # Any root, any unit: view 2 in metres with an arbitrary offset.
    r, rep = estimate_rotation(x1, (x2 + 5.0) / 1000.0)
    assert rep.method == "3d_robust" and rep.ok
    for name in ("3d_chordal", "3d_robust", "3d_kabsch_all"):
        assert rotation_angle(rep.rotations[name], R_TRUE) < 1e-6, name
    wrist_only = rotation_from_3d(x1, x2, center=False)  # wrist-aligned, not centred
    assert rotation_angle(wrist_only.robust, R_TRUE) < 1e-6
    assert rotation_angle(wrist_only.kabsch_all, R_TRUE) < 1e-6
    # Direction (DESIGN.md): rows J2 = J1 @ R.T.
    np.testing.assert_allclose((x1 - x1[:, :1]) @ r.T, x2 - x2[:, :1], atol=1e-6)


def test_3d_route_swapping_views_gives_the_inverse(rng):
    x1, x2, _, _ = _scene(rng)
    r12, _ = estimate_rotation(x1, x2)
    r21, _ = estimate_rotation(x2, x1)
    assert rotation_angle(r21, r12.T) < 1e-6


def test_robust_mean_resists_outlier_rotations():
    rng = np.random.default_rng(7)
    n, n_out = 40, 12  # 30% wild frames
    noise = so3_exp(np.radians(1.5) * rng.normal(size=(n, 3)))
    rs = R_TRUE[None] @ noise
    rs[:n_out] = _random_rotations(rng, n_out)
    chordal = mean_rotation(rs)
    robust = robust_mean_rotation(rs)
    assert rotation_angle(robust, R_TRUE) < 2.0
    assert rotation_angle(chordal, R_TRUE) > 2.0


def test_3d_route_resists_outlier_frames_and_uses_confidences(rng):
    x1, x2, _, _ = _scene(rng, n=30)
    x2 = x2 + rng.normal(scale=2.0, size=x2.shape)
    bad = rng.choice(30, 9, replace=False)  # 30% of frames predicted in a random orientation
    x2[bad] = np.einsum("nij,nkj->nki", _random_rotations(rng, 9), x2[bad] - x2[bad, :1])
    est = rotation_from_3d(x1, x2)
    assert rotation_angle(est.robust, R_TRUE) < 2.0
    assert est.outlier_frames >= 5
    # Garbage joints with zero confidence do not count.
    x2c = x2.copy()
    x2c[:, 15:] = 1e4
    conf = np.ones((30, 21))
    conf[:, 15:] = 0.0
    est_c = rotation_from_3d(x1, x2c, conf, conf)
    assert rotation_angle(est_c.robust, R_TRUE) < 2.0


def test_3d_degenerate_frames_flagged_not_nan():
    j = np.zeros((5, 21, 3))  # all joints identical
    r, rep = estimate_rotation(j, j)
    assert not rep.ok and "3d" in rep.degenerate
    assert np.isfinite(r).all() and np.allclose(r, np.eye(3))
    json.dumps(rep.to_dict(), allow_nan=False)


# ----------------------------------------------------------------------------- 2D route

def test_opencv_recover_pose_direction_is_x2_equals_R_x1_plus_t(rng):
    x1, x2, uv1, uv2 = _scene(rng)
    n1 = cv2.undistortPoints(uv1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    n2 = cv2.undistortPoints(uv2.reshape(-1, 1, 2), K2, None).reshape(-1, 2)
    e, mask = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-4)
    _, r, t, _ = cv2.recoverPose(e[:3], n1, n2, np.eye(3), mask=mask)
    t_true = (x2[0, 0] - R_TRUE @ x1[0, 0])
    assert rotation_angle(r, R_TRUE) < 0.05
    assert rotation_angle(r.T, R_TRUE) > 10.0  # so it is not the inverse
    assert np.degrees(np.arccos(np.clip(t.ravel() @ t_true / np.linalg.norm(t_true), -1, 1))) < 0.1


def test_2d_and_combined_exact_on_noise_free_correspondences(rng):
    x1, x2, uv1, uv2 = _scene(rng, n=40)
    # 3D predictions deliberately 20 degrees off: the images must win.
    tilt = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 20.0)
    r, rep = estimate_rotation(x1, x2 @ tilt.T, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    assert rep.method == "combined" and rep.ok and not rep.degenerate
    assert rotation_angle(rep.rotations["2d_epipolar"], R_TRUE) < 0.05
    assert rotation_angle(r, R_TRUE) < 1e-3
    t_true = x2[0, 0] - R_TRUE @ x1[0, 0]
    assert np.allclose(rep.translation_dir, t_true / np.linalg.norm(t_true), atol=1e-4)
    assert rep.inlier_ratio == 1.0 and rep.median_sampson_px < 1e-3
    assert rep.angle_combined_3d_deg == pytest.approx(20.0, abs=0.5)
    # 40 degrees apart is a narrow pair: its predicted error is floored (uncertainty.py), so the
    # default threshold says no; a caller who tolerates more gets a yes, unless the old checks fail.
    assert rep.predicted_error_deg >= uncertainty.NARROW_FLOOR_DEG and not rep.acceptable()
    assert rep.acceptable(max_deg=30.0) and not rep.acceptable(max_deg=30.0, max_angle_to_3d_deg=10.0)
    json.dumps(rep.to_dict(), allow_nan=False)


def test_2d_route_swapping_views_gives_the_inverse(rng):
    x1, x2, uv1, uv2 = _scene(rng)
    r12, _ = estimate_rotation(x1, x2, uv1=uv1, uv2=uv2, K1=K1, K2=K2, method="2d_epipolar")
    r21, _ = estimate_rotation(x2, x1, uv1=uv2, uv2=uv1, K1=K2, K2=K1, method="2d_epipolar")
    assert rotation_angle(r21, r12.T) < 0.1
    assert rotation_angle(r12, R_TRUE) < 0.05


def test_combined_with_noise_and_outliers(rng):
    x1, x2, uv1, uv2 = _scene(rng, n=30)
    uv1 = uv1 + rng.normal(scale=1.0, size=uv1.shape)
    uv2 = uv2 + rng.normal(scale=1.0, size=uv2.shape)
    wrong = rng.random(uv2.shape[:2]) < 0.15  # 15% of joints mislocated in view 2
    uv2[wrong] += rng.uniform(-60, 60, size=(int(wrong.sum()), 2))
    r, rep = estimate_rotation(x1, x2, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    assert rep.method == "combined" and rep.ok
    assert rotation_angle(r, R_TRUE) < 0.5
    assert 0.7 < rep.inlier_ratio < 0.95 and rep.median_sampson_px < 2.0


def test_combined_fits_capture_delay(rng):
    # A hand moving at constant speed; camera 2 captures 0.3 frames late.
    n = 40
    times = np.arange(n, dtype=float)
    shape = _hand(rng, 1)[0]
    start, speed = np.array([-150.0, -60.0, 500.0]), np.array([8.0, 3.0, 4.0])

    def x1_at(tt: float) -> np.ndarray:  # translating and spinning 2 degrees per frame
        return shape @ axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 2.0 * tt).T + start + speed * tt

    x1 = np.stack([x1_at(tt) for tt in times])
    t = -R_TRUE @ np.array([-300.0, 20.0, 40.0])
    x2_late = np.stack([x1_at(tt + 0.3) for tt in times]) @ R_TRUE.T + t
    uv1, uv2 = _project(x1, K1), _project(x2_late, K2)
    _, plain = estimate_rotation(x1, x1 @ R_TRUE.T, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    r, rep = estimate_rotation(x1, x1 @ R_TRUE.T, uv1=uv1, uv2=uv2, K1=K1, K2=K2, frame_times=times)
    assert rep.time_offset == pytest.approx(0.3, abs=0.03)
    assert rotation_angle(r, R_TRUE) < 0.1
    assert rep.median_sampson_all_px < plain.median_sampson_all_px


# ----------------------------------------------------------------------------- degeneracy

def test_pure_rotation_flagged_and_rotation_still_recovered(rng):
    x1, x2, uv1, uv2 = _scene(rng, t=np.zeros(3))
    r, rep = estimate_rotation(x1, x2, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    assert "pure rotation" in rep.degenerate["2d_epipolar"][0]
    assert rep.method == "2d_rotation_only" and rep.translation_dir is None
    assert rotation_angle(r, R_TRUE) < 1e-3 and np.isfinite(r).all()
    json.dumps(rep.to_dict(), allow_nan=False)


def test_too_few_points_and_frames_flagged(rng):
    x1, x2, uv1, uv2 = _scene(rng, n=1)
    epi = rotation_from_epipolar(uv1, uv2, K1, K2)
    assert epi.R is None and "too few frames" in epi.reasons[0]
    x1, x2, uv1, uv2 = _scene(rng, n=3)
    conf = np.zeros((3, 21))
    conf[:, :4] = 1.0  # 12 usable correspondences
    r, rep = estimate_rotation(x1, x2, conf, conf, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    assert "too few correspondences" in rep.degenerate["2d_epipolar"][0]
    assert rep.method == "3d_robust" and np.isfinite(r).all()
    with pytest.raises(ValueError):
        estimate_rotation(x1, x2, conf, conf, uv1=uv1, uv2=uv2, K1=K1, K2=K2, method="combined")


def test_identical_points_flagged_without_nan(rng):
    uv = np.full((10, 21, 2), 200.0)
    j = _hand(rng, 10)
    r, rep = estimate_rotation(j, j, uv1=uv, uv2=uv + 5.0, K1=K1, K2=K2)
    assert "identical or collinear" in rep.degenerate["2d_epipolar"][0]
    assert np.isfinite(r).all() and rotation_angle(r, np.eye(3)) < 1e-6
    json.dumps(rep.to_dict(), allow_nan=False)


def test_near_planar_points_flagged(rng):
    n = 10
    x1 = np.concatenate([rng.uniform(-200, 200, (n, 21, 2)), np.full((n, 21, 1), 600.0)], -1)
    t = -R_TRUE @ np.array([-300.0, 20.0, 40.0])
    x2 = x1 @ R_TRUE.T + t
    epi = rotation_from_epipolar(_project(x1, K1), _project(x2, K2), K1, K2)
    assert epi.R is None and "near-planar" in epi.reasons[0]


def test_too_few_inliers_flagged(rng):
    x1, x2, uv1, _ = _scene(rng, n=10)
    uv2 = rng.uniform(0, 600, size=uv1.shape)  # unrelated points
    epi = rotation_from_epipolar(uv1, uv2, K1, K2, threshold_px=0.5)
    assert epi.R is None and epi.degenerate


# ----------------------------------------------------------------------------- helpers

def test_crop_to_full_round_trip(rng):
    n = 6
    ms = []
    for _ in range(n):
        centre = rng.uniform(100, 500, 2)
        m = cv2.getRotationMatrix2D(tuple(centre), rng.uniform(-180, 180), rng.uniform(0.3, 3.0))
        m[:, 2] += 64.0 - centre  # full -> 128 px crop around the hand
        ms.append(m)
    ms = np.stack(ms)
    uv = rng.uniform(0, 640, (n, 21, 2))
    crop = apply_affine(ms, uv)
    for i in range(n):  # same as OpenCV's own mapping
        np.testing.assert_allclose(crop[i], cv2.transform(uv[i][:, None], ms[i])[:, 0], atol=1e-9)
        np.testing.assert_allclose(invert_affine(ms[i]), cv2.invertAffineTransform(ms[i]), atol=1e-9)
    np.testing.assert_allclose(crop_to_full(crop, ms), uv, atol=1e-9)


def test_so3_log_exp_round_trip_including_180_degrees(rng):
    axes = rng.normal(size=(50, 3))
    angles = np.concatenate([rng.uniform(0, 180, 44), [0.0, 1e-7, 90.0, 179.9999, 180.0, 180.0]])
    r = axis_angle_to_matrix(axes, angles)
    w = so3_log(r)
    assert np.isfinite(w).all()
    np.testing.assert_allclose(np.degrees(np.linalg.norm(w, axis=-1)), angles, atol=1e-5)
    assert np.all(rotation_angle(so3_exp(w), r) < 1e-5)


def test_missing_joints_as_nan_are_skipped(rng):
    x1, x2, uv1, uv2 = _scene(rng)
    uv2[::3, 5:9] = np.nan  # joints not detected in view 2
    x2[::4, 10:12] = np.nan
    r, rep = estimate_rotation(x1, x2, uv1=uv1, uv2=uv2, K1=K1, K2=K2)
    assert rep.ok and rotation_angle(r, R_TRUE) < 1e-3
    assert rotation_angle(rep.rotations["3d_robust"], R_TRUE) < 1e-6
    assert rep.n_points_2d == 12 * 21 - 4 * 4
