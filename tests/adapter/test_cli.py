"""`python -m adapter`: one error boundary for every command (the adapter's own errors are
one line on stderr and exit 1, nothing written; a bug keeps its traceback), and settings
that reach the run from the command line (the options are built from the configs)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from adapter.__main__ import COMMANDS
from adapter.__main__ import main as adapter_cli
from adapter.cli import add_config_arguments, config_from_args, setting
from tests.support.tiny import dot_pairs, seed0_model

REPO = Path(__file__).resolve().parents[2]


def _one_error_line(capsys) -> str:
    """The one `error:` line on stderr (a progress bar may stand before it), no traceback."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in err and err.rstrip().endswith(lines[0]), err
    return lines[0]


def test_a_corrupt_checkpoint_is_one_line_and_exit_1_in_a_real_process(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a torch file")
    out = tmp_path / "report" / "baseline"
    run = subprocess.run([sys.executable, "-m", "adapter", "evaluate", "--checkpoint", str(bad), "--data",
                          str(tmp_path / "h1"), "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=120)
    assert run.returncode == 1
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: checkpoint {bad} is corrupt"), run.stderr
    assert "Traceback" not in run.stderr and not out.parent.exists()


def test_a_missing_data_set_is_one_line_and_nothing_is_written(tmp_path, capsys):
    model = seed0_model(tmp_path / "model.pt")
    out = tmp_path / "report" / "baseline"
    assert adapter_cli(["evaluate", "--checkpoint", str(model), "--data", str(tmp_path / "nowhere"),
                        "--out", str(out)]) == 1
    assert "meta.json missing" in _one_error_line(capsys) and not out.parent.exists()
    run = tmp_path / "run"
    assert adapter_cli(["adapt", "--checkpoint", str(model), "--data", str(tmp_path / "nowhere"),
                        "--out", str(run)]) == 1
    assert str(tmp_path / "nowhere") in _one_error_line(capsys) and not run.exists()


def test_a_setting_out_of_range_is_one_line_before_any_work(tmp_path, capsys):
    run = tmp_path / "run"
    assert adapter_cli(["adapt", "--alpha", "2", "--out", str(run)]) == 1
    assert _one_error_line(capsys) == "error: alpha must be in [0, 1], got 2.0" and not run.exists()
    pairs = _pair_folder(tmp_path / "pairs", 3)
    model = seed0_model(tmp_path / "model.pt")
    assert adapter_cli(["adapt", "--checkpoint", str(model), "--data", str(pairs), "--batch-size", "4",
                        "--out", str(run)]) == 1
    assert "3 pairs is less than one batch of 4" in _one_error_line(capsys) and not run.exists()


@pytest.mark.parametrize("body,expect", [
    ("from adapter.data.rig import load_rig\n    load_rig('no/such_rig.json')", "rig file not found: no/such_rig.json"),
    ("from adapter.errors import PlacementError\n    raise PlacementError('no placement\\nfits')",
     "no placement fits"),
    ("from adapter.export.sources import read_rotation\n    read_rotation('no/r.json')", "rotation file not found"),
])
def test_rig_placement_and_bundle_errors_are_one_line(tmp_path, monkeypatch, capsys, body, expect):
    module = "failing_" + tmp_path.name  # one module name per case: imported modules are cached
    (tmp_path / f"{module}.py").write_text(f"def main(argv):\n    {body}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(COMMANDS, "failing", (module, "a command whose input is wrong"))
    assert adapter_cli(["failing"]) == 1
    assert expect in _one_error_line(capsys)


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    (tmp_path / "buggy_command.py").write_text("def main(argv):\n    return {}['missing']\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(COMMANDS, "buggy", ("buggy_command", "a command with a bug"))
    with pytest.raises(KeyError):
        adapter_cli(["buggy"])


def _pair_folder(root: Path, n: int) -> Path:
    """The dot pairs as a folder of pairs: view1/NNN.png beside view2/NNN.png (crops)."""
    pairs = dot_pairs(max(n, 1))
    for view, images in (("view1", pairs.images1), ("view2", pairs.images2)):
        (root / view).mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(root / view / f"{i:03d}.png"), images[i].permute(1, 2, 0).numpy()[..., ::-1])
    return root


@pytest.mark.slow
def test_adaptation_settings_reach_the_run_from_the_command_line(tmp_path):
    pairs = _pair_folder(tmp_path / "pairs", 8)
    model = seed0_model(tmp_path / "model.pt")
    run = tmp_path / "run"
    assert adapter_cli(["adapt", "--checkpoint", str(model), "--data", str(pairs), "--out", str(run),
                        "--batch-size", "4", "--n-init", "8", "--rgr-iters", "2", "--precision", "fp32", "--no-abm",
                        "--teacher-momentum", "0", "--rotation-momentum", "0.5", "--loss-heatmap", "0",
                        "--loss-delta", "0", "--stop-after", "1"]) == 130  # stopped, resumable
    log = json.loads((run / "log.json").read_text())
    cfg = log["config"]
    assert ((cfg["teacher_momentum"], cfg["rotation_momentum"], cfg["use_abm"], cfg["precision"])
            == (0.0, 0.5, False, "fp32"))
    assert (cfg["loss_heatmap"], cfg["loss_delta"], cfg["loss_location"]) == (0.0, 0.0, 10.0)
    step = log["steps"][0]
    assert step["heatmap"] > 0 and step["loss"] == pytest.approx(10.0 * step["location"], rel=1e-6)
    state = torch.load(run / "last.pt", weights_only=True)
    # teacher momentum 0: after the step the teacher is the student
    for key, s in state["state_dict"].items():
        assert torch.equal(state["teacher"][key], s), key


@pytest.mark.slow
def test_pretraining_settings_reach_the_run_from_the_command_line(tmp_path):
    from adapter.pretrain import parse_args, pretrain
    from tests.support.tiny import dot_crops

    cfg, resume = parse_args(["--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "16",
                              "--warmup-steps", "1", "--precision", "fp32", "--final-lr-fraction", "0.5",
                              "--aug-rotation-deg", "5", "--aug-zoom", "0.9", "1.1", "--resume"])
    assert resume and cfg.augmentation.rotation_deg == 5.0 and cfg.augmentation.zoom == (0.9, 1.1)
    assert cfg.augmentation.shift_px == 10.0  # the rest keep their defaults
    summary = pretrain(cfg, crops=dot_crops(32))
    assert summary["config"]["augmentation"]["zoom"] == [0.9, 1.1]
    assert summary["history"][-1]["lr"] == pytest.approx(1e-3 * 0.5)  # the decay ends at the fraction


def test_experiments_take_every_adaptation_setting(capsys):
    from adapter.experiments import main as experiments_cli

    with pytest.raises(SystemExit):
        experiments_cli(["--help"])
    text = capsys.readouterr().out
    for flag in ("--teacher-momentum", "--rotation-momentum", "--save-every", "--loss-location", "--no-rgr"):
        assert flag in text
    assert "--stop-after" not in text  # a cell runs to its end


@dataclass(frozen=True)
class _Inner:
    gain: tuple[float, float] = (0.5, 2.0)


@dataclass(frozen=True)
class _Config:
    roots: tuple[str, ...] = setting(("a",), "roots")
    use_thing: bool = setting(True, "a switch", flag="thing")
    rate: float = setting(np.inf, "a rate")
    kind: str = setting("x", "a choice", choices=("x", "y"))
    inner: _Inner = setting(default_factory=_Inner, prefix="in")


def test_config_options_follow_the_dataclass():
    Config, Inner = _Config, _Inner
    p = argparse.ArgumentParser()
    add_config_arguments(p, Config, defaults={"rate": 2.0})
    assert config_from_args(Config, p.parse_args([])) == Config(rate=2.0)
    got = config_from_args(Config, p.parse_args(["--roots", "b", "c", "--no-thing", "--rate", "inf", "--kind", "y",
                                                 "--in-gain", "1", "3"]))
    assert got == Config(("b", "c"), False, np.inf, "y", Inner((1.0, 3.0)))
    with pytest.raises(SystemExit):
        p.parse_args(["--kind", "z"])


@pytest.mark.slow
def test_unusable_pairs_are_skipped_and_counted_up_to_the_limit(tmp_path, capsys):
    """A folder of pairs from devices: an undecodable file is skipped, counted and listed in
    the log; past max_skipped (here also an unmatched file) one line, exit 1, nothing written."""
    pairs = _pair_folder(tmp_path / "pairs", 20)
    (pairs / "view2" / "005.png").write_bytes(b"\x89PNG truncated")
    model = seed0_model(tmp_path / "model.pt")
    common = ["adapt", "--checkpoint", str(model), "--data", str(pairs), "--batch-size", "4", "--n-init", "8",
              "--rgr-iters", "2", "--precision", "fp32", "--stop-after", "1"]
    assert adapter_cli([*common, "--out", str(tmp_path / "run")]) == 130
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    assert log["pairs"] == 19 and [p["name"] for p in log["skipped_pairs"]] == ["005"]
    assert "005.png" in log["skipped_pairs"][0]["reason"] and "skipped 1 unusable pair" in capsys.readouterr().out
    cv2.imwrite(str(pairs / "view1" / "999.png"), np.zeros((128, 128, 3), np.uint8))  # no partner
    assert adapter_cli([*common, "--out", str(tmp_path / "refused")]) == 1  # 2 of 21 > 5 %
    line = _one_error_line(capsys)
    assert "2 of 21 pairs" in line and "max_skipped" in line and not (tmp_path / "refused").exists()
    assert adapter_cli([*common, "--max-skipped", "0.1", "--out", str(tmp_path / "allowed")]) == 130
