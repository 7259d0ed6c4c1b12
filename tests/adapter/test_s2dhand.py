"""adapter.s2dhand: S2DHand pseudo-labelling (ABM, RGR) and the rotation R.

Convention throughout: R maps view 1 to view 2, x2 = R @ x1, rows j2 = j1 @ R.T.
"""

import math

import numpy as np
import pytest
import torch

from adapter.s2dhand import (
    attention_merge,
    attention_weights,
    batch_rotation,
    initial_rotation,
    pseudo_labels,
    relative_scale,
    rgr_objective,
    rot,
    rotation_refine,
    update_rotation,
)
from handpose.geometry import axis_angle_to_matrix, kabsch, rotation_angle
from tests.support.hands import random_hand


def _noisy_pairs(rng, n, r, noise=10.0, scale_sd=0.0):
    """Teacher-like pairs: view 2 = view 1 rotated by R, each with `noise` mm per axis on the
    non-root joints (root-relative output), optional per-view scale error."""
    g1 = random_hand(rng, n)
    g2 = g1 @ r.T
    out = []
    for g in (g1, g2):
        p = g + rng.normal(scale=noise, size=g.shape)
        p[:, 0] = 0.0
        out.append(p * (1.0 + scale_sd * rng.normal(size=(n, 1, 1))))
    return g1, g2, out[0], out[1]


def _degenerate_batch(rng, r):
    """Random noisy pairs plus every degenerate case RGR must survive."""
    _, _, a, b = _noisy_pairs(rng, 8, r)
    line = np.outer(np.arange(21.0), [1.0, 2.0, 0.5])
    same = np.full((21, 3), 5.0)
    same[0] = 0.0
    zeros = np.zeros((21, 3))
    hand = random_hand(rng)
    near_line = line + rng.normal(scale=1e-3, size=line.shape)
    near_line[0] = 0.0
    # rot undetermined: all-zero, collinear, identical joints, one view empty (indices 8-13);
    # then odd but determined: nearly collinear, a view at 1e-9 of the other's size
    cases = [(zeros, zeros), (line, line), (line, line @ r.T), (same, same), (hand, zeros),
             (zeros, hand), (near_line, near_line @ r.T), (hand, hand * 1e-9)]
    a = np.concatenate([a, np.stack([c[0] for c in cases])])
    b = np.concatenate([b, np.stack([c[1] for c in cases])])
    return torch.as_tensor(a), torch.as_tensor(b)


R_TEST = axis_angle_to_matrix(np.array([0.3, -1.0, 0.5]), 73.0)


# --------------------------------------------------------------------------- attention weights

def test_beta_inf_picks_the_more_confident_view_and_splits_ties():
    c1 = torch.tensor([[0.9, 0.2, 0.5, 0.0]])
    c2 = torch.tensor([[0.3, 0.8, 0.5, 0.0]])
    w1, w2 = attention_weights(c1, c2, math.inf)
    torch.testing.assert_close(w1, torch.tensor([[1.0, 0.0, 0.5, 0.5]]))
    torch.testing.assert_close(w2, torch.tensor([[0.0, 1.0, 0.5, 0.5]]))


def test_beta_one_averages_and_e_is_a_softmax():
    c1, c2 = torch.rand(3, 21), torch.rand(3, 21)
    w1, w2 = attention_weights(c1, c2, 1.0)
    torch.testing.assert_close(w1, torch.full_like(c1, 0.5))
    torch.testing.assert_close(w2, torch.full_like(c1, 0.5))
    w1, w2 = attention_weights(c1, c2, math.e)
    torch.testing.assert_close(w1, torch.exp(c1) / (torch.exp(c1) + torch.exp(c2)))
    torch.testing.assert_close(w1 + w2, torch.ones_like(w1))


def test_large_beta_is_stable_and_tends_to_inf():
    c1 = torch.tensor([[0.9, 0.2, 0.5]], dtype=torch.float64)
    c2 = torch.tensor([[0.3, 0.8, 0.5]], dtype=torch.float64)
    w1, _ = attention_weights(c1, c2, 1e300)
    assert torch.isfinite(w1).all()
    torch.testing.assert_close(w1, attention_weights(c1, c2, math.inf)[0])
    with pytest.raises(ValueError):
        attention_weights(c1, c2, 0.0)


# --------------------------------------------------------------------------- differentiable rot

def test_differentiable_rot_equals_geometry_kabsch(rng):
    for angle in (0.0, 73.0, 179.0, 180.0):
        r = axis_angle_to_matrix(np.array([0.3, -1.0, 0.5]), angle)
        _, _, a, b = _noisy_pairs(rng, 16, r)
        w = rng.uniform(0.0, 1.0, (16, 21))
        for center in (True, False):
            for weights in (None, w):
                ours = rot(torch.as_tensor(a), torch.as_tensor(b),
                           None if weights is None else torch.as_tensor(weights), center=center)
                np.testing.assert_allclose(ours.numpy(), kabsch(a, b, weights, center=center), atol=1e-9)
    # the reflection case: still det +1, as geometry gives
    a = random_hand(rng, 4)
    mirrored = a * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(rot(torch.as_tensor(a), torch.as_tensor(mirrored)).numpy(), kabsch(a, mirrored),
                               atol=1e-9)


def test_differentiable_rot_gradient_is_exact_and_finite_on_degenerate_input(rng):
    _, _, a, b = _noisy_pairs(rng, 2, R_TEST)
    x1 = torch.as_tensor(a).requires_grad_(True)
    x2 = torch.as_tensor(b).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, q: rot(p, q), (x1, x2))
    a, b = _degenerate_batch(rng, R_TEST)
    a.requires_grad_(True)
    rot(a, b).sum().backward()
    assert torch.isfinite(a.grad).all()


# --------------------------------------------------------------------------- RGR

def test_rotation_refine_lowers_the_objective(rng):
    _, _, a, b = _noisy_pairs(rng, 32, R_TEST)
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    start = rgr_objective(a, b, R_TEST)
    y1, y2 = rotation_refine(a, b, torch.as_tensor(R_TEST))
    end = rgr_objective(y1, y2, R_TEST)
    assert bool((end <= start).all())
    assert float(end.max()) < 1e-6 < float(start.min())
    # labels stay root-relative and near the teacher (a few mm for 10 mm of noise)
    assert torch.equal(y1[:, 0], torch.zeros_like(y1[:, 0]))
    assert float((y1 - a).norm(dim=-1).mean()) < 5.0


def test_rotation_refine_never_raises_the_objective_and_gives_no_nan(rng):
    a, b = _degenerate_batch(rng, R_TEST)
    for lam in (0.0, 0.5):
        for iters in (1, 3, 20):
            y1, y2 = rotation_refine(a, b, R_TEST, iters=iters, lam=lam)
            assert torch.isfinite(y1).all() and torch.isfinite(y2).all()
            assert bool((rgr_objective(y1, y2, R_TEST) <= rgr_objective(a, b, R_TEST)).all())
    # degenerate pairs (rot not determined) come back as they went in
    assert torch.equal(y1[8:14], a[8:14]) and torch.equal(y2[8:14], b[8:14])


def test_rotation_refine_leaves_an_exactly_consistent_pair_unchanged(rng):
    a = random_hand(rng, 5)
    for dtype in (torch.float64, torch.float32):
        j1 = torch.as_tensor(a, dtype=dtype)
        j2 = j1 @ torch.as_tensor(R_TEST, dtype=dtype).T * 1.7  # any scale
        y1, y2 = rotation_refine(j1, j2, torch.as_tensor(R_TEST, dtype=dtype))
        assert y1.dtype == dtype
        assert torch.equal(y1, j1) and torch.equal(y2, j2)


def test_rotation_refine_is_unit_free(rng):
    _, _, a, b = _noisy_pairs(rng, 8, R_TEST)
    y1, y2 = rotation_refine(torch.as_tensor(a), torch.as_tensor(b), R_TEST)
    z1, z2 = rotation_refine(torch.as_tensor(a / 1000), torch.as_tensor(b / 1000), R_TEST)  # metres
    torch.testing.assert_close(z1 * 1000, y1, atol=1e-6, rtol=0)
    torch.testing.assert_close(z2 * 1000, y2, atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- the rotation R

@pytest.mark.parametrize("angle", [25.0, 120.0, 175.0, 179.5, 180.0])
def test_initial_rotation_recovers_r_from_noisy_pairs(rng, angle):
    r = axis_angle_to_matrix(np.array([0.71, -0.71, 0.07]), angle)
    _, _, a, b = _noisy_pairs(rng, 200, r, noise=10.0)
    for robust in (False, True):
        est = initial_rotation(torch.as_tensor(a), torch.as_tensor(b), robust=robust)
        assert est.shape == (3, 3)
        assert rotation_angle(est.numpy(), r) < 1.0


def test_batch_rotation_weights(rng):
    _, _, a, b = _noisy_pairs(rng, 20, R_TEST, noise=2.0)
    b[:5] = random_hand(rng, 5)  # five wild pairs
    pair_w = np.ones(20)
    pair_w[:5] = 0.0
    joint_w = np.repeat(pair_w[:, None], 21, 1)
    plain = batch_rotation(torch.as_tensor(a), torch.as_tensor(b))
    for w in (pair_w, joint_w):
        est = batch_rotation(torch.as_tensor(a), torch.as_tensor(b), torch.as_tensor(w))
        assert rotation_angle(est.numpy(), R_TEST) < 0.5 < rotation_angle(plain.numpy(), R_TEST)
    with pytest.raises(ValueError):
        batch_rotation(torch.as_tensor(a), torch.as_tensor(b), torch.ones(3))


def test_update_rotation_stays_on_so3_and_moves_by_one_minus_momentum():
    r = torch.as_tensor(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 30.0), dtype=torch.float32)
    target = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 40.0)
    moved = update_rotation(r, torch.as_tensor(target), momentum=0.9)
    assert moved.dtype == torch.float32
    step = rotation_angle(r.double().numpy(), moved.double().numpy())
    assert abs(step - 0.1 * 10.0) < 0.02  # (1 - momentum) of the 10 degrees, to 2 %
    assert rotation_angle(moved.double().numpy(), target) < 10.0
    default = update_rotation(r.double(), torch.as_tensor(target))  # momentum 0.999
    assert abs(rotation_angle(r.double().numpy(), default.numpy()) - 0.01) < 2e-4
    rng = np.random.default_rng(0)
    for _ in range(300):  # many updates in float32 toward random rotations
        r = update_rotation(r, torch.as_tensor(axis_angle_to_matrix(rng.normal(size=3), 170.0)), momentum=0.999)
    m = r.double().numpy()
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(m) - 1.0) < 1e-6
    with pytest.raises(ValueError):
        update_rotation(r, r, momentum=1.5)


# --------------------------------------------------------------------------- ABM

@pytest.mark.parametrize("s", [0.5, 1.0, 3.0])
@pytest.mark.parametrize("beta", [math.inf, 1.0, math.e])
def test_attention_merge_returns_exactly_consistent_views_unchanged(rng, s, beta):
    j1 = torch.as_tensor(random_hand(rng, 6))
    j2 = s * j1 @ torch.as_tensor(R_TEST).T
    c1, c2 = torch.rand(6, 21, dtype=torch.float64), torch.rand(6, 21, dtype=torch.float64)
    y1, y2 = attention_merge(j1, j2, c1, c2, torch.as_tensor(R_TEST), beta=beta)
    torch.testing.assert_close(y1, j1, atol=1e-9, rtol=0)
    torch.testing.assert_close(y2, j2, atol=1e-9, rtol=0)


def test_attention_merge_beta_inf_takes_the_confident_joint_from_the_other_view(rng):
    j1 = torch.as_tensor(random_hand(rng, 1))
    j2 = j1 @ torch.as_tensor(R_TEST).T
    bad = j1.clone()
    bad[0, 8] += 30.0  # view 1's index tip is wrong, and view 1 knows it is unsure
    c1 = torch.full((1, 21), 0.9, dtype=torch.float64)
    c1[0, 8] = 0.1
    c2 = torch.full((1, 21), 0.5, dtype=torch.float64)
    y1, y2 = attention_merge(bad, j2, c1, c2, R_TEST, scale="bone")  # bone 0-9 untouched: s = 1
    torch.testing.assert_close(y1[0, 8], j1[0, 8])
    torch.testing.assert_close(y2, y1 @ torch.as_tensor(R_TEST).T)


def test_all_joint_scales_beat_the_bone_ratio(rng):
    g1, g2, a, b = _noisy_pairs(rng, 400, R_TEST, noise=6.0, scale_sd=0.03)
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    conf = torch.full((400, 21), 0.5, dtype=torch.float64)
    err = {}
    for method in ("rms", "lsq", "bone"):
        y1, y2 = attention_merge(a, b, conf, conf, R_TEST, scale=method)
        err[method] = ((y1.numpy() - g1) ** 2).sum(-1).mean() ** 0.5 + ((y2.numpy() - g2) ** 2).sum(-1).mean() ** 0.5
    assert err["lsq"] < 0.8 * err["bone"]
    assert err["rms"] < 0.8 * err["bone"]


def test_rms_scale_does_not_shrink_views_that_disagree(rng):
    """With R 40 degrees off, least squares shrinks view 2 by about cos(40°); the RMS ratio
    keeps both views' sizes, so the merged label keeps the teacher's size."""
    hand = torch.as_tensor(random_hand(rng, 8))
    r_off = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 40.0)
    j2 = 2.0 * hand @ torch.as_tensor(R_TEST @ r_off).T  # view 2 disagrees with R by 40 degrees
    rms = relative_scale(hand, j2, R_TEST, "rms").numpy()
    lsq = relative_scale(hand, j2, R_TEST, "lsq").numpy()
    np.testing.assert_allclose(rms, 0.5, rtol=1e-9)
    assert np.all(lsq < 0.5 * 0.95)
    conf = torch.full((8, 21), 0.5, dtype=torch.float64)
    y1, _ = attention_merge(hand, j2, conf, conf, R_TEST, beta=1.0)  # rms by default
    size = lambda x: x.norm(dim=-1).mean()  # noqa: E731
    assert abs(float(size(y1) / size(hand)) - 1.0) < 0.1


def test_relative_scale_guards():
    hand = torch.as_tensor(random_hand(np.random.default_rng(3), 1))
    zeros = torch.zeros_like(hand)
    for method in ("rms", "lsq", "bone"):
        for a, b in ((hand, zeros), (zeros, hand), (zeros, zeros)):
            s = relative_scale(a, b, R_TEST, method)
            assert torch.isfinite(s).all() and bool((s > 0).all())
    # contradictory views (negative least-squares fit) fall back to the RMS ratio
    s = relative_scale(hand, -2.0 * hand @ torch.as_tensor(R_TEST).T, R_TEST)
    torch.testing.assert_close(s, torch.tensor([0.5], dtype=torch.float64))
    with pytest.raises(ValueError):
        relative_scale(hand, hand, R_TEST, "median")


# --------------------------------------------------------------------------- pseudo-labels

def test_pseudo_labels_blend_and_ablation_switches(rng):
    _, _, a, b = _noisy_pairs(rng, 6, R_TEST)
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    c1, c2 = torch.rand(6, 21, dtype=torch.float64), torch.rand(6, 21, dtype=torch.float64)
    r = torch.as_tensor(R_TEST)
    abm = attention_merge(a, b, c1, c2, r)
    rgr = rotation_refine(a, b, r)
    both = pseudo_labels(a, b, c1, c2, r, alpha=0.7)
    for v in range(2):
        torch.testing.assert_close(both[v], 0.7 * abm[v] + 0.3 * rgr[v])
        torch.testing.assert_close(pseudo_labels(a, b, c1, c2, r, use_rgr=False)[v], abm[v])
        torch.testing.assert_close(pseudo_labels(a, b, c1, c2, r, use_abm=False)[v], rgr[v])
        torch.testing.assert_close(pseudo_labels(a, b, c1, c2, r, use_abm=False, use_rgr=False)[v], (a, b)[v])
    with pytest.raises(ValueError):
        pseudo_labels(a, b, c1, c2, r, alpha=1.5)


def test_target_weights_follow_the_teachers_peaks():
    from adapter.teacher import TeacherView, target_weights

    torch.manual_seed(0)
    peaks = torch.randint(0, 32, (3, 21, 2)).float()
    conf_own, conf_other = torch.rand(3, 21), torch.rand(3, 21)
    own = TeacherView(torch.randn(3, 21, 3), conf_own, torch.rand(3, 21, 32, 32), peaks)
    other = TeacherView(torch.randn(3, 21, 3), conf_other, torch.rand(3, 21, 32, 32), peaks.flip(-1))
    assert target_weights("teacher", own, other) is None  # the paper: the teacher's heatmaps
    unit = target_weights("peak", own, other)
    flat = unit.flatten(2).argmax(-1)
    assert torch.equal(flat % 32, peaks[..., 0].long()) and torch.equal(flat // 32, peaks[..., 1].long())
    torch.testing.assert_close(unit.amax(dim=(2, 3)), torch.ones(3, 21))
    label = target_weights("label", own, other)
    torch.testing.assert_close(label.amax(dim=(2, 3)), torch.maximum(conf_own, conf_other))
    with pytest.raises(ValueError, match="weight_3d"):
        target_weights("visibility", own, other)
