"""The label-free check's measures and decision on exact geometry (no network)."""

import numpy as np

from adapter.check import CheckRule, decide, label_free_figures, split_holdout
from adapter.predict import ViewPrediction
from handpose.geometry import axis_angle_to_matrix
from tests.support.hands import random_hand


def _views(rng, r, noise_mm=2.0, n=12):
    j1 = random_hand(rng, n)
    j2 = j1 @ r.T + rng.normal(scale=noise_mm, size=j1.shape)
    j2[:, 0] = 0
    c = np.full((n, 21), 0.7)
    uv = np.zeros((n, 21, 2))
    return ViewPrediction(j1, c, uv), ViewPrediction(j2, c, uv)


def test_the_right_rotation_agrees_better_than_a_wrong_one(rng):
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 40.0)
    v1, v2 = _views(rng, r)
    right = label_free_figures(v1, v2, r)
    wrong = label_free_figures(v1, v2, axis_angle_to_matrix(np.array([1.0, 0, 0]), 15.0) @ r)
    assert right["agreement_mm"] < 5 < wrong["agreement_mm"]
    assert right["disagreement_deg"] < 1.0 and abs(wrong["disagreement_deg"] - 15.0) < 1.0
    assert right["epipolar_px"] is None  # no intrinsics given
    assert decide(right, wrong) == (True, [])
    ok, reasons = decide(wrong, right)
    assert not ok and any("agreement_mm worse" in s for s in reasons)


def test_a_collapsed_model_is_refused_by_its_confidence():
    base = {"agreement_mm": 20.0, "disagreement_deg": 30.0, "confidence": 0.6, "epipolar_px": None}
    collapsed = {**base, "agreement_mm": 2.0, "disagreement_deg": 5.0, "confidence": 0.2}
    ok, reasons = decide(collapsed, base)
    assert not ok and reasons == ["confidence worse: 0.200 vs the baseline's 0.600"]
    # Within every tolerance and better on none: no reason to swap.
    same = {**base, "agreement_mm": 20.0 + CheckRule().agreement_mm / 2}
    assert decide(same, base)[0] is False


def test_holdout_is_interleaved_and_deterministic():
    adapt, held = split_holdout(23)
    assert held.tolist() == [4, 9, 14, 19] and len(adapt) == 19 and not set(adapt) & set(held)
