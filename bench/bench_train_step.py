"""Pre-training's step, timed in its parts: data + augmentation, forward (+ loss), backward,
optimiser; images/s of the light trunk for eager contiguous, eager channels_last,
torch.compile of the step's forward and loss, bf16 autocast, and 1 vs 2 threads.

    .venv/bin/python -m bench.bench_train_step [--quick] [--data data/source]

The variants run interleaved, `--block` steps each per round, so machine load drifts over
all of them alike; each starts from the same initial weights and sees the same batches
(pretrain's own step: adapter.runtime.step_loss). Medians after warm-up
steps; a compiled variant's first call (compiling) is reported apart. bf16 runs only
`--bf16-steps` steps where the CPU has no native bf16 (emulated there: minutes a step).
Crops are synthetic (random pixels, labels in range) unless `--data` is given: the step's
cost does not depend on the pixels. Writes bench/results/train_step.json.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import subprocess
import time
from dataclasses import dataclass

import numpy as np
import torch

from adapter.augment import AugmentConfig, augment_batch, batch_generator
from adapter.detnet import build_detnet
from adapter.loss import make_targets
from adapter.pretrain import CropSet, load_crops
from adapter.runtime import maybe_compile, native_bf16, step_loss
from adapter.training import epoch_batches
from bench.common import machine, print_table, write_json

PHASES = ("data", "forward", "backward", "optimiser")


@dataclass(frozen=True)
class Variant:
    name: str
    batch: int
    channels_last: bool = True
    compile: bool = False
    precision: str = "fp32"
    threads: int = 2


def synthetic_crops(n: int, seed: int = 0) -> CropSet:
    """n random 128x128 crops with in-range 2D labels and hand-sized 3D joints (mm)."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(12, 116, size=(n, 21, 2)).astype(np.float32)
    joints = np.concatenate([uv - 64, rng.uniform(-20, 20, size=(n, 21, 1))], -1).astype(np.float32) + [0, 0, 400]
    images = rng.integers(0, 256, size=(n, 3, 128, 128), dtype=np.uint8)
    return CropSet(torch.from_numpy(images), torch.from_numpy(uv), torch.from_numpy(joints.astype(np.float32)))


class Runner:
    """One variant's model, optimiser and (compiled or eager) forward; `step` times its parts."""

    def __init__(self, v: Variant, init: torch.nn.Module, crops: CropSet):
        self.v, self.crops, self.device = v, crops, torch.device("cpu")
        fmt = torch.channels_last if v.channels_last else torch.contiguous_format
        self.model = copy.deepcopy(init).train().to(memory_format=fmt)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=1e-3)
        self.batches = [b for e in range(50) for b in epoch_batches(len(crops), v.batch, 0, e)]
        self.forward = maybe_compile(
            lambda x, t: step_loss(self.model, x, t, self.device, v.precision, memory_format=fmt), v.compile)
        self.done, self.times, self.losses, self.first_s = 0, {k: [] for k in PHASES}, [], None

    def step(self, timed: bool) -> None:
        torch.set_num_threads(self.v.threads)
        i = self.done
        t0 = time.perf_counter()
        x, uv, joints = self.crops.batch(self.batches[i])
        x, uv, joints = augment_batch(x, uv, joints, batch_generator(0, 0, i), AugmentConfig())
        targets = make_targets(joints, uv)
        t1 = time.perf_counter()
        terms = self.forward(x, targets)
        t2 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        terms.total.backward()
        t3 = time.perf_counter()
        self.opt.step()
        t4 = time.perf_counter()
        self.losses.append(float(terms.total.detach()))
        if self.first_s is None:
            self.first_s = t4 - t0
        if timed:
            for k, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                self.times[k].append(dt)
        self.done += 1

    def row(self) -> dict:
        med = {k: statistics.median(v) if v else float("nan") for k, v in self.times.items()}
        total = statistics.median([sum(p) for p in zip(*self.times.values())]) if self.times["data"] else float("nan")
        return {"variant": self.v.name, "batch": self.v.batch, "threads": self.v.threads,
                "channels_last": self.v.channels_last, "compile": self.v.compile, "precision": self.v.precision,
                **{f"{k}_ms": 1000 * med[k] for k in PHASES}, "step_ms": 1000 * total,
                "images_per_s": self.v.batch / total, "timed_steps": len(self.times["data"]),
                "first_step_s": self.first_s, "first_loss": self.losses[0] if self.losses else float("nan")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer steps, no 1-thread or batch-16 compile (a few "
                   "minutes on a quiet machine)")
    p.add_argument("--data", default="", help="time on these crops (a data set root) instead of synthetic ones")
    p.add_argument("--rounds", type=int, default=4, help="rounds of --block timed steps per variant")
    p.add_argument("--block", type=int, default=2)
    p.add_argument("--warmup", type=int, default=2, help="untimed steps per variant first")
    p.add_argument("--bf16-steps", type=int, default=2, help="steps of emulated bf16 (1 warm-up, the rest timed)")
    p.add_argument("--no-compile", action="store_true", help="leave the compiled variants out")
    a = p.parse_args()
    if a.quick:
        a.rounds, a.block, a.warmup = 2, 2, 1
    info = {**machine(), "cpu_model": _cpu_model(), "native_bf16": native_bf16(), "uptime_before": _uptime(),
            "torch": torch.__version__}
    variants = [Variant("eager contiguous", 32, channels_last=False), Variant("eager channels_last", 32),
                Variant("eager channels_last, 1 thread", 32, threads=1)]
    if not a.no_compile:
        variants.append(Variant("compiled channels_last", 32, compile=True))
    variants += [Variant("eager contiguous", 16, channels_last=False), Variant("eager channels_last", 16)]
    if not a.no_compile and not a.quick:
        variants += [Variant("compiled channels_last, 1 thread", 32, compile=True, threads=1),
                     Variant("compiled channels_last", 16, compile=True)]
    crops = load_crops((a.data,), "train", 512) if a.data else synthetic_crops(512)
    torch.manual_seed(0)
    init = build_detnet("light")
    runners = [Runner(v, init, crops) for v in variants]
    for r in runners:  # warm-up (and compile)
        for _ in range(a.warmup):
            r.step(timed=False)
        print(f"warm: {r.v.name} b{r.v.batch}: first step {r.first_s:.1f} s", flush=True)
    for k in range(a.rounds):
        for r in runners:
            for _ in range(a.block):
                r.step(timed=True)
        print(f"round {k + 1}/{a.rounds}: " + ", ".join(
            f"{r.v.name[:14]} b{r.v.batch} {r.row()['images_per_s']:.1f}" for r in runners), flush=True)
    # bf16 last and short: emulated on CPUs without AVX-512 BF16 / AMX
    bf16 = Runner(Variant("eager channels_last bf16", 32, precision="bf16"), init, crops)
    for i in range(max(2, a.bf16_steps if not native_bf16() else a.warmup + a.rounds * a.block)):
        bf16.step(timed=i > 0)
    runners.append(bf16)
    rows = [r.row() for r in runners]
    base = {b: next(r["images_per_s"] for r in rows if r["batch"] == b and r["variant"] == "eager contiguous")
            for b in {r["batch"] for r in rows}}
    for r in rows:
        r["speedup"] = r["images_per_s"] / base[r["batch"]]
    info["uptime_after"] = _uptime()
    print(f"machine: {info}")
    print_table(rows, [("variant", "variant", ""), ("batch", "batch", "d"), ("threads", "threads", "d"),
                       ("data_ms", "data ms", ".0f"), ("forward_ms", "fwd ms", ".0f"),
                       ("backward_ms", "bwd ms", ".0f"), ("optimiser_ms", "opt ms", ".0f"),
                       ("step_ms", "step ms", ".0f"), ("images_per_s", "img/s", ".2f"),
                       ("speedup", "x eager", ".2f"), ("first_step_s", "1st step s", ".1f"),
                       ("first_loss", "1st loss", ".3f")])
    write_json("train_step.json", {"machine": info, "args": vars(a), "rows": rows})


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


if __name__ == "__main__":
    main()
