"""Behaviour unchanged: the adaptation's log for a fixed seed, at a tiny size, equals the
one recorded on the code before the training loop was refactored (tests/fixtures/).

Everything is made here, in memory: a light DetNet initialised from seed 0 (not trained:
its predictions are arbitrary but fixed), and 8 pairs of dot crops, each joint of a
random hand a bright dot, the second view the same hand turned by a fixed rotation. Rerun
this file as a script to record the fixture again (only on purpose: a new behaviour).
Floats are compared to 10x the drift measured across instruction sets (below), not bit for
bit: another CPU's kernels round differently, and training amplifies it step by step.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from tests.support.tiny import dot_pairs, seed0_model, tiny_config

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "adapt_log_seed0.json"
# what a log holds that is not behaviour: wall time, where it ran, the file's name and hash
_NOT_BEHAVIOUR = ("adapt_seconds", "checkpoint", "source_sha256")


def run_tiny(tmp: Path, **settings) -> dict:
    """The tiny adaptation's log.json, less what is not behaviour (and the out folder);
    `settings` override tiny_config's."""
    from adapter.adapt import adapt

    seed0_model(tmp / "seed0.pt")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one summation order, whatever the machine's core count
    try:
        adapt(tiny_config(tmp, **settings), pairs=dot_pairs())
    finally:
        torch.set_num_threads(threads)
    log = json.loads((tmp / "run" / "log.json").read_text())
    for key in _NOT_BEHAVIOUR:
        log.pop(key, None)
    for key in ("out", "checkpoint"):
        log["config"].pop(key)
    return log


# Tolerance: FACTOR x the largest drift that `python -m bench.bench_isa_drift --record`
# measured with torch's, MKL's, oneDNN's, numpy's and OpenCV's SIMD features taken away one by
# one, per logged quantity and step (adapt_log_seed0.drift.json, beside the fixture). On an AMD
# EPYC with AVX2 (2026-12-20) it grows with the steps, as training amplifies a rounding: step 0
# (the first forward pass) 1e-7 of the loss, step 3 up to 7e-3 of the heatmap term, and 7e-2
# of r_drift_deg (a thousandth of a degree, the difference of two near-equal rotations),
# the largest under oneDNN held to AVX. Drift is relative to each quantity's scale
# (tests/support/drift.py); anything not a float is exact. Where nothing drifted: FLOOR.
FACTOR = 10
FLOOR = 1e-6
DRIFT = FIXTURE.with_name("adapt_log_seed0.drift.json")


def tolerances() -> dict[str, float]:
    """Per logged quantity (tests.support.drift.json_float_drifts's paths): FACTOR x measured drift."""
    drift = json.loads(DRIFT.read_text())["drift"]
    return {k: max(FACTOR * d, FLOOR) for k, d in drift.items()}


def comparable_fixture(path: Path = FIXTURE) -> dict:
    """The recorded log, its config in today's terms (recorded with the old `bf16: false`,
    the fp32 path it stands for today)."""
    from adapter.checkpoint import legacy_precision

    want = json.loads(path.read_text())
    want["config"] = legacy_precision(want["config"])
    return want


def out_of_tolerance(got: dict, want: dict) -> dict[str, float]:
    """The logged quantities (path: drift) that moved more than their tolerance; settings
    added since the recording stay out of the comparison."""
    from tests.support.drift import json_float_drifts

    tol = tolerances()
    return {k: d for k, d in json_float_drifts(got, want).items() if not d <= tol.get(k, FLOOR)}


@pytest.mark.slow
def test_the_adaptation_log_for_a_fixed_seed_is_the_recorded_one(tmp_path):
    want = comparable_fixture()
    assert want["config"]["precision"] == "fp32"
    assert len(want["steps"]) == 4 and want["finished"]
    assert not (bad := out_of_tolerance(run_tiny(tmp_path), want)), bad


@pytest.mark.slow
def test_a_one_line_change_to_a_loss_weight_fails_the_comparison(tmp_path):
    """The tolerance still sees a real change: the location term's weight 10 -> 10.1 (one
    line of adapter.loss.WEIGHTS) moves the first steps' losses by 1 %, 10-10,000x their
    tolerance (later steps drift too much across CPUs to tell 1 % apart)."""
    got = run_tiny(tmp_path, loss_location=10.1)
    bad = out_of_tolerance(got, comparable_fixture())
    assert {".steps[0].loss", ".steps[1].loss", ".history[0].loss"} <= set(bad), bad


if __name__ == "__main__":  # record the fixture: PYTHONPATH=. python tests/adapter/test_adapt_log.py
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        FIXTURE.write_text(json.dumps(run_tiny(Path(d)), indent=1) + "\n")
    print(f"wrote {FIXTURE}", file=sys.stderr)


@pytest.mark.slow
def test_a_periodic_save_resumes_mid_epoch_bit_for_bit(tmp_path):
    """save_every: a run cut between saves (here: the data source fails at the third step)
    resumes from the last periodic save, mid-epoch, and ends with the uninterrupted run's
    log, model and R."""
    from adapter.adapt import PairSet, adapt
    from adapter.training import epoch_batches

    seed0_model(tmp_path / "seed0.pt")
    pairs = dot_pairs(12)  # 3 steps of 4

    def cfg(name):
        return tiny_config(tmp_path, out=str(tmp_path / name), epochs=1, save_every=1)

    full = adapt(cfg("full"), pairs=pairs)
    third = epoch_batches(12, 4, 0, 0)[2]

    class CutAtTheThirdStep(PairSet):
        def batch(self, index):
            if torch.equal(index, third):
                raise KeyboardInterrupt("the power went")
            return super().batch(index)

    with pytest.raises(KeyboardInterrupt):
        adapt(cfg("cut"), pairs=CutAtTheThirdStep(pairs.images1, pairs.images2, pairs.frames))
    state = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    assert (state["epoch"], state["step"]) == (0, 2) and not (tmp_path / "cut" / "log.json").exists()
    resumed = adapt(cfg("cut"), resume=True, pairs=pairs)
    logs = [json.loads((tmp_path / name / "log.json").read_text()) for name in ("full", "cut")]
    for log in logs:
        for key in ("adapt_seconds", "checkpoint"):
            log.pop(key)
        log["config"].pop("out")
    assert logs[0] == logs[1] and len(logs[0]["steps"]) == 3
    a, b = (torch.load(s["checkpoint"], weights_only=True) for s in (full, resumed))
    for key, t in a["state_dict"].items():
        assert torch.equal(t, b["state_dict"][key]), key
    assert torch.equal(a["rotation"], b["rotation"])


def test_adaptation_can_add_the_readout_term_and_old_records_read_without_it():
    from adapter.adapt import AdaptConfig, config_record, stored_config

    assert AdaptConfig().loss_weights.readout == 0.0  # the paper's loss by default
    assert AdaptConfig(loss_readout=30.0).loss_weights.readout == 30.0
    old = {k: v for k, v in config_record(AdaptConfig()).items() if k not in ("loss_readout", "frame")}
    restored = stored_config(old)
    assert restored["loss_readout"] == 0.0 and restored["frame"] == "camera"
