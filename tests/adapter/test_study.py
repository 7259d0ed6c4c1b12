"""adapter.study (Fig. 6 / Fig. 7 numerics) and the experiment runner's variant bookkeeping."""

import json
import math

import numpy as np

from adapter.evaluate import CameraPredictions, true_rotation
from adapter.experiments import VARIANTS, find_reusable, variant_table
from adapter.study import by_interval, initialisation_curve, pseudo_label_errors
from handpose.geometry import axis_angle_to_matrix, rotation_angle
from tests.support.hands import random_hand


def _views(rng, n, r, noise):
    g1 = random_hand(rng, n)
    g2 = g1 @ r.T
    preds = []
    for g in (g1, g2):
        p = (g + rng.normal(scale=noise, size=g.shape)) / 80.0  # scale-free, like the network
        p[:, 0] = 0.0
        preds.append(p)
    frames = np.arange(n)
    conf = [rng.uniform(0.2, 1.0, size=(n, 21)) for _ in range(2)]
    vis = np.ones((n, 21), bool)
    return (CameraPredictions(frames, preds[0], conf[0], g1, vis),
            CameraPredictions(frames, preds[1], conf[1], g2, vis))


def test_pseudo_labels_exact_on_consistent_views():
    rng = np.random.default_rng(0)
    r = axis_angle_to_matrix(np.array([0.1, 0.7, -0.2]), 40.0)
    a, b = _views(rng, 16, r, noise=0.0)
    assert rotation_angle(true_rotation(a, b), r) < 1e-6
    errs = pseudo_label_errors(a, b, r)
    for k in ("teacher", "abm", "rgr", "abm_rgr"):
        assert errs[k].shape == (16,)
        assert errs[k].max() < 1e-6, k


def test_merging_with_the_true_rotation_beats_the_noisy_teacher():
    rng = np.random.default_rng(1)
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.1]), 35.0)
    a, b = _views(rng, 64, r, noise=8.0)
    errs = pseudo_label_errors(a, b, r, beta=1.0)  # plain average of two independent noises
    assert errs["abm"].mean() < 0.85 * errs["teacher"].mean()
    wrong = axis_angle_to_matrix(np.array([0.0, 1.0, 0.1]), -15.0)  # 50 deg off
    assert pseudo_label_errors(a, b, wrong, beta=1.0)["abm"].mean() > errs["teacher"].mean()


def test_by_interval_partitions_the_pairs():
    teacher = np.array([10.0, 45.0, 50.0, 90.0, 200.0])
    rows = by_interval(teacher, {"teacher": teacher, "x": teacher / 2})
    assert sum(r["pairs"] for r in rows) == 5
    mid = next(r for r in rows if r["interval_mm"] == [40.0, 55.0])
    assert mid["pairs"] == 2 and mid["x"] == 23.75
    assert all(r["x"] is None for r in rows if r["pairs"] == 0)


def test_initialisation_curve_converges_with_n():
    rng = np.random.default_rng(2)
    r = axis_angle_to_matrix(np.array([0.5, 0.2, 0.3]), 50.0)
    a, b = _views(rng, 300, r, noise=15.0)
    ta, tb = _views(rng, 20, r, noise=15.0)
    rows = initialisation_curve(a, b, ta, tb, r, ns=(10, 300, 1000))
    assert [row["n"] for row in rows] == [10, 300]  # N beyond the data is left out
    assert rows[-1]["paper_r_error_deg"] < 2.0 and rows[-1]["robust_r_error_deg"] < 2.0
    assert rows[-1]["paper_r_error_deg"] <= rows[0]["paper_r_error_deg"]


def _cell(variant, config, mono=60.0, dual=55.0):
    return {"setting": "cross", "headset": "h1", "pair": "a-b", "variant": variant, "config": config,
            "baseline": {"mono_m": 62.0, "dual_m": 56.0}, "s2dhand": {"mono_m": mono, "dual_m": dual}}


def test_reuse_finds_only_the_identical_run(tmp_path):
    config = {"alpha": 0.7, "beta": math.inf, "use_abm": True, "out": "runs/x"}
    (tmp_path / "c.json").write_text(json.dumps({**_cell("", config), "source_sha256": "aa"}))
    (tmp_path / "d.json").write_text(json.dumps(_cell("", {**config, "alpha": 0.3})))  # no hash recorded
    same = {**config, "out": "runs/elsewhere"}
    assert find_reusable([tmp_path], "cross", "h1", "a-b", same, "aa") == tmp_path / "c.json"
    assert find_reusable([tmp_path], "cross", "h1", "a-b", {**same, "alpha": 0.5}, "aa") is None
    assert find_reusable([tmp_path], "in", "h1", "a-b", same, "aa") is None
    # the same file name with other bytes (a retrained model) is another run
    assert find_reusable([tmp_path], "cross", "h1", "a-b", same, "bb") is None
    assert find_reusable([tmp_path], "cross", "h1", "a-b", {**same, "alpha": 0.3}, "aa") is None


def test_variant_table_ranks_and_counts():
    cells = [_cell("none", {}, 61.0, 56.5), _cell("abm", {}, 60.0, 55.0), _cell("rgr", {}, 60.5, 55.5),
             _cell("both", {}, 59.0, 54.0)]
    table = variant_table(cells, list(VARIANTS["table3"]))
    assert "| cross | h1 | a-b | 62.0 / 56.0 | 61.0 / 56.5 | 60.0 / 55.0 | 60.5 / 55.5 | 59.0 / 54.0 |" in table
    assert "| cross | improved in both | | | 0/1 | 1/1 | 1/1 | 1/1 |" in table


def test_mean_pose_floor():
    from adapter.study import mean_pose_error

    rng = np.random.default_rng(4)
    r = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 20.0)
    a, _ = _views(rng, 8, r, noise=0.0)
    assert mean_pose_error(a) > 1.0  # different hands: a constant pose is wrong
    same = CameraPredictions(a.frames, a.pred, a.conf, np.broadcast_to(a.gt[:1], a.gt.shape).copy(), a.visible)
    assert mean_pose_error(same) < 1e-9
