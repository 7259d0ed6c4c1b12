"""Where and how a training step runs, shared by pre-training, adaptation and evaluation:
the device (`--device`, refused with a clear message where it is not there), the precision
(`--precision fp32|bf16|auto`) and its autocast context, and the optional `torch.compile`
of the step's forward and loss (`--compile`).

`--precision auto` keeps fp32 on a device without native bf16 (a CPU without AVX-512 BF16
or AMX emulates bf16 autocast: 4.5x slower than fp32 on this project's Zen 2 machine,
docs/results/train_speed.md); where bf16 is native, it times a few forward + backward
passes of each precision on copies of the model on the first batch and keeps the faster one
whose loss matches fp32's (`choose_precision`). What it chose goes into the checkpoints and
logs, and a resumed run keeps it.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from adapter.errors import ConfigError
from adapter.loss import WEIGHTS, LossTerms, LossWeights, Targets, detnet_loss

__all__ = ["PRECISIONS", "PrecisionChoice", "resolve_device", "native_bf16", "autocast", "step_loss",
           "choose_precision", "precision_trial", "resumed_precision", "maybe_compile"]

PRECISIONS = ("fp32", "bf16", "auto")
LOSS_RTOL = 0.03  # bf16's loss on the trial batch may differ from fp32's by this much (relative)


def resolve_device(name: str) -> torch.device:
    """The torch device for `--device NAME` ("cpu", "cuda", "cuda:1"); a ConfigError naming
    the option where this machine has no such device."""
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"--device {name}: not a device name (cpu, cuda, cuda:N)") from exc
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise ConfigError(f"--device {name}: only cpu and cuda are supported")
    if not torch.cuda.is_available():
        build = "this torch is a CPU-only build" if torch.version.cuda is None else "no CUDA device is visible"
        raise ConfigError(f"--device {name}: CUDA is not available on this machine ({build}); use --device cpu")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether `device` computes bf16 natively: a CUDA GPU that supports it, a CPU with
    AVX-512 BF16 or AMX (elsewhere CPU autocast to bf16 is emulated, and slow)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """The autocast context of a resolved precision ("fp32": autocast off) on `device`."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be resolved to fp32 or bf16, got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def step_loss(model: torch.nn.Module, x: torch.Tensor, targets: Targets, device: torch.device, precision: str,
              weights: LossWeights = WEIGHTS,
              memory_format: torch.memory_format = torch.channels_last) -> LossTerms:
    """A training step's forward under the precision's autocast and its DetNet loss (in
    fp32), as pre-training and adaptation's student take it: x (B, 3, 128, 128) on `device`.
    channels_last: faster than contiguous in fp32 on AVX2 CPUs too, and in bf16 with AMX
    (measured: bench/results/train_step.json, bench/results/precision.json)."""
    with autocast(device, precision):
        pred = model(x.contiguous(memory_format=memory_format))
    return detnet_loss(pred.heatmaps.float(), pred.delta.float(), pred.location.float(), targets, weights)


@dataclass(frozen=True)
class PrecisionChoice:
    """The precision a run uses, and why: `trials` holds, per precision timed, the loss of
    the first pass and the median seconds of the later ones (empty where nothing was timed)."""

    precision: str
    requested: str
    reason: str
    trials: dict[str, dict[str, float]] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        """JSON form, for checkpoints and logs."""
        return asdict(self)


def resumed_precision(state: dict, configured: str) -> PrecisionChoice:
    """The precision a saved state trained with: its record (`state["precision"]`), or for a
    state from before the records, its config's precision (`configured`, e.g. mapped from the
    old `bf16` by adapter.checkpoint.legacy_precision)."""
    if isinstance(state.get("precision"), dict):
        return PrecisionChoice(**state["precision"])
    if configured not in ("fp32", "bf16"):
        raise ConfigError(f"a saved state without a precision record was configured {configured!r}")
    return PrecisionChoice(configured, configured, "the resumed state's setting")


Trial = Callable[[str], float]
"""One forward + backward pass at a precision ("fp32" or "bf16") on a copy of the model and a
fixed batch, leaving the real model and optimiser untouched; returns the loss."""


def precision_trial(model: torch.nn.Module, loss_of: Callable[[torch.nn.Module, str], torch.Tensor],
                    device: torch.device) -> Trial:
    """A `Trial` over one deep copy of `model` per precision: `loss_of(copy, precision)`
    (the step's forward under that precision's autocast, and its loss) then backward. No
    optimiser step: the weights stay, so every pass of one precision computes the same loss."""
    copies: dict[str, torch.nn.Module] = {}

    def trial(precision: str) -> float:
        m = copies.setdefault(precision, copy.deepcopy(model))
        m.zero_grad(set_to_none=True)
        loss = loss_of(m, precision)
        loss.backward()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return float(loss.detach())

    return trial


def choose_precision(requested: str, device: torch.device, make_trial: Callable[[], Trial], *,
                     passes: int = 3, rtol: float = LOSS_RTOL, native: bool | None = None) -> PrecisionChoice:
    """Resolve `--precision`: fp32 / bf16 as asked; "auto": fp32 where bf16 is not native
    (`native`, default `native_bf16(device)`), else `passes` passes of the trial
    `make_trial()` builds (only then: its copies cost memory) for each of fp32 and bf16 (the
    first a warm-up, the median of the others timed) and the faster one, bf16 only if its
    loss is within `rtol` of fp32's. The global RNG is left as it was, so an "auto" run that
    keeps fp32 trains exactly as an "fp32" one."""
    if requested in ("fp32", "bf16"):
        return PrecisionChoice(requested, requested, "asked for")
    if requested != "auto":
        raise ConfigError(f"precision must be one of {PRECISIONS}, got {requested!r}")
    native = native_bf16(device) if native is None else native
    if not native:
        return PrecisionChoice("fp32", "auto", f"no native bf16 on this {device.type} (bf16 autocast would be "
                               "emulated, several times slower than fp32): fp32 without timing")
    if passes < 2:
        raise ValueError("choose_precision needs >= 2 passes (one warm-up, one timed)")
    run = make_trial()
    trials = {}
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        for precision in ("fp32", "bf16"):
            seconds, loss = [], float("nan")
            for i in range(passes):
                t0 = time.perf_counter()
                value = run(precision)
                seconds.append(time.perf_counter() - t0)
                loss = value if i == 0 else loss
            trials[precision] = {"loss": loss, "seconds": statistics.median(seconds[1:])}
    f32, b16 = trials["fp32"], trials["bf16"]
    matches = abs(b16["loss"] - f32["loss"]) <= rtol * abs(f32["loss"])
    faster = b16["seconds"] < f32["seconds"]
    pick = "bf16" if matches and faster else "fp32"
    why = (f"timed: bf16 {b16['seconds']:.3f} s vs fp32 {f32['seconds']:.3f} s a pass, loss {b16['loss']:.4g} vs "
           f"{f32['loss']:.4g} ({'matches' if matches else f'differs by more than {rtol:.0%}'})")
    return PrecisionChoice(pick, "auto", why, trials)


def maybe_compile(fn: Callable, enabled: bool) -> Callable:
    """`fn` compiled with torch.compile (inductor; the backward of what it computes is
    compiled too, through AOTAutograd) where `enabled`, else `fn` itself. Compiling happens
    at the first call (about a minute for the light trunk's step on 2 CPU cores)."""
    return torch.compile(fn, dynamic=False) if enabled else fn
