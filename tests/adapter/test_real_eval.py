"""The real-image evaluation (adapter.real_eval) that bench.bench_real, the diagnostics and
these tests share: a set's seam (RealSet), rows and tables, the report's parts and the page,
on a hand-made set (always) and on the shared capture (skipped with a reason where
../shared is absent)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from adapter.data.real_pairs import capture_npz, images_dir
from adapter.real_eval import models, page, report, rows
from adapter.real_eval.predict import select
from adapter.real_eval.sets import RealSet, frames_subsets
from handpose.geometry import axis_angle_to_matrix

HAVE_SHARED = capture_npz().is_file() and images_dir().is_dir()
needs_shared = pytest.mark.skipif(not HAVE_SHARED, reason=f"real capture not here: {capture_npz()} / "
                                  f"{images_dir()} (adapter.paths.shared_dir(); set S2DHAND_SHARED)")


def _hand_set(frames: int = 12, seed: int = 0) -> RealSet:
    """Three views of random hands 50 cm in front, turned 0 / 30 / 70 deg about y, view 1
    missing its first two frames; the crops are empty (the rows never read them)."""
    rng = np.random.default_rng(seed)
    pts0 = rng.normal(0.0, 40.0, (frames, 21, 3)) + np.array([0.0, 0.0, 500.0])
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    rots = [axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), a) for a in (0.0, 30.0, 70.0)]
    centre = np.array([0.0, 0.0, 500.0])
    ref = [(pts0 - centre) @ r.T + centre for r in rots]  # x_c = R_c (x_0 - centre) + centre
    fr = {0: np.arange(frames), 1: np.arange(2, frames), 2: np.arange(frames)}
    return RealSet(name="hands", views=("a", "b", "c"), frames=fr,
                   crops={c: (np.zeros((len(f), 128, 128, 3), np.uint8), np.zeros((len(f), 2, 3)))
                          for c, f in fr.items()},
                   reference={c: ref[c][fr[c]] for c in fr}, K=np.stack([K] * 3),
                   pair_rotations={(a, b): rots[b] @ rots[a].T for a, b in ((0, 1), (0, 2), (1, 2))})


def _perfect(s: RealSet, rotation: np.ndarray | None = None) -> dict:
    """The reference itself as a method's predictions (wrist-aligned 3D, projected 2D)."""
    cams = {}
    for c, g in s.reference.items():
        proj = g @ s.K[c].T
        cams[c] = {"frames": s.frames[c], "joints": g - g[:, :1], "conf": None, "uv": proj[..., :2] / proj[..., 2:]}
    return {"cams": cams, "rotation": rotation}


def test_frames_subsets_split_at_the_training_block():
    parts = frames_subsets((0, 60), np.array([3, 59, 60, 99, 120]))
    assert parts["all"].tolist() == [3, 59, 60, 99, 120]
    assert parts["trained"].tolist() == [3, 59] and parts["held_out"].tolist() == [60, 99, 120]


def test_select_takes_frames_and_keeps_a_missing_confidence():
    pred = {"frames": np.array([2, 5, 7]), "joints": np.arange(3)[:, None] * np.ones((3, 4)), "conf": None,
            "uv": np.arange(3.0)}
    got = select(pred, np.array([5, 7]))
    assert got["frames"].tolist() == [5, 7] and got["conf"] is None
    assert got["joints"][:, 0].tolist() == [1, 2] and got["uv"].tolist() == [1.0, 2.0]


def test_a_set_scores_its_own_reference_zero_per_camera_and_per_pair():
    s = _hand_set()
    assert s.pairs == ((0, 1), (0, 2), (1, 2)) and s.common_frames(0, 1).tolist() == list(range(2, 12))
    np.testing.assert_array_equal(s.reference_at(1, np.array([4])), s.reference[1][2:3])
    methods = {"truth": _perfect(s), "truth, learned R": _perfect(s, s.pair_rotations[(0, 2)])}
    cams = rows.camera_table(s, methods)
    assert list(cams) == ["a", "b", "c"] and cams["b"]["frames"] == 10 and cams["b"]["index"] == 1
    assert cams["c"]["truth"]["mono"] == pytest.approx(0.0, abs=1e-6) and cams["c"]["truth"]["px_2d_median"] < 1e-6
    table = rows.pair_table(s, 0, 2, methods, (0, 6))
    assert set(table) == {"all", "held_out", "trained"} and table["trained"]["truth"]["frames"] == 6
    r = table["all"]["truth, learned R"]
    for k in ("mono_m", "dual_m_paper_r", "dual_m_estimated_r", "dual_m_calibrated_r", "dual_m_learned_r"):
        assert r[k] == pytest.approx(0.0, abs=1e-6), k
    assert r["r_paper_error_deg"] < 1e-4 and r["pair_angle_deg"] == pytest.approx(70.0)
    assert "dual_m_learned_r" not in table["all"]["truth"]
    assert list(rows.pair_table(s, 1, 2, methods)) == ["all"]  # a set without a training block


def test_means_over_pairs_order_the_methods_and_compare_adapted_pairs_like_with_like():
    row = {k: 1.0 for k in rows.MEAN_KEYS}
    pairs = {"0-1": {"methods": {"adapted cross": {**row, "mono_m": 3.0}, "shipped cross": row,
                                 "distilled x": row}},
             "0-2": {"methods": {"shipped cross": {**row, "mono_m": 5.0}, "distilled x": row}}}
    means = report.mean_over_pairs(pairs, "methods", ["cross"])
    assert list(means) == ["shipped cross", "distilled x", "adapted cross", "shipped cross (adapted pairs only)"]
    assert means["shipped cross"]["mono_m"] == 3.0 and means["shipped cross"]["pairs"] == 2
    assert means["shipped cross (adapted pairs only)"]["mono_m"] == 1.0 and means["adapted cross"]["pairs"] == 1


def test_rows_of_runs_that_are_gone_are_carried_and_those_still_there_are_not():
    previous = {"pairs": {"0-1": {"methods": {"adapted cross": {"mono_m": 1.0}, "shipped cross": {"mono_m": 2.0},
                                             "distilled x + adapted": {"mono_m": 3.0}}}},
                "adaptation": {"0-1 (cross)": {"epochs": 2}, "0-1 (distill_x)": {"epochs": 2}}}
    got_rows, gains = report.carried(previous, set())
    assert got_rows == {"0-1": {"adapted cross": {"mono_m": 1.0, "carried": True}}}
    assert gains == {"0-1 (cross)": {"epochs": 2, "carried": True}}
    assert report.carried(previous, {("cross", "0-1")}) == ({}, {})


def test_an_adaptation_record_and_the_commands_that_make_the_report_again():
    r = {k: 1.0 for k in rows.MEAN_KEYS}
    before, after = {**r, "mono_m": 30.0}, {**r, "mono_m": 20.0, "dual_m_learned_r": 18.0, "r_learned_error_deg": 2.0}
    log = {"config": {"epochs": 2, "batch_size": 16, "precision": "fp32"}, "pairs": 96, "adapt_seconds": 120.0,
           "history": [{"loss": 1.0}]}
    rec = report.adaptation_record(log, {"shipped cross": before, "adapted cross": after},
                                   {"shipped cross": before, "adapted cross": after}, "cross")
    assert (rec["steps_per_epoch"], rec["minutes"], rec["precision"]) == (6, 2.0, "fp32")
    assert (rec["mono_m_before"], rec["mono_m_after"], rec["dual_m_learned_r_after"]) == (30.0, 20.0, 18.0)
    lines = report.commands({}, {"0-1 (cross)": rec, "0-3 (cross)": rec}, (0, 60), 400)
    assert lines == [f"{report.BENCH} adapt --model cross --pairs 0-1 0-3 --epochs 2 --batch-size 16", report.BENCH]
    assert report.commands({}, {}, (10, 70), 0) == [f"{report.BENCH} --train-frames 10 70 --synthetic-limit 0"]


def test_a_distillation_command_names_only_its_changed_settings():
    from adapter.distill import DistillConfig

    config = json_ready(DistillConfig())
    assert report.distill_command({"config": config}) == ".venv/bin/python -m adapter distill"
    config["epochs"] = config["epochs"] + 3
    assert (report.distill_command({"config": config})
            == f".venv/bin/python -m adapter distill --epochs {config['epochs']}")


def json_ready(config) -> dict:
    import json

    return json.loads(json.dumps(dataclasses.asdict(config)))


def test_adaptation_means_count_the_pairs_an_adaptation_improved():
    base = [{"model": "cross", "loss_readout": None, "pair": p, "held_out_mono_m": 10.0, "held_out_dual_m": 9.0,
             "all_mono_m": 8.0, "all_dual_m": 7.0} for p in ("0-1", "0-2")]
    adapted = [dict(b, model="adapted, loss_readout 0", loss_readout=0.0, held_out_mono_m=m)
               for b, m in zip(base, (9.0, 11.0))]
    means = report.adaptation_means(base + adapted)
    assert [m["model"] for m in means] == ["cross", "adapted, loss_readout 0"]
    assert means[1]["better_pairs"] == 1 and means[1]["held_out_mono_m"] == 10.0 and means[0]["pairs"] == 2


def test_names_of_the_models_in_the_tables(tmp_path):
    assert (models.method_name("cross"), models.adapted_name("cross")) == ("shipped cross", "adapted cross")
    assert models.adapted_name("distill_fused") == "distilled fused + adapted"
    assert models.run_dir("cross", 0, 1, 30.0, runs=tmp_path) == tmp_path / "cross_readout30_0_1"
    (tmp_path / "distill_a").mkdir()
    (tmp_path / "distill_a" / "detnet_light.pt").write_bytes(b"")
    assert models.distilled_models(tmp_path) == {}  # no distill.json: not finished
    (tmp_path / "distill_a" / "distill.json").write_text('{"config": {}}')
    assert list(models.source_models(tmp_path)) == [*models.SHIPPED, "distill_a"]
    assert models.distill_records(tmp_path) == {"distill_a": {"config": {}}}


def test_the_page_keeps_its_hand_written_notes(tmp_path):
    doc = tmp_path / "real_pairs.md"
    page.write_page(doc, "# tables v1\n")
    assert doc.read_text() == "# tables v1\n"
    doc.write_text(doc.read_text() + f"\n{page.NOTES_MARKER}\nwhat we learnt\n")
    page.write_page(doc, "# tables v2\n")
    assert doc.read_text() == f"# tables v2\n\n{page.NOTES_MARKER}\nwhat we learnt\n"
    assert page.fmt(None) == page.fmt(float("nan")) == "-" and page.fmt(1.26) == "1.3"


def test_the_page_of_a_report_has_every_table():
    s = _hand_set()
    methods = {"MediaPipe (world)": _perfect(s), "shipped cross": _perfect(s)}
    pairs = {}
    for a, b in s.pairs:
        t = rows.pair_table(s, a, b, methods, (0, 6))
        pairs[f"{a}-{b}"] = {"cams": [s.views[a], s.views[b]], "angle_deg": t["all"]["shipped cross"]["pair_angle_deg"],
                             "methods": t["all"], "held_out": t["held_out"], "trained": t["trained"]}
    machine = {"cpu": "x", "cores": 2, "load_1min": 1.0, "date": "today"}
    rep = {"reference": {"frames_valid": 12, "frames": 12, "mean_views_per_point": 3.0, "reprojection_px_median": 0.1,
                         "reprojection_px_p90": 0.2},
           "methods": dict.fromkeys(methods, ""), "cameras": rows.camera_table(s, methods), "pairs": pairs,
           **{k: report.mean_over_pairs(pairs, part, ["cross"])
              for k, part in (("mean", "methods"), ("mean_held_out", "held_out"), ("mean_trained", "trained"))},
           "train_frames": [0, 6], "frames_in_subsets": {"all": 12, "held_out": 6, "trained": 6}, "distillations": {},
           "stb": {"shipped cross": {"left": 1.0, "right": 2.0, "fused": 1.5}}, "synthetic": {}, "synthetic_limit": 400,
           "adaptation": {}, "commands": [report.BENCH], "machine": machine, "machine_end": machine}
    text = page.markdown(rep)
    for heading in ("## Per camera", "## Per pair", "## Mean over pairs", "### Mean over pairs, held-out frames",
                    "### The real STB pair", "## Commands"):
        assert heading in text, heading
    assert "| c | 12 | 0.0 (0.0 px) | 0.0 (0.0 px) |" in text and "| 0-2 | 70° | 12 | shipped cross |" in text
    assert page.CAVEAT in text and "not measured" in text


# --------------------------------------------------------------------- the shared capture


@pytest.fixture(scope="module")
def capture_set():
    from adapter.real_eval.capture import load_capture_set

    return load_capture_set()


@needs_shared
def test_the_capture_set_holds_the_crops_and_reference_every_method_gets(capture_set):
    from adapter.data.real_pairs import crop_frame

    capture, ref, s = capture_set
    assert s.views == capture.cams and s.pairs == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    for c in range(4):
        images, affines = s.crops[c]
        assert len(s.frames[c]) > 50 and images.shape == (len(s.frames[c]), 128, 128, 3) and affines.shape[1:] == (2, 3)
        assert ref.valid[s.frames[c]].all() and np.isfinite(s.reference[c]).all()
        np.testing.assert_array_equal(s.reference[c], ref.joints[c, s.frames[c]])
    image, affine = crop_frame(capture, images_dir(), 2, int(s.frames[2][5]))
    assert np.array_equal(s.crops[2][0][5], image) and np.array_equal(s.crops[2][1][5], affine)
    np.testing.assert_allclose(s.pair_rotations[(1, 3)], capture.pair_rotation(1, 3))


@needs_shared
def test_mediapipe_on_the_capture_is_close_to_its_own_reference_in_2d(capture_set):
    from adapter.real_eval.capture import mediapipe_predictions

    capture, _, s = capture_set
    pred = mediapipe_predictions(capture, s.frames)
    assert pred["rotation"] is None and set(pred["cams"]) == set(s.frames)
    row = rows.camera_row(pred["cams"][0], s.reference[0], s.K[0])
    assert row["frames"] == len(s.frames[0]) and row["px_2d_median"] < 8.0 and 5.0 < row["mono"] < 100.0


@needs_shared
def test_a_checkpoint_on_a_few_crops_of_the_capture_is_cached(capture_set, tmp_path):
    from adapter.paths import DEFAULT_CHECKPOINT
    from adapter.real_eval.predict import model_predictions

    _, _, s = capture_set
    few = dataclasses.replace(s, frames={c: f[:3] for c, f in s.frames.items()},
                              crops={c: (im[:3], af[:3]) for c, (im, af) in s.crops.items()},
                              reference={c: r[:3] for c, r in s.reference.items()})
    first = model_predictions(DEFAULT_CHECKPOINT, few, (0, 2), cache_dir=tmp_path)
    assert list(first["cams"]) == [0, 2] and len(list(tmp_path.glob("*.npz"))) == 1
    p = first["cams"][2]
    assert p["joints"].shape == (3, 21, 3) and p["conf"].shape == (3, 21) and p["uv"].shape == (3, 21, 2)
    np.testing.assert_allclose(p["joints"][:, 0], 0.0, atol=1e-9)  # wrist-aligned
    again = model_predictions(DEFAULT_CHECKPOINT, few, (0, 2), cache_dir=tmp_path)
    for k in ("frames", "joints", "conf", "uv"):
        np.testing.assert_array_equal(again["cams"][2][k], p[k])
