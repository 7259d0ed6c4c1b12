"""Single-view pre-training of DetNet (the starting point S2DHand adapts).

    python -m adapter pretrain --data data/source --out runs/pretrain_source [--epochs 10]

Supervised DetNet loss, Adam (lr 1e-3, the paper's), linear warm-up then cosine decay,
augmentation (adapter.augment), bf16 autocast on CPUs that support it (measured: same loss
per step, ~2-3x faster on this AMX CPU; `--no-bf16` for fp32). The crops are decoded once
into memory (20k crops = 1 GB as uint8). Checkpoints (`last.pt`) carry the full
configuration and the optimiser, scheduler and progress, are written atomically every epoch
and on SIGTERM/SIGINT, and `--resume` continues bit for bit: each step's random draws are a
function of (seed, epoch, step) only. Cross-domain = `--data` the source domain; in-domain =
`--data` a headset set's `train` split (its four cameras pooled as single views), from
scratch or `--init` the source model (fine-tuning: the shipped in-domain model; see README).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from tqdm import tqdm

from adapter.augment import AugmentConfig, augment_batch, batch_generator
from adapter.checkpoint import load_checkpoint, save_checkpoint
from adapter.detnet import build_detnet
from adapter.loss import detnet_loss, make_targets
from handpose.geometry import bone_length


@dataclass(frozen=True)
class PretrainConfig:
    data: tuple[str, ...] = ("data/source",)
    split: str = "train"
    out: str = "runs/pretrain"
    trunk: str = "light"
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.05
    bf16: bool = True
    augment: bool = True
    seed: int = 0
    limit: int = 0  # use only the first N crops (0: all); for tests and quick looks
    threads: int = 0  # torch intra-op threads (0: torch's default)
    stop_after: int = 0  # end this invocation after N steps with a resumable state (0: never)
    init: str = ""  # start from this checkpoint's weights (fresh optimiser and schedule); "": random
    augmentation: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class CropSet:
    """Labelled crops in memory: images (N, 3, S, S) uint8, uv (N, 21, 2) crop px,
    joints (N, 21, 3) mm camera frame (right hands: left ones arrive mirrored)."""

    images: torch.Tensor
    uv: torch.Tensor
    joints: torch.Tensor

    def __len__(self) -> int:
        return self.images.shape[0]

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.images[index].float() / 255.0 - 0.5
        return x, self.uv[index], self.joints[index]


def load_crops(roots: tuple[str, ...], split: str, limit: int = 0) -> CropSet:
    """Decode every crop of `split` in each dataset root into memory."""
    from adapter.data.datasets import SingleViewDataset

    images, uvs, joints = [], [], []
    for root in roots:
        ds = SingleViewDataset(root, split, mirror_left=True)
        n = len(ds) if not limit else min(limit - len(images), len(ds))
        for i in tqdm(range(n), desc=f"loading {root}/{split}", unit="crop", leave=False):
            item = ds[i]
            images.append(np.round((np.asarray(item["image"]) + 0.5) * 255.0).astype(np.uint8))
            uvs.append(np.asarray(item["uv"], dtype=np.float32))
            joints.append(np.asarray(item["joints"], dtype=np.float32))
        if limit and len(images) >= limit:
            break
    if not images:
        raise ValueError(f"no crops in {roots} split {split!r}")
    return CropSet(torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(uvs)),
                   torch.from_numpy(np.stack(joints)))


def lr_factor(step: int, total: int, warmup: int, final: float) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to `final` x the base rate."""
    if step < warmup:
        return (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * t))


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[torch.Tensor]:
    """The shuffled batches of one epoch (the last partial batch is dropped: BatchNorm)."""
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 7919 + epoch))
    return [perm[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]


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


def pretrain(cfg: PretrainConfig, resume: bool = False, crops: CropSet | None = None) -> dict:
    """Train; returns the summary (also written to <out>/summary.json). The final model is
    <out>/detnet_<trunk>.pt, the resumable state <out>/last.pt."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    crops = crops if crops is not None else load_crops(cfg.data, cfg.split, cfg.limit)
    # Millimetres for the scale-free output: the median reference bone of the training hands.
    bone_mm = float(np.median(bone_length(crops.joints.numpy())))

    torch.manual_seed(cfg.seed)
    # channels_last: measured 25% faster for bf16 convolutions on this CPU (oneDNN/AMX).
    model = load_checkpoint(cfg.init, trunk=cfg.trunk)[0] if cfg.init else build_detnet(cfg.trunk)
    model = model.train().to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    steps_per_epoch = len(crops) // cfg.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{len(crops)} crops is less than one batch of {cfg.batch_size}")
    total = steps_per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, total, cfg.warmup_steps, cfg.final_lr_fraction))
    start_epoch, start_step, history, elapsed, partial = 0, 0, [], 0.0, []
    last = out / "last.pt"
    if resume and last.exists():
        model, payload = load_checkpoint(last, trunk=cfg.trunk)
        model.train().to(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        # Scheduler first: its constructor rewrites the group's lr, which the optimizer's
        # saved state then puts back to the value the interrupted run would have used.
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: lr_factor(s, total, cfg.warmup_steps, cfg.final_lr_fraction))
        opt.load_state_dict(payload["optimizer"])
        sched.load_state_dict(payload["scheduler"])
        start_epoch, start_step = payload["epoch"], payload["step"]
        history, elapsed = payload["history"], payload["elapsed_s"]
        partial = payload.get("epoch_losses", [])
        print(f"resuming from {last}: epoch {start_epoch}, step {start_step}")

    def save(epoch: int, step: int, epoch_losses: list, path: Path = last) -> None:
        save_checkpoint(path, model, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        epoch=epoch, step=step, history=history, elapsed_s=elapsed,
                        epoch_losses=epoch_losses,
                        reference_bone_mm=bone_mm, pretrain_config=json.loads(json.dumps(asdict(cfg))))

    print(f"pretrain: {len(crops)} crops, {cfg.trunk} trunk, {cfg.epochs} epochs x {steps_per_epoch} "
          f"steps of {cfg.batch_size}, lr {cfg.lr}, bf16 {cfg.bf16}, augment {cfg.augment}, "
          f"threads {torch.get_num_threads()}")
    stopped, steps_run = False, 0
    with stop_on_signal() as flag:
        for epoch in range(start_epoch, cfg.epochs):
            batches = epoch_batches(len(crops), cfg.batch_size, cfg.seed, epoch)
            first = start_step if epoch == start_epoch else 0
            bar = tqdm(range(first, steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}",
                       unit="step", file=sys.stdout, mininterval=2.0)
            # the losses of an interrupted epoch come back, so its mean is the uninterrupted one
            t0, losses = time.perf_counter(), (partial if epoch == start_epoch else [])
            for step in bar:
                g = batch_generator(cfg.seed, epoch, step)
                x, uv, joints = crops.batch(batches[step])
                if cfg.augment:
                    x, uv, joints = augment_batch(x, uv, joints, g, cfg.augmentation)
                targets = make_targets(joints, uv)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    pred = model(x.contiguous(memory_format=torch.channels_last))
                terms = detnet_loss(pred.heatmaps.float(), pred.delta.float(), pred.location.float(), targets)
                opt.zero_grad(set_to_none=True)
                terms.total.backward()
                opt.step()
                sched.step()
                losses.append([float(t.detach()) for t in terms])
                bar.set_postfix(loss=f"{np.mean([l[0] for l in losses[-50:]]):.3f}")
                steps_run += 1
                if flag["stop"] or steps_run == cfg.stop_after:
                    elapsed += time.perf_counter() - t0
                    save(epoch, step + 1, losses)
                    print(f"stopped: state saved to {last} (epoch {epoch}, step {step + 1}); --resume continues")
                    stopped = True
                    break
            if stopped:
                break
            elapsed += time.perf_counter() - t0
            mean = np.mean(losses, 0) if losses else np.full(4, np.nan)
            history.append({"epoch": epoch + 1, "loss": float(mean[0]), "heatmap": float(mean[1]),
                            "delta": float(mean[2]), "location": float(mean[3]),
                            "seconds": time.perf_counter() - t0, "lr": sched.get_last_lr()[0]})
            save(epoch + 1, 0, [])
    summary = {"config": json.loads(json.dumps(asdict(cfg))), "crops": len(crops), "history": history,
               "train_seconds": elapsed, "reference_bone_mm": bone_mm, "finished": not stopped}
    if not stopped:
        final = out / f"detnet_{cfg.trunk}.pt"
        save_checkpoint(final, model, reference_bone_mm=bone_mm, history=history,
                        pretrain_config=summary["config"], train_seconds=elapsed)
        summary["checkpoint"] = str(final)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if history:
        h = history[-1]
        print(f"summary: {len(history)} epochs, last loss {h['loss']:.3f} (heatmap {h['heatmap']:.4f}, "
              f"location {h['location']:.3f}), {elapsed / 60:.1f} min training"
              + (f", model {summary.get('checkpoint')}" if not stopped else ", interrupted"))
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m adapter pretrain", description=__doc__.splitlines()[0])
    d = PretrainConfig()
    p.add_argument("--data", nargs="+", default=list(d.data), help="dataset roots")
    p.add_argument("--split", default=d.split)
    p.add_argument("--out", default=d.out)
    p.add_argument("--trunk", choices=["light", "faithful"], default=d.trunk)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--no-bf16", dest="bf16", action="store_false")
    p.add_argument("--no-augment", dest="augment", action="store_false")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--limit", type=int, default=d.limit)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--stop-after", type=int, default=0, help="stop after N steps, resumable")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    p.add_argument("--init", default="", help="start from this checkpoint's weights (e.g. in-domain "
                   "fine-tuning of the source model); the optimiser and schedule start fresh")
    a = p.parse_args(argv)
    cfg = PretrainConfig(data=tuple(a.data), split=a.split, out=a.out, trunk=a.trunk, epochs=a.epochs,
                         batch_size=a.batch_size, lr=a.lr, warmup_steps=a.warmup_steps, bf16=a.bf16,
                         augment=a.augment, seed=a.seed, limit=a.limit, threads=a.threads,
                         stop_after=a.stop_after, init=a.init)
    print("config:", json.dumps(asdict(cfg)))
    summary = pretrain(cfg, resume=a.resume)
    return 0 if summary["finished"] else 130
