import numpy as np
import pytest

from handpose.geometry import axis_angle_to_matrix
from handpose.metrics import dual_m, joint_errors, mono_m, pck, pck_auc


def _hand() -> np.ndarray:
    gt = np.zeros((1, 21, 3))
    gt[0, 9] = [0.0, -80.0, 0.0]  # reference bone of 80 mm
    gt[0, 1:9] = np.arange(1, 9)[:, None] * np.array([10.0, 0.0, 0.0])
    gt[0, 10:] = np.arange(10, 21)[:, None] * np.array([0.0, 0.0, 5.0])
    return gt


def test_mono_m_hand_computed():
    gt1 = _hand()
    gt2 = _hand() + 7.0  # translation does not matter: root-relative
    pred1 = gt1.copy()
    pred1[0, 4] += [3.0, 4.0, 0.0]  # one joint 5 mm off
    pred2 = gt2.copy()
    pred2[0, 12] += [0.0, 0.0, 21.0]  # one joint 21 mm off
    assert mono_m(pred1, pred2, gt1, gt2) == pytest.approx((5.0 / 21 + 21.0 / 21) / 2)


def test_scale_alignment_is_on_by_default_and_switchable():
    gt = _hand()
    pred = gt / 80.0  # the network's scale-free output
    assert mono_m(pred, pred, gt, gt) == pytest.approx(0.0, abs=1e-9)
    raw = joint_errors(pred, gt, scale_align=False)
    np.testing.assert_allclose(raw, np.linalg.norm(gt - pred, axis=-1))


def test_dual_m_hand_computed():
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 90.0)
    gt1 = _hand()
    gt2 = gt1 @ r.T
    pred1 = gt1.copy()
    pred1[0, 4] += [2.0, 0.0, 0.0]
    pred2 = gt2.copy()  # perfect second view
    # fused = average: joint 4 is 1 mm off in both views
    assert dual_m(pred1, pred2, gt1, gt2, r, scale_align=False) == pytest.approx(1.0 / 21)
    # with confidences the perfect view wins
    c1 = np.zeros((1, 21))
    c2 = np.ones((1, 21))
    assert dual_m(pred1, pred2, gt1, gt2, r, c1, c2, scale_align=False) == pytest.approx(0.0, abs=1e-9)


def test_pck_and_auc_hand_computed():
    errors = np.array([10.0, 20.0, 30.0, 40.0, 60.0])
    np.testing.assert_allclose(pck(errors, np.array([15.0, 30.0, 100.0])), [0.2, 0.6, 1.0])
    assert pck_auc(np.array([5.0, 5.0])) == pytest.approx(1.0)
    assert pck_auc(np.array([100.0])) == pytest.approx(0.0)
    # a single 35 mm error: PCK is 0 on [20, 35) and 1 on [35, 50] -> AUC 0.5
    assert pck_auc(np.array([35.0])) == pytest.approx(0.5, abs=1 / 30)
