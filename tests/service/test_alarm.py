"""The layout-change alarm on exact geometry: a pinhole pair looking at random hands, the
views' 3D joints with a fixed per-view bias and per-frame noise, the 2D peaks quantised."""

import numpy as np
import pytest

from handpose.epipolar import epipolar_errors, translation_given_rotation
from handpose.geometry import axis_angle_to_matrix, rotation_angle
from service.alarm import LayoutAlarm
from service.config import AlarmConfig

K = np.array([[270.0, 0.0, 320.0], [0.0, 270.0, 240.0], [0.0, 0.0, 1.0]])


def _rig(turn_deg: float = 0.0):
    """Camera 2 (x2 = R @ x1 + t) 120 mm right of camera 1, toed in by 25°, then turned."""
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), -25.0)
    turn = axis_angle_to_matrix(np.array([1.0, 0.3, 0.0]) / np.hypot(1, 0.3), turn_deg)
    c2 = np.array([120.0, 0.0, 0.0])  # camera 2's centre in camera 1's frame
    r2 = turn @ r
    return r2, -r2 @ c2


def _stream(rng, n, r, t, bias, noise_deg=25.0, px=3.0):
    """n requests: (j1, j2, c1, c2, uv1, uv2) with 3D joints in each view's frame."""
    out = []
    for _ in range(n):
        hand = rng.normal(scale=35.0, size=(21, 3))
        hand[0] = 0
        centre = np.array([rng.uniform(-60, 60), rng.uniform(-40, 60), rng.uniform(300, 450)])
        x1 = hand + centre
        x2 = x1 @ r.T + t
        uv1 = x1[:, :2] / x1[:, 2:] * 270 + [320, 240] + rng.normal(scale=px, size=(21, 2))
        uv2 = x2[:, :2] / x2[:, 2:] * 270 + [320, 240] + rng.normal(scale=px, size=(21, 2))
        # The net's 3D: wrist-aligned, off by a fixed per-view tilt plus a large per-frame one.
        def view(x, b):
            wobble = axis_angle_to_matrix(rng.normal(size=3), abs(rng.normal(scale=noise_deg)))
            j = (x - x[0]) @ (wobble @ b).T
            return j + rng.normal(scale=3.0, size=j.shape)
        out.append((view(x1, bias[0]), view(x2, bias[1]), np.full(21, 0.8), np.full(21, 0.8), uv1, uv2))
    return out


def _run(alarm, stream):
    for i, (j1, j2, c1, c2, u1, u2) in enumerate(stream):
        alarm.observe(j1, j2, c1, c2, u1, u2)
        if alarm.changed:
            return i + 1
    return None


@pytest.fixture
def bias():
    return (axis_angle_to_matrix(np.array([1.0, 0, 0]), 12.0), axis_angle_to_matrix(np.array([0, 0, 1.0]), -9.0))


def test_no_false_alarm_on_a_long_unchanged_stream(rng, bias):
    r, t = _rig()
    alarm = LayoutAlarm(r, intrinsics=(K, K))
    assert _run(alarm, _stream(rng, 600, r, t, bias)) is None
    s = alarm.status()
    assert s["reference_ready"] and s["changed"] is False and s["epipolar_px"] < s["epipolar_threshold_px"]


def test_a_turned_camera_raises_the_alarm_by_2d_and_3d(rng, bias):
    r, t = _rig()
    r_new, t_new = _rig(20.0)
    before = _stream(rng, 60, r, t, bias)
    after = _stream(rng, 200, r_new, t_new, bias)
    alarm = LayoutAlarm(r, intrinsics=(K, K))
    n = _run(alarm, before + after)
    assert n is not None and n > 60 and "2d" in alarm.status()["route"]
    assert alarm.since_request == n
    # 3D only (no intrinsics): the window mean moves by the turn; 40° is past the noise.
    after = _stream(rng, 200, *_rig(40.0), bias)
    alarm3 = LayoutAlarm(r, AlarmConfig(threshold_deg=10.0))
    n3 = _run(alarm3, before + after)
    assert n3 is not None and n3 > 60 and alarm3.status()["route"] == "3d"
    alarm3.reset(r_new)
    assert not alarm3.changed and alarm3.status()["requests"] == 0


def test_unconfident_requests_do_not_count(rng, bias):
    r, t = _rig()
    alarm = LayoutAlarm(r)
    for j1, j2, c1, c2, _, _ in _stream(rng, 10, r, t, bias):
        obs = alarm.observe(j1, j2, c1 * 0.01, c2, None, None)
        assert not obs.counted
    assert alarm.status()["confident_requests"] == 0 and alarm.status()["requests"] == 10


def test_translation_and_epipolar_error_are_exact_on_clean_points(rng):
    r, t = _rig()
    x1 = rng.uniform([-100, -100, 300], [100, 100, 500], size=(40, 3))
    x2 = x1 @ r.T + t
    uv1 = x1[:, :2] / x1[:, 2:] * 270 + [320, 240]
    uv2 = x2[:, :2] / x2[:, 2:] * 270 + [320, 240]
    t_hat = translation_given_rotation(uv1, uv2, K, K, r)
    assert min(np.linalg.norm(t_hat - t / np.linalg.norm(t)), np.linalg.norm(t_hat + t / np.linalg.norm(t))) < 1e-6
    assert epipolar_errors(uv1, uv2, K, K, r, t_hat).max() < 1e-6
    wrong = axis_angle_to_matrix(np.array([1.0, 0, 0]), 10.0) @ r
    assert rotation_angle(wrong, r) == pytest.approx(10.0)
    assert np.median(epipolar_errors(uv1, uv2, K, K, wrong, t_hat)) > 10.0
