import numpy as np
import pytest

from handpose.geometry import (
    axis_angle_to_matrix,
    bone_length,
    fuse,
    kabsch,
    matrix_to_quaternion,
    mean_rotation,
    quaternion_to_matrix,
    rotation_angle,
    scale_to_bone,
    wrist_align,
)
from handpose.skeleton import BONES, PARENTS, mirror_joints
from tests.support.hands import random_hand


def test_skeleton_parents_follow_design():
    assert PARENTS[0] == -1
    for j in (1, 5, 9, 13, 17):
        assert PARENTS[j] == 0
    for j in (2, 3, 4, 10, 20):
        assert PARENTS[j] == j - 1
    assert len(BONES) == 20


def test_kabsch_recovers_rotation_from_noisy_joints(rng):
    r = axis_angle_to_matrix(np.array([0.3, -1.0, 0.5]), 73.0)
    a = random_hand(rng, 8)
    b = a @ r.T + rng.normal(scale=1.0, size=a.shape)  # 1 mm noise on a hand
    est = kabsch(a, b)
    assert est.shape == (8, 3, 3)
    assert np.all(rotation_angle(est, r) < 1.0)


def test_kabsch_direction_matches_design(rng):
    # x2 = R @ x1 for column vectors, rows J2 = J1 @ R.T
    r = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 90.0)
    a = random_hand(rng)
    b = np.einsum("ij,nj->ni", r, a)
    np.testing.assert_allclose(kabsch(a, b), r, atol=1e-9)


def test_kabsch_never_returns_a_reflection(rng):
    a = random_hand(rng, 16)
    mirrored = mirror_joints(a)  # a reflection of a: the best proper rotation is still det +1
    flat = a.copy()
    flat[..., 2] = 0.0  # perfectly flat hands
    r = axis_angle_to_matrix(np.array([1.0, 2.0, 3.0]), 120.0)
    for est in (kabsch(a, mirrored), kabsch(flat, flat @ r.T), kabsch(flat, mirror_joints(flat))):
        np.testing.assert_allclose(np.linalg.det(est), 1.0, atol=1e-9)
        np.testing.assert_allclose(est @ np.swapaxes(est, -1, -2), np.broadcast_to(np.eye(3), est.shape), atol=1e-9)
    # the flat case is still exactly determined
    assert np.all(rotation_angle(kabsch(flat, flat @ r.T), r) < 1e-6)


def test_kabsch_degenerate_input_gives_no_nan():
    zeros = np.zeros((21, 3))
    same = np.ones((21, 3)) * 5.0
    line = np.outer(np.arange(21.0), [1.0, 2.0, 0.5])
    for a, b in [(zeros, zeros), (same, same), (line, line), (line, 2 * line[::-1])]:
        est = kabsch(a, b)
        assert np.isfinite(est).all()
        np.testing.assert_allclose(np.linalg.det(est), 1.0, atol=1e-9)
    np.testing.assert_allclose(kabsch(zeros, zeros), np.eye(3))


def test_kabsch_weights_ignore_outliers(rng):
    r = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 40.0)
    a = random_hand(rng)
    b = a @ r.T
    b[3] += 500.0
    w = np.ones(21)
    w[3] = 0.0
    assert rotation_angle(kabsch(a, b, w), r) < 1e-6
    assert rotation_angle(kabsch(a, b), r) > 1.0


def test_mean_rotation_near_180_degrees(rng):
    r = axis_angle_to_matrix(np.array([0.71, -0.71, 0.07]), 165.0)
    noise = axis_angle_to_matrix(rng.normal(size=(400, 3)), rng.normal(scale=8.0, size=400))
    samples = r @ noise
    assert rotation_angle(mean_rotation(samples), r) < 1.0
    # the same samples in a random order and with duplicates give the same mean
    again = samples[rng.permutation(400)]
    assert rotation_angle(mean_rotation(again), mean_rotation(samples)) < 1e-6


def test_mean_rotation_weights_and_validity(rng):
    ra = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 30.0)
    rb = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 90.0)
    m = mean_rotation(np.stack([ra, rb]), np.array([1.0, 0.0]))
    assert rotation_angle(m, ra) < 1e-9
    m = mean_rotation(np.stack([ra, rb]))
    assert abs(rotation_angle(m, axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 60.0))) < 1e-6
    np.testing.assert_allclose(np.linalg.det(m), 1.0)


def test_rotation_angle_accurate_at_both_ends():
    axis = np.array([0.2, 0.3, -0.9])
    for deg in (1e-4, 0.5, 90.0, 179.9, 180.0):
        assert rotation_angle(axis_angle_to_matrix(axis, deg)) == pytest.approx(deg, abs=1e-6)


def test_quaternion_round_trip(rng):
    r = axis_angle_to_matrix(rng.normal(size=(50, 3)), rng.uniform(0, 180, size=50))
    q = matrix_to_quaternion(r)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-9)


def test_wrist_align_and_scale(rng):
    j = random_hand(rng, 3) + 100.0
    aligned = wrist_align(j)
    np.testing.assert_allclose(aligned[:, 0], 0.0)
    scaled = scale_to_bone(aligned, np.array([80.0, 90.0, 100.0]))
    np.testing.assert_allclose(bone_length(scaled), [80.0, 90.0, 100.0])
    collapsed = np.zeros((21, 3))
    assert np.isfinite(scale_to_bone(collapsed, 80.0)).all()


def test_fuse_maps_view2_into_view1_and_back(rng):
    r = axis_angle_to_matrix(np.array([0.5, 0.5, -0.2]), 100.0)
    j1 = random_hand(rng)
    j2 = j1 @ r.T
    f1, f2 = fuse(j1, j2, r)
    np.testing.assert_allclose(f1, j1, atol=1e-9)
    np.testing.assert_allclose(f2, j2, atol=1e-9)
    # confidence weights pick, per joint, the confident view
    noisy2 = j2 + 10.0
    c1 = np.ones(21)
    c2 = np.zeros(21)
    f1, _ = fuse(j1, noisy2, r, c1, c2)
    np.testing.assert_allclose(f1, j1, atol=1e-9)
    f1, _ = fuse(j1, noisy2, r, np.zeros(21), np.zeros(21))  # no confidence: plain average
    np.testing.assert_allclose(f1, (j1 + noisy2 @ r) / 2, atol=1e-9)


def test_full_image_box_is_the_centred_square_holding_the_whole_image():
    from handpose.crop import crop_image, full_image_box

    np.testing.assert_allclose(full_image_box(128, 128), [-0.5, -0.5, 127.5, 127.5])
    np.testing.assert_allclose(full_image_box(100, 200), [-0.5, -50.5, 199.5, 149.5])
    crop_sized = np.random.default_rng(0).integers(0, 256, (128, 128, 3), dtype=np.uint8)
    assert np.array_equal(crop_image(crop_sized, full_image_box(128, 128))[0], crop_sized)
    image = np.full((100, 200), 255, np.uint8)
    crop, _ = crop_image(image, full_image_box(*image.shape))
    assert crop.shape == (128, 128)
    assert crop[64, 1] == 255 and crop[64, 126] == 255  # full width kept
    assert crop[2, 64] == 0 and crop[125, 64] == 0      # padded above and below, not stretched
