"""End to end on tiny generated sets: render -> pre-train -> evaluate -> adapt.

Every test that needs the generated sets and the pre-trained tiny model is marked slow (the
fixtures alone take about half a minute on 2 cores and each adaptation tens of seconds);
`make test-quick` covers the adaptation loop on in-memory pairs instead (test_adapt_log).
"""

import json
from pathlib import Path

import numpy as np
import pytest

from adapter.data.__main__ import main as data_cli
from adapter.evaluate import main as evaluate_cli
from adapter.pretrain import PretrainConfig, pretrain

RIGS = Path(__file__).resolve().parents[2] / "rigs"


@pytest.fixture(scope="session")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    assert data_cli(["synth", "--domain", "source", "--count", "40", "--test-frac", "0", "--out",
                     str(root / "source"), "--workers", "1", "--quiet", "--seed", "5"]) == 0
    assert data_cli(["synth", "--domain", "headset", "--rig", str(RIGS / "headset1.json"), "--frames", "40",
                     "--test-frac", "0.25", "--train-frac", "0", "--out", str(root / "h1"),
                     "--workers", "1", "--quiet", "--seed", "5"]) == 0
    return root


@pytest.fixture(scope="session")
def tiny_model(tiny_sets):
    summary = pretrain(PretrainConfig(data=(str(tiny_sets / "source"),), out=str(tiny_sets / "pre"),
                                      epochs=1, batch_size=8, warmup_steps=1, precision="fp32"))
    return Path(summary["checkpoint"])


@pytest.mark.slow
def test_evaluate_reports_every_camera_pair(tiny_sets, tiny_model, tmp_path, capsys):
    out = tmp_path / "baseline"
    assert evaluate_cli(["--checkpoint", str(tiny_model), "--data", str(tiny_sets / "h1"),
                         "--out", str(out)]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    report = record["reports"]["h1"]
    assert len(report["cameras"]) == 4 and len(report["pairs"]) == 6
    for pair in report["pairs"].values():
        assert pair["frames"] == 10
        assert pair["mono_m"] > 0 and pair["dual_m"] > 0
        assert 0 <= pair["r_error_deg"] <= 180
        assert 0 < pair["r_true_angle_deg"] < 90  # the rig's neighbouring cameras
    assert "| mean |" in out.with_suffix(".md").read_text()
    assert "summary h1: Mono-M" in capsys.readouterr().out


def _pairs_without_labels(tiny_sets, dst: Path) -> Path:
    """The adapt split of cam pair (top_left, top_right) as a bare folder of pairs: images
    only, no annotation file anywhere, so adaptation cannot read a label even by mistake."""
    import shutil

    import numpy as np

    from adapter.data.datasets import load_annotations

    root = tiny_sets / "h1"
    ann = load_annotations(root, "adapt")
    for view, cam in (("view1", "top_left"), ("view2", "top_right")):
        (dst / view).mkdir(parents=True)
        for image, camera, frame in zip(ann["image"], ann["camera"], ann["frame"]):
            if camera == cam:
                shutil.copy(root / str(image), dst / view / f"{int(frame):06d}.png")
    assert not list(dst.rglob("*.npz")) and np.unique(ann["camera"]).size == 4
    return dst


@pytest.mark.slow
def test_adaptation_on_unlabeled_pairs_lowers_the_pseudo_label_loss(tiny_sets, tiny_model, tmp_path):
    from adapter.adapt import AdaptConfig, adapt
    from adapter.checkpoint import load_checkpoint

    folder = _pairs_without_labels(tiny_sets, tmp_path / "pairs")
    cfg = AdaptConfig(checkpoint=str(tiny_model), data=str(folder), out=str(tmp_path / "run"),
                      epochs=2, batch_size=8, n_init=1000, precision="fp32", rgr_iters=5)
    summary = adapt(cfg)
    assert summary["finished"] and summary["pairs"] == 30
    first, last = summary["history"][0]["loss"], summary["history"][-1]["loss"]
    assert last < first
    model, payload = load_checkpoint(summary["checkpoint"])
    r = payload["rotation"].numpy()
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert payload["n_pairs"] == 30 and len(payload["pairs_fingerprint"]) == 64


@pytest.mark.slow
def test_weight_3d_changes_where_the_3d_targets_count(tiny_sets, tiny_model, tmp_path):
    from adapter.adapt import AdaptConfig, adapt, load_pairs

    pairs = load_pairs(str(tiny_sets / "h1"), "adapt", ("top_left", "bottom_left"))
    base = dict(checkpoint=str(tiny_model), data=str(tiny_sets / "h1"), cams=("top_left", "bottom_left"),
                epochs=1, batch_size=8, precision="fp32", rgr_iters=3, stop_after=1)
    first = {}
    for kind in ("teacher", "peak"):
        adapt(AdaptConfig(out=str(tmp_path / kind), weight_3d=kind, **base), pairs=pairs)
        log = json.loads((tmp_path / kind / "log.json").read_text())
        assert log["config"]["weight_3d"] == kind
        first[kind] = log["steps"][0]
    # same first teacher, pairs and labels: the heatmap term is equal, the weighted 3D term is not
    assert first["peak"]["heatmap"] == pytest.approx(first["teacher"]["heatmap"], rel=1e-6)
    assert first["peak"]["location"] != pytest.approx(first["teacher"]["location"], rel=0.05)


def test_a_state_from_before_a_setting_existed_resumes_as_it_ran(tmp_path):
    from adapter.adapt import AdaptConfig, StaleStateError, adapt, check_resumable, config_record

    old = {k: v for k, v in config_record(AdaptConfig()).items() if k != "weight_3d"}  # written before it existed
    state = {"adapt_config": old, "source_sha256": "abc"}
    check_resumable(state, AdaptConfig(), "abc", tmp_path / "last.pt")  # it ran as weight_3d="teacher"
    with pytest.raises(StaleStateError, match="weight_3d"):
        check_resumable(state, AdaptConfig(weight_3d="peak"), "abc", tmp_path / "last.pt")
    with pytest.raises(ValueError, match="weight_3d must be one of"):  # refused before any work
        adapt(AdaptConfig(weight_3d="visibility", out=str(tmp_path / "never")))
    assert not (tmp_path / "never").exists()


@pytest.mark.slow
def test_adaptation_resumes_bit_for_bit(tiny_sets, tiny_model, tmp_path):
    import torch

    from adapter.adapt import AdaptConfig, adapt, load_pairs
    from adapter.checkpoint import load_checkpoint

    pairs = load_pairs(str(tiny_sets / "h1"), "adapt", ("top_left", "bottom_left"), limit=16)
    base = dict(checkpoint=str(tiny_model), data=str(tiny_sets / "h1"), cams=("top_left", "bottom_left"),
                epochs=2, batch_size=8, precision="fp32", rgr_iters=3)
    full = adapt(AdaptConfig(out=str(tmp_path / "a"), **base), pairs=pairs)
    part = adapt(AdaptConfig(out=str(tmp_path / "b"), stop_after=3, **base), pairs=pairs)  # mid-epoch 2
    assert not part["finished"]
    resumed = adapt(AdaptConfig(out=str(tmp_path / "b"), **base), resume=True, pairs=pairs)
    a, pa = load_checkpoint(full["checkpoint"])
    b, pb = load_checkpoint(resumed["checkpoint"])
    for (key, ta), tb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(ta, tb), key
    assert torch.equal(pa["rotation"], pb["rotation"])


# The experiment runner's bookkeeping needs one batch (--limit 8); fp32 (--precision fp32): the
# same on every machine (auto would time bf16 where it is native; emulated, it is minutes a step).
@pytest.mark.slow
def test_resume_refuses_a_state_from_another_model_or_config(tiny_sets, tiny_model, tmp_path, capsys):
    """A retrained model saved under the old name must not pick up the old run's state (it
    did: the runner's work folder handed back the previous model's adapted weights)."""
    import shutil

    from adapter.adapt import AdaptConfig, StaleStateError, adapt, load_pairs
    from adapter.experiments import main as experiments_cli

    pairs = load_pairs(str(tiny_sets / "h1"), "adapt", ("top_left", "bottom_left"), limit=16)
    model = tmp_path / "model.pt"
    shutil.copy(tiny_model, model)
    base = dict(checkpoint=str(model), data=str(tiny_sets / "h1"), cams=("top_left", "bottom_left"),
                out=str(tmp_path / "run"), epochs=1, batch_size=8, precision="fp32", rgr_iters=3)
    done = adapt(AdaptConfig(**base), pairs=pairs)
    assert done["finished"] and len(done["source_sha256"]) == 64
    with pytest.raises(StaleStateError, match="other settings .*alpha"):
        adapt(AdaptConfig(**{**base, "alpha": 0.5}), resume=True, pairs=pairs)
    assert adapt(AdaptConfig(**{**base, "epochs": 2}), resume=True, pairs=pairs)["finished"]  # extending is fine
    model.write_bytes(model.read_bytes() + b"\0")  # same name, other bytes (torch ignores the tail)
    with pytest.raises(StaleStateError, match="another pre-trained model"):
        adapt(AdaptConfig(**{**base, "epochs": 2}), resume=True, pairs=pairs)
    # the runner starts such a cell afresh instead of reporting the old model's result
    args = ["table2", "--pretrained", f"cross={model}", "--data", str(tiny_sets / "h1"), "--out",
            str(tmp_path / "t2"), "--work", str(tmp_path / "work"), "--epochs", "1", "--batch-size", "8",
            "--limit", "8", "--pairs", "top_left-bottom_right", "--precision", "fp32"]
    assert experiments_cli(args) == 0
    (tmp_path / "t2" / "cells" / "cross_h1_top_left-bottom_right.json").unlink()
    model.write_bytes(model.read_bytes() + b"\0")
    capsys.readouterr()
    assert experiments_cli(args) == 0
    assert "starting afresh" in capsys.readouterr().out


# The experiment runner's bookkeeping needs one batch (--limit 8); fp32 (--precision fp32): the
# same on every machine (auto would time bf16 where it is native; emulated, it is minutes a step).
@pytest.mark.slow
def test_experiment_runner_skips_finished_cells(tiny_sets, tiny_model, tmp_path, capsys):
    from adapter.experiments import main as experiments_cli

    args = ["table2", "--pretrained", f"cross={tiny_model}", "--data", str(tiny_sets / "h1"),
            "--out", str(tmp_path / "table2"), "--work", str(tmp_path / "work"), "--epochs", "1", "--batch-size", "8",
            "--limit", "8", "--pairs", "top_left-bottom_right", "--precision", "fp32"]
    assert experiments_cli(args) == 0
    cells = json.loads((tmp_path / "table2.json").read_text())
    assert len(cells) == 1 and cells[0]["pair"] == "top_left-bottom_right"
    assert cells[0]["s2dhand"]["frames"] == 10 and "dual_m_learned_r" in cells[0]["s2dhand"]
    assert "| cross | h1 | top_left-bottom_right |" in (tmp_path / "table2.md").read_text()
    capsys.readouterr()
    assert experiments_cli(args) == 0
    assert "done, skipped" in capsys.readouterr().out
    # other pre-trained bytes for the same setting (a model file replaced since): the finished
    # cell no longer belongs to the table, and the runner says so instead of counting it
    from adapter.errors import StaleStateError

    replaced = tmp_path / "replaced.pt"
    replaced.write_bytes(tiny_model.read_bytes() + b"\0")
    cell = tmp_path / "table2" / "cells" / "cross_h1_top_left-bottom_right.json"
    before = cell.read_bytes()
    with pytest.raises(StaleStateError, match="another pre-trained model"):
        experiments_cli([a if a != f"cross={tiny_model}" else f"cross={replaced}" for a in args])
    assert cell.read_bytes() == before  # nothing lost


# The experiment runner's bookkeeping needs one batch (--limit 8); fp32 (--precision fp32): the
# same on every machine (auto would time bf16 where it is native; emulated, it is minutes a step).
@pytest.mark.slow
def test_ablation_reuses_the_identical_table2_cell(tiny_sets, tiny_model, tmp_path, capsys):
    from adapter.experiments import main as experiments_cli

    common = ["--pretrained", f"cross={tiny_model}", "--data", str(tiny_sets / "h1"), "--work", str(tmp_path / "work"),
              "--epochs", "1", "--batch-size", "8", "--limit", "8", "--pairs", "top_left-bottom_right",
              "--precision", "fp32"]
    assert experiments_cli(["table2", "--out", str(tmp_path / "table2"), *common]) == 0
    assert experiments_cli(["table3", "--out", str(tmp_path / "table3"), *common, "--variants", "both", "none",
                            "--reuse", str(tmp_path / "table2" / "cells")]) == 0
    out = capsys.readouterr().out
    assert "_both: same run as" in out and "_none: adapting" in out
    cells = {c["variant"]: c for c in json.loads((tmp_path / "table3.json").read_text())}
    assert set(cells) == {"both", "none"}
    assert cells["none"]["config"]["use_abm"] is False and cells["none"]["config"]["use_rgr"] is False
    assert "| cross | improved in both |" in (tmp_path / "table3.md").read_text()


@pytest.mark.slow
def test_study_writes_figures_and_tables(tiny_sets, tiny_model, tmp_path):
    from adapter.study import main as study_cli

    out = tmp_path / "study"
    assert study_cli(["--checkpoint", str(tiny_model), "--data", str(tiny_sets / "h1"), "--out", str(out),
                      "--cache", str(tmp_path / "cache")]) == 0
    result = json.loads(out.with_suffix(".json").read_text())
    assert len(result["pairs"]) == 6
    assert [r["n"] for r in result["fig6"]] == [10, 30]  # 30 adapt frames: larger N left out
    total = sum(r["pairs"] for r in result["fig7"]["r0"]["intervals"])
    assert total == 6 * 30
    for suffix in ("_fig6.png", "_fig7.png"):
        assert (tmp_path / f"study{suffix}").stat().st_size > 1000
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2  # adapt and test, reused on a rerun


@pytest.mark.slow
def test_a_step_with_a_non_finite_gradient_is_skipped_not_taken(tiny_sets, tiny_model, tmp_path, monkeypatch):
    """One inf in the loss must not reach Adam, the teacher or R: the step is logged as skipped."""
    import torch

    import adapter.adapt as A
    from adapter.checkpoint import load_checkpoint

    pairs = A.load_pairs(str(tiny_sets / "h1"), "adapt", ("top_left", "bottom_left"), limit=16)
    calls = {"n": 0}
    plain = A.step_loss  # the student's forward and loss (adapter.runtime)

    def loss_with_one_inf(*args, **kw):
        terms = plain(*args, **kw)
        calls["n"] += 1
        return terms._replace(total=terms.total * float("inf")) if calls["n"] == 2 else terms

    monkeypatch.setattr(A, "step_loss", loss_with_one_inf)
    summary = A.adapt(A.AdaptConfig(checkpoint=str(tiny_model), data=str(tiny_sets / "h1"),
                                    cams=("top_left", "bottom_left"), out=str(tmp_path / "run"), epochs=1,
                                    batch_size=8, precision="fp32", rgr_iters=3), pairs=pairs)
    assert summary["finished"] and summary["history"][0]["skipped_steps"] == 1
    assert np.isfinite(summary["history"][0]["loss"])
    steps = json.loads((tmp_path / "run" / "log.json").read_text())["steps"]
    assert [s["step"] for s in steps if s["skipped"]] == [1] and steps[1]["loss"] is None  # inf is logged as null
    model, payload = load_checkpoint(summary["checkpoint"])
    assert all(bool(torch.isfinite(t).all()) for t in model.state_dict().values() if t.is_floating_point())
    assert np.isfinite(payload["rotation"].numpy()).all()


@pytest.mark.slow
def test_the_in_domain_diagnosis_changes_settings_not_code(tiny_sets, tiny_model, tmp_path):
    """diagnostics.in_domain_cell is a thin caller of adapt: the true R as R0,
    oracle labels, frozen BatchNorm, one loss term, no bone normalisation, all through
    adapt's settings and injection points, and the adapter's functions stay its own."""
    import torch

    import adapter.adapt as A
    import adapter.loss as L
    from adapter.checkpoint import load_checkpoint
    from adapter.evaluate import predict_split, true_rotation
    from diagnostics import in_domain_cell as cell

    before = (A.s2dhand.pseudo_labels, L.location_targets, L.WEIGHTS, torch.nn.BatchNorm2d.train)
    cams = ["top_left", "bottom_left"]
    args = ["--checkpoint", str(tiny_model), "--data", str(tiny_sets / "h1"), "--cams", *cams, "--oracle-r0",
            "--oracle-fraction", "1", "--frozen-bn", "--only", "3d", "--no-bone-norm", "--fp32", "--limit", "0",
            "--batch-size", "8", "--rgr-iters", "2", "--n-init", "30",
            "--out-dir", str(tmp_path / "results"), "--work", str(tmp_path / "work")]
    assert cell.main(args) == 0
    assert (A.s2dhand.pseudo_labels, L.location_targets, L.WEIGHTS, torch.nn.BatchNorm2d.train) == before
    name = ("detnet_light_top_left-bottom_left_oracle_r0_frozen_bn_only_3d_no_bone_norm_oracle1_fp32_1ep_0"
            "_8batch_size_2rgr_iters_30n_init")
    result = json.loads((tmp_path / "results" / f"{name}.json").read_text())
    assert result["baseline"]["frames"] == 10 and "dual_m_learned_r" in result["s2dhand"]
    log = json.loads((tmp_path / "work" / name / "log.json").read_text())
    c = log["config"]
    assert (c["freeze_bn"], c["bone_norm"], c["loss_heatmap"], c["precision"]) == (True, False, 0.0, "fp32")
    p = predict_split(load_checkpoint(tiny_model)[0], tiny_sets / "h1", "test", cameras=cams)
    np.testing.assert_allclose(log["rotation0"], true_rotation(p[cams[0]], p[cams[1]]), atol=1e-12)
    # BatchNorm frozen: the student never updates its statistics; the teacher's average of
    # equal values moves only by rounding
    pre = load_checkpoint(tiny_model)[0].state_dict()
    student = torch.load(tmp_path / "work" / name / "last.pt", weights_only=True)["state_dict"]
    adapted = load_checkpoint(log["checkpoint"])[0].state_dict()
    stats = [k for k in pre if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(pre[k], student[k]) for k in stats)
    assert all(torch.allclose(pre[k], adapted[k], rtol=1e-5, atol=1e-6) for k in stats)
