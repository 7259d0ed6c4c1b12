import numpy as np
import pytest

from adapter.evaluate import CameraPredictions, evaluate_predictions, markdown_table
from handpose.geometry import axis_angle_to_matrix
from tests.support.hands import random_hand


def _planted(rng):
    frames = np.arange(10)
    gt_a = random_hand(rng, 10)
    gt_a[:, 9] = [0.0, -80.0, 0.0]
    r_ab = axis_angle_to_matrix(np.array([0.0, 1.0, 0.2]), 70.0)
    r_ac = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 150.0)
    gt_b, gt_c = gt_a @ r_ab.T, gt_a @ r_ac.T
    vis = np.ones((10, 21), bool)
    pred_c = gt_c.copy()
    pred_c[:, 20] += [0.0, 0.0, 21.0]  # one joint 21 mm off in every frame of camera c
    vis_c = vis.copy()
    vis_c[:, 20] = False  # ... and that joint is the occluded one
    cams = {"a": CameraPredictions(frames, gt_a.copy(), np.ones((10, 21)), gt_a, vis),
            "b": CameraPredictions(frames, gt_b * 0.5 / 80.0, np.ones((10, 21)), gt_b, vis),  # scale-free
            "c": CameraPredictions(frames, pred_c, np.ones((10, 21)), gt_c, vis_c)}
    return cams


def test_planted_predictions_give_hand_computed_figures(rng):
    report = evaluate_predictions(_planted(rng))
    assert report["cameras"]["a"]["mono"] == pytest.approx(0.0, abs=1e-9)
    assert report["cameras"]["b"]["mono"] == pytest.approx(0.0, abs=1e-9)  # scale alignment
    assert report["cameras"]["c"]["mono"] == pytest.approx(1.0)  # 21 mm on 1 of 21 joints
    assert report["cameras"]["c"]["occluded_mm"] == pytest.approx(21.0)
    assert report["cameras"]["c"]["visible_mm"] == pytest.approx(0.0, abs=1e-9)
    ab = report["pairs"]["a-b"]
    assert ab["mono_m"] == pytest.approx(0.0, abs=1e-9)
    assert ab["dual_m"] == pytest.approx(0.0, abs=1e-9)
    assert ab["r_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert ab["r_true_angle_deg"] == pytest.approx(70.0)
    assert ab["r_estimate_method"] == "3d_robust"  # no 2D joints planted: the 3D route
    assert ab["r_estimate_error_deg"] == pytest.approx(0.0, abs=1e-6)
    ac = report["pairs"]["a-c"]
    assert ac["mono_m"] == pytest.approx(0.5)
    assert ac["dual_m_true_r"] == pytest.approx(0.5)  # averaged: 10.5 mm on one joint, both views
    assert ac["r_error_deg"] > 0.0  # the outlier joint tilts the Kabsch estimate a little
    assert report["per_joint_mm"]["little_tip"] == pytest.approx(21.0 / 3)
    assert report["auc_20_50"] < 1.0


def test_markdown_table_lists_every_pair(rng):
    report = evaluate_predictions(_planted(rng))
    table = markdown_table({"h1": report, "h2": report}, "t")
    for pair in ("a-b", "a-c", "b-c", "mean"):
        assert f"| {pair} |" in table
