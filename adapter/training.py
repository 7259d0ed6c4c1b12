"""The epoch loop S2DHand adaptation and single-view pre-training share: seeded batches,
resuming at (epoch, step), SIGTERM/SIGINT as a clean stop, a resumable save every N steps,
at every epoch's end and on a stop, and the run's length (`stop_after`).

What a step does stays with each training (adapter.adapt, adapter.pretrain): they hand
`run_epochs` a step function, an end-of-epoch function and a save function. Resuming is bit
for bit because every random draw of a step is a function of (seed, epoch, step) and a
state is saved only between steps.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from adapter.errors import ConfigError


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[torch.Tensor]:
    """The shuffled batches of one epoch (the last partial batch is dropped: BatchNorm)."""
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 7919 + epoch))
    return [perm[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]


def steps_per_epoch(n: int, batch_size: int, what: str) -> int:
    """Full batches in one epoch of `n` items; a ConfigError where there is none."""
    steps = n // batch_size
    if steps == 0:
        raise ConfigError(f"{n} {what} is less than one batch of {batch_size}; lower --batch-size")
    return steps


@contextmanager
def stop_on_signal() -> Iterator[dict]:
    """Turn SIGTERM/SIGINT into a flag the loop checks between steps, so the run ends with a
    clean checkpoint instead of dying mid-write; the previous handlers come back after."""
    flag = {"stop": False}

    def handler(signum, _frame):
        flag["stop"] = True

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@dataclass(frozen=True)
class Schedule:
    """Where a run starts and how long it goes: epochs in all, the position a resumed state
    holds (start_epoch, start_step), steps to run in this invocation (stop_after, 0: to the
    end), and a save every `save_every` steps of an epoch (0: at epoch ends only)."""

    n_items: int
    batch_size: int
    seed: int
    epochs: int
    start_epoch: int = 0
    start_step: int = 0
    stop_after: int = 0
    save_every: int = 0

    @classmethod
    def of(cls, cfg, n_items: int, start_epoch: int = 0, start_step: int = 0) -> Schedule:
        """The schedule of a training config (any with batch_size, seed, epochs, stop_after,
        save_every: AdaptConfig, PretrainConfig) over `n_items`, from a resumed position."""
        return cls(n_items, cfg.batch_size, cfg.seed, cfg.epochs, start_epoch, start_step, cfg.stop_after,
                   cfg.save_every)


StepFn = Callable[[int, int, torch.Tensor], dict]  # (epoch, step, batch index) -> progress-bar fields
EpochEndFn = Callable[[int, float], None]  # (epoch, its seconds)
SaveFn = Callable[[int, int, float], None]  # (next epoch, next step, training seconds so far)


def run_epochs(schedule: Schedule, step_fn: StepFn, end_epoch: EpochEndFn, save: SaveFn,
               elapsed: float = 0.0, state: Path | None = None) -> tuple[bool, float]:
    """Run the epochs of `schedule`: for each step `step_fn(epoch, step, index)` on that
    step's batch `index` (LongTensor (batch_size,)); after each epoch `end_epoch` then
    `save(epoch + 1, 0, elapsed)`; `save(epoch, step + 1, elapsed)` every `save_every` steps
    and when stopped (signal or `stop_after`). `elapsed`: training seconds of the earlier
    invocations. Returns (stopped, elapsed)."""
    s = schedule
    per_epoch = steps_per_epoch(s.n_items, s.batch_size, "items")
    steps_run = 0
    with stop_on_signal() as flag:
        for epoch in range(s.start_epoch, s.epochs):
            batches = epoch_batches(s.n_items, s.batch_size, s.seed, epoch)
            first = s.start_step if epoch == s.start_epoch else 0
            bar = tqdm(range(first, per_epoch), desc=f"epoch {epoch + 1}/{s.epochs}", unit="step",
                       file=sys.stdout, mininterval=2.0)
            t0 = t_epoch = time.perf_counter()
            for step in bar:
                bar.set_postfix(step_fn(epoch, step, batches[step]))
                steps_run += 1
                if flag["stop"] or steps_run == s.stop_after:
                    elapsed += time.perf_counter() - t0
                    save(epoch, step + 1, elapsed)
                    print(f"stopped: state saved to {state} (epoch {epoch}, step {step + 1}); --resume continues")
                    return True, elapsed
                if s.save_every and (step + 1) % s.save_every == 0 and step + 1 < per_epoch:
                    now = time.perf_counter()
                    elapsed, t0 = elapsed + now - t0, now
                    save(epoch, step + 1, elapsed)
            elapsed += time.perf_counter() - t0
            end_epoch(epoch, time.perf_counter() - t_epoch)
            save(epoch + 1, 0, elapsed)
    return False, elapsed
