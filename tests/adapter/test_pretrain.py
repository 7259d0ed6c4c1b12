import os
import signal

import pytest
import torch

from adapter.checkpoint import load_checkpoint
from adapter.pretrain import PretrainConfig, lr_factor, pretrain, stop_on_signal
from tests.support.tiny import dot_crops


def _cfg(tmp_path, **kw) -> PretrainConfig:
    base = dict(out=str(tmp_path / "run"), epochs=2, batch_size=16, warmup_steps=2, precision="fp32", seed=3)
    base.update(kw)
    return PretrainConfig(**base)


@pytest.mark.slow  # 16-24 DetNet training steps: 7-10 min each on the 2 shared cores
def test_a_few_steps_lower_the_loss(tmp_path):
    summary = pretrain(_cfg(tmp_path, epochs=4, augment=False), crops=dot_crops())
    losses = [h["loss"] for h in summary["history"]]
    assert summary["finished"] and len(losses) == 4
    assert losses[-1] < 0.85 * losses[0]
    model, payload = load_checkpoint(summary["checkpoint"], trunk="light")
    assert payload["reference_bone_mm"] > 0
    assert payload["pretrain_config"]["epochs"] == 4


@pytest.mark.slow  # 16-24 DetNet training steps: 7-10 min each on the 2 shared cores
def test_resume_continues_bit_for_bit(tmp_path):
    crops = dot_crops()
    full = pretrain(_cfg(tmp_path / "a"), crops=crops)
    part = pretrain(_cfg(tmp_path / "b", stop_after=5), crops=crops)  # stops mid-epoch 2 (4 steps/epoch)
    assert not part["finished"] and "checkpoint" not in part
    resumed = pretrain(_cfg(tmp_path / "b"), resume=True, crops=crops)
    assert resumed["finished"]
    a, _ = load_checkpoint(full["checkpoint"])
    b, _ = load_checkpoint(resumed["checkpoint"])
    for (key, ta), tb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(ta, tb), key
    assert [h["loss"] for h in full["history"]] == [h["loss"] for h in resumed["history"]]


@pytest.mark.slow  # 16-24 DetNet training steps: 7-10 min each on the 2 shared cores
def test_init_starts_from_a_checkpoint_and_records_it(tmp_path):
    crops = dot_crops()
    first = pretrain(_cfg(tmp_path / "a", epochs=4, augment=False), crops=crops)
    tuned = pretrain(_cfg(tmp_path / "b", epochs=1, augment=False, init=first["checkpoint"]), crops=crops)
    scratch = pretrain(_cfg(tmp_path / "c", epochs=1, augment=False), crops=crops)
    # one epoch from the trained weights stays near where they ended; from scratch it does not
    assert tuned["history"][0]["loss"] < 0.9 * scratch["history"][0]["loss"]
    _, payload = load_checkpoint(tuned["checkpoint"])
    assert payload["pretrain_config"]["init"] == first["checkpoint"]


def test_sigterm_becomes_a_clean_stop_flag():
    with stop_on_signal() as flag:
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag["stop"]
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_learning_rate_schedule():
    assert lr_factor(0, 100, 10, 0.05) == 0.1
    assert lr_factor(10, 100, 10, 0.05) == 1.0
    assert abs(lr_factor(100, 100, 10, 0.05) - 0.05) < 1e-12
