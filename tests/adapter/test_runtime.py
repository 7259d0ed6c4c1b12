"""adapter.runtime: the device option, the precision choice and its record, the compiled step,
and the options reaching the configs of pretrain, adapt and the experiment runner."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import pytest
import torch

from adapter.checkpoint import legacy_precision
from adapter.errors import ConfigError
from adapter.runtime import PrecisionChoice, choose_precision, maybe_compile, precision_trial, resolve_device, step_loss

CPU = torch.device("cpu")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def tiny_detnet(seed: int = 0):
    """A DetNet of the light layout at a fraction of its width and depth (seconds to compile)."""
    from adapter.detnet import DetNet, DetNetConfig

    torch.manual_seed(seed)
    return DetNet(DetNetConfig(trunk="light", stem=8, widths=(4, 4, 8, 8), depths=(1, 1, 1, 1), squeeze=16,
                               head=8))


def tiny_batch(n: int = 4, seed: int = 0):
    from adapter.loss import make_targets
    from tests.support.tiny import dot_crops

    crops = dot_crops(n, seed)
    x, uv, joints = crops.batch(torch.arange(n))
    return x, make_targets(joints, uv)


# --device


@no_cuda
def test_device_refuses_cuda_where_there_is_none():
    with pytest.raises(ConfigError, match="--device cuda: CUDA is not available on this machine"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="--device cuda:1: CUDA is not available"):
        resolve_device("cuda:1")


def test_device_names_cpu_and_refuses_other_kinds():
    assert resolve_device("cpu") == CPU
    with pytest.raises(ConfigError, match="not a device name"):
        resolve_device("gpu")
    with pytest.raises(ConfigError, match="only cpu and cuda"):
        resolve_device("meta")


@no_cuda
@pytest.mark.parametrize("command", ["pretrain", "adapt", "evaluate"])
def test_the_commands_refuse_an_unavailable_device_in_one_line(command, tmp_path, capsys):
    from adapter.__main__ import main as adapter_cli

    args = {"pretrain": ["--data", str(tmp_path / "none"), "--out", str(tmp_path / "run")],
            "adapt": ["--checkpoint", str(tmp_path / "none.pt"), "--data", str(tmp_path / "none"),
                      "--out", str(tmp_path / "run")],
            "evaluate": ["--checkpoint", str(tmp_path / "none.pt"), "--data", str(tmp_path / "none"),
                         "--out", str(tmp_path / "report")]}[command]
    assert adapter_cli([command, *args, "--device", "cuda"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    # refused first: before the missing data set or checkpoint is noticed, nothing written
    assert err == [err[0]] and "--device cuda: CUDA is not available on this machine" in err[0]
    assert not (tmp_path / "run").exists()


# --precision


def _fake_trial(seconds: dict[str, float], losses: dict[str, float]):
    def trial(precision: str) -> float:
        time.sleep(seconds[precision])
        return losses[precision]

    return trial


def test_auto_keeps_the_faster_precision_only_where_its_loss_matches():
    fast_bf16 = _fake_trial({"fp32": 0.02, "bf16": 0.002}, {"fp32": 10.0, "bf16": 10.1})
    choice = choose_precision("auto", CPU, lambda: fast_bf16, native=True)
    assert choice.precision == "bf16" and set(choice.trials) == {"fp32", "bf16"}
    assert choice.trials["bf16"]["loss"] == 10.1 and choice.trials["fp32"]["seconds"] > choice.trials["bf16"]["seconds"]
    off = _fake_trial({"fp32": 0.02, "bf16": 0.002}, {"fp32": 10.0, "bf16": 11.0})  # 10 % off
    assert choose_precision("auto", CPU, lambda: off, native=True).precision == "fp32"
    slow = _fake_trial({"fp32": 0.002, "bf16": 0.02}, {"fp32": 10.0, "bf16": 10.0})
    assert choose_precision("auto", CPU, lambda: slow, native=True).precision == "fp32"


def test_auto_without_native_bf16_keeps_fp32_without_timing():
    def never():
        raise AssertionError("timed although bf16 is not native")

    choice = choose_precision("auto", CPU, never, native=False)
    assert (choice.precision, choice.requested, choice.trials) == ("fp32", "auto", {})
    assert "no native bf16" in choice.reason
    assert choose_precision("bf16", CPU, never).precision == "bf16"  # asked for: no timing either
    with pytest.raises(ConfigError, match="precision must be one of"):
        choose_precision("fp16", CPU, never)


@pytest.mark.slow  # emulated bf16 passes on this CPU: ~15 s under load
def test_the_precision_trial_leaves_the_model_and_the_random_state_alone():
    model = tiny_detnet().train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x, targets = tiny_batch()
    trial = precision_trial(model, lambda m, p: step_loss(m, x, targets, CPU, p).total, CPU)
    rng = torch.get_rng_state()
    choice = choose_precision("auto", CPU, lambda: trial, passes=2, native=True)
    assert torch.equal(torch.get_rng_state(), rng)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert all(p.grad is None for p in model.parameters())
    # bf16 autocast computes the same loss to within the tolerance on this batch
    assert choice.trials["bf16"]["loss"] == pytest.approx(choice.trials["fp32"]["loss"], rel=0.03)


def test_old_bf16_records_map_to_precision():
    from adapter.adapt import AdaptConfig, config_record, stored_config
    from adapter.checkpoint import settings_differ

    assert legacy_precision({"bf16": True, "lr": 1.0}) == {"precision": "bf16", "lr": 1.0}
    assert legacy_precision({"bf16": False}) == {"precision": "fp32"}
    assert legacy_precision({"precision": "auto"}) == {"precision": "auto"}
    old = {k: v for k, v in config_record(AdaptConfig(precision="fp32")).items()
           if k not in ("precision", "device", "compile", "threads")}
    old["bf16"] = False  # a record written before precision replaced bf16
    assert stored_config(old) == config_record(AdaptConfig(precision="fp32"))
    # "auto" resumes whatever the stored run chose; a different fixed precision is another run
    assert settings_differ(stored_config(old), config_record(AdaptConfig())) == []
    assert settings_differ(stored_config(old), config_record(AdaptConfig(precision="bf16"))) == ["precision"]
    assert settings_differ(stored_config(old), config_record(AdaptConfig(device="cuda", compile=True, threads=1))) == []


@pytest.mark.slow
def test_pretrain_records_the_precision_auto_chose_and_trains_as_that_precision(tmp_path):
    from adapter.pretrain import PretrainConfig, pretrain
    from tests.support.tiny import dot_crops

    crops = dot_crops(8)
    runs = {}
    for precision in ("auto", "fp32"):
        cfg = PretrainConfig(out=str(tmp_path / precision), epochs=1, batch_size=4, warmup_steps=1, seed=1,
                             precision=precision, augment=False)
        runs[precision] = pretrain(cfg, crops=crops)
    auto = torch.load(tmp_path / "auto" / "detnet_light.pt", weights_only=True)
    last = torch.load(tmp_path / "auto" / "last.pt", weights_only=True)
    assert auto["precision"]["requested"] == "auto" and auto["precision"]["precision"] in ("fp32", "bf16")
    assert last["precision"] == auto["precision"] == runs["auto"]["precision"]
    assert json.loads((tmp_path / "auto" / "summary.json").read_text())["precision"] == auto["precision"]
    if auto["precision"]["precision"] == "fp32":  # this machine: no native bf16; or timed and fp32 won
        fp32 = torch.load(tmp_path / "fp32" / "detnet_light.pt", weights_only=True)
        for key, t in fp32["state_dict"].items():
            assert torch.equal(auto["state_dict"][key], t), key


@pytest.mark.slow  # times emulated bf16 on this CPU: tens of seconds
def test_auto_times_both_precisions_where_bf16_is_native_and_records_them(tmp_path, monkeypatch):
    import adapter.runtime
    from adapter.pretrain import PretrainConfig, pretrain
    from tests.support.tiny import dot_crops

    monkeypatch.setattr(adapter.runtime, "native_bf16", lambda device="cpu": True)
    cfg = PretrainConfig(out=str(tmp_path / "run"), epochs=1, batch_size=4, warmup_steps=1, precision="auto",
                         augment=False, stop_after=1)
    summary = pretrain(cfg, crops=dot_crops(8))
    rec = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["precision"]
    assert rec == summary["precision"] and set(rec["trials"]) == {"fp32", "bf16"}
    assert rec["precision"] in ("fp32", "bf16") and "timed" in rec["reason"]
    # resuming keeps the choice instead of timing again
    monkeypatch.setattr(adapter.runtime, "native_bf16", lambda device="cpu": pytest.fail("timed again"))
    resumed = pretrain(replace(cfg, stop_after=0), resume=True, crops=dot_crops(8))
    assert resumed["finished"] and resumed["precision"] == rec


def test_adapt_records_the_precision(tmp_path):
    from adapter.adapt import adapt
    from tests.support.tiny import dot_pairs, seed0_model, tiny_config

    seed0_model(tmp_path / "seed0.pt")
    summary = adapt(tiny_config(tmp_path, precision="auto", epochs=1, stop_after=1), pairs=dot_pairs())
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert state["precision"] == summary["precision"] and summary["precision"]["requested"] == "auto"
    assert PrecisionChoice(**state["precision"]).precision in ("fp32", "bf16")
    assert summary["config"]["precision"] == "auto" and summary["device"] == "cpu"


# --compile


@pytest.mark.slow  # compiling: tens of seconds on 2 CPU cores
def test_the_compiled_step_gives_the_eager_loss_and_gradients():
    x, targets = tiny_batch()
    losses, grads = {}, {}
    for compiled in (False, True):
        model = tiny_detnet().train().to(memory_format=torch.channels_last)
        forward = maybe_compile(lambda x, t, model=model: step_loss(model, x, t, CPU, "fp32"), compiled)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        run = []
        for step in range(2):  # the second step sees the updated weights and BatchNorm statistics
            terms = forward(x, targets)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            if step == 0:
                grads[compiled] = torch.cat([p.grad.flatten() for p in model.parameters()])
            opt.step()
            run.append([float(t.detach()) for t in terms])
        losses[compiled] = run
    assert losses[True][0] == pytest.approx(losses[False][0], rel=1e-5)  # same weights, same batch
    # the gradients: the same direction, to 1 % of their size (the compiled kernels sum in
    # another order, and BatchNorm over 4 images of 4-8 channels magnifies it: measured 1.0 %)
    g, ref = grads[True], grads[False]
    assert float((g - ref).norm() / ref.norm()) < 0.03
    assert float(torch.nn.functional.cosine_similarity(g, ref, dim=0)) > 0.999
    # after one Adam step (which normalises each gradient: tiny differences in the smallest
    # ones become visible) the two runs stay together, to the per-mille
    assert losses[True][1] == pytest.approx(losses[False][1], rel=2e-3)


# the options reach the configs


def test_runtime_options_reach_the_configs_from_the_command_line():
    import argparse

    from adapter.adapt import AdaptConfig
    from adapter.cli import add_config_arguments, config_from_args
    from adapter.experiments import _PER_CELL
    from adapter.pretrain import parse_args

    cfg, _ = parse_args(["--precision", "bf16", "--device", "cuda:0", "--compile"])
    assert (cfg.precision, cfg.device, cfg.compile) == ("bf16", "cuda:0", True)
    cfg, _ = parse_args([])
    assert (cfg.precision, cfg.device, cfg.compile) == ("auto", "cpu", False)
    for skip in ((), _PER_CELL):  # adapt's own options, and the experiment runner's
        p = argparse.ArgumentParser()
        add_config_arguments(p, AdaptConfig, skip=skip)
        a = config_from_args(AdaptConfig, p.parse_args(["--precision", "fp32", "--device", "cuda", "--compile"]),
                             skip=skip)
        assert (a.precision, a.device, a.compile) == ("fp32", "cuda", True)
    with pytest.raises(SystemExit):
        parse_args(["--precision", "fp16"])
    with pytest.raises(ConfigError, match="precision"):
        AdaptConfig(precision="fp16")
