"""Single-view pre-training of DetNet (the starting point S2DHand adapts).

    python -m adapter pretrain --data data/source --out runs/pretrain_source [--epochs 10]

Supervised DetNet loss, Adam (lr 1e-3, the paper's), linear warm-up then cosine decay,
augmentation (adapter.augment). `--precision auto` (the default) keeps fp32 on a CPU without
native bf16 (there bf16 autocast is emulated and several times slower) and times both on the
first batch where bf16 is native (measured: bench/results/precision.json, from
bench.bench_precision); `--compile` compiles the step's forward and loss
(adapter.runtime; bench.bench_train_step measures both); `--device cuda` trains on a GPU.
The crops are decoded once into memory (20k crops = 1 GB as uint8).
Checkpoints (`last.pt`) carry the full configuration and the optimiser, scheduler and
progress, are written atomically every epoch (every `--save-every` steps too) and on
SIGTERM/SIGINT, and `--resume` continues bit for bit: each step's random draws are a
function of (seed, epoch, step) only (the loop: adapter.training). Cross-domain = `--data`
the source domain; in-domain = `--data` a headset set's `train` split (its four cameras pooled
as single views), from scratch or `--init` the source model (fine-tuning: the shipped
in-domain model; see README).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from adapter.augment import AugmentConfig, augment_batch, batch_generator
from adapter.checkpoint import legacy_precision, load_checkpoint, save_checkpoint
from adapter.cli import parse_resumable, setting
from adapter.detnet import build_detnet
from adapter.loss import WEIGHTS, LossTerms, LossWeights, Targets, detnet_loss, make_targets
from adapter.probe import PooledProbe, probe_loss, trunk_features
from adapter.runtime import (
    PRECISIONS,
    autocast,
    choose_precision,
    maybe_compile,
    precision_trial,
    resolve_device,
    resumed_precision,
    step_loss,
)
from adapter.training import Schedule, epoch_batches, run_epochs, steps_per_epoch, stop_on_signal
from handpose.crop import LABEL_FRAMES
from handpose.geometry import bone_length

__all__ = ["PretrainConfig", "CropSet", "load_crops", "lr_factor", "pretrain", "parse_args", "main",
           "epoch_batches", "stop_on_signal"]


@dataclass(frozen=True)
class PretrainConfig:
    """Every setting of one pre-training; the command line is built from these fields."""

    data: tuple[str, ...] = setting(("data/source",), "data set roots (labelled crops; several are pooled)")
    split: str = setting("train", "the split of each root")
    out: str = setting("runs/pretrain", "folder for detnet_<trunk>.pt, the resumable last.pt and summary.json")
    trunk: str = setting("light", "DetNet size", choices=("light", "faithful"))
    epochs: int = setting(10, "passes over the crops")
    batch_size: int = setting(32, "crops per step")
    lr: float = setting(1e-3, "Adam learning rate after the warm-up")
    warmup_steps: int = setting(100, "steps of linear warm-up")
    final_lr_fraction: float = setting(0.05, "the cosine decay ends at this fraction of --lr")
    precision: str = setting("auto", "fp32, bf16 autocast, or auto: fp32 where bf16 is not native, else "
                             "the faster of the two on the first batch whose loss matches (adapter.runtime)",
                             choices=PRECISIONS)
    device: str = setting("cpu", "where to train: cpu, cuda, cuda:N")
    compile: bool = setting(False, "torch.compile the step's forward and loss (about a minute to compile)")
    label_frame: str = setting("camera", "the frame of the 3D targets: camera (as captured) or ray (rotated "
                               "into each crop's ray frame, handpose.crop.crop_ray_rotation: what the crop "
                               "shows; the model's joints then need the crop's K and box to reach the camera)",
                               choices=LABEL_FRAMES)
    augment: bool = setting(True, "augmentation (the --aug-* settings)")
    seed: int = setting(0, "seed of the initialisation, batch order and augmentation")
    limit: int = setting(0, "use only the first N crops (0: all); for tests and quick looks")
    threads: int = setting(0, "torch intra-op threads (0: torch's default)")
    stop_after: int = setting(0, "end this invocation after N steps with a resumable state (0: never)")
    save_every: int = setting(0, "also save the resumable state every N steps of an epoch (0: at epoch ends)")
    init: str = setting("", "start from this checkpoint's weights (e.g. in-domain fine-tuning of the source "
                        "model); the optimiser and schedule start fresh; '': random")
    loss_heatmap: float = setting(WEIGHTS.heatmap, "weight of the loss's heatmap term")
    loss_delta: float = setting(WEIGHTS.delta, "weight of the delta (bone direction) term")
    loss_location: float = setting(WEIGHTS.location, "weight of the location term")
    loss_readout: float = setting(WEIGHTS.readout, "weight of the read-out term (adapter.loss: the weighted "
                                  "read-out's joints against the labels; 0: the reference's loss)")
    probe_weight: float = setting(0.0, "also train adapter.probe's pooled-features joint regression on the "
                                  "trunk, its loss times this (a diagnosis; 0: none)")
    augmentation: AugmentConfig = setting(default_factory=AugmentConfig, prefix="aug")

    @property
    def loss_weights(self) -> LossWeights:
        return LossWeights(self.loss_heatmap, self.loss_delta, self.loss_location, self.loss_readout)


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


def load_crops(roots: tuple[str, ...], split: str, limit: int = 0, label_frame: str = "camera") -> CropSet:
    """Decode every crop of `split` in each dataset root into memory, the joints in
    `label_frame` (SingleViewDataset)."""
    from adapter.data.datasets import SingleViewDataset

    images, uvs, joints = [], [], []
    for root in roots:
        ds = SingleViewDataset(root, split, mirror_left=True, label_frame=label_frame)
        n = len(ds) if not limit else min(limit - len(images), len(ds))
        for i in tqdm(range(n), desc=f"loading {root}/{split}", unit="crop", leave=False):
            item = ds[i]
            images.append(np.round((np.asarray(item["image"]) + 0.5) * 255.0).astype(np.uint8))
            uvs.append(np.asarray(item["uv"], dtype=np.float32))
            joints.append(np.asarray(item["joints"], dtype=np.float32))
        if limit and len(images) >= limit:
            break
    if not images:
        from adapter.data.datasets import DataError

        raise DataError(f"no crops in {', '.join(roots)} split {split!r}")
    return CropSet(torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(uvs)),
                   torch.from_numpy(np.stack(joints)))


def lr_factor(step: int, total: int, warmup: int, final: float) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to `final` x the base rate."""
    if step < warmup:
        return (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * t))


def pretrain(cfg: PretrainConfig, resume: bool = False, crops: CropSet | None = None) -> dict:
    """Train; returns the summary (also written to <out>/summary.json). The final model is
    <out>/detnet_<trunk>.pt, the resumable state <out>/last.pt."""
    out = Path(cfg.out)
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    crops = crops if crops is not None else load_crops(cfg.data, cfg.split, cfg.limit, cfg.label_frame)
    per_epoch = steps_per_epoch(len(crops), cfg.batch_size, "crops")
    # Millimetres for the scale-free output: the median reference bone of the training hands.
    bone_mm = float(np.median(bone_length(crops.joints.numpy())))

    torch.manual_seed(cfg.seed)
    # channels_last: faster bf16 convolutions with AMX, and faster fp32 on AVX2 (runtime.step_loss)
    model = load_checkpoint(cfg.init, trunk=cfg.trunk)[0] if cfg.init else build_detnet(cfg.trunk)
    model = model.train().to(device=device, memory_format=torch.channels_last)
    probe = PooledProbe.for_model(model).to(device).train() if cfg.probe_weight else None

    def params() -> list[torch.nn.Parameter]:
        return list(model.parameters()) + (list(probe.parameters()) if probe is not None else [])

    opt = torch.optim.Adam(params(), lr=cfg.lr)
    total = per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, total, cfg.warmup_steps, cfg.final_lr_fraction))
    start_epoch, start_step, history, elapsed, partial = 0, 0, [], 0.0, []
    choice = None
    last = out / "last.pt"
    if resume and last.exists():
        model, payload = load_checkpoint(last, trunk=cfg.trunk)
        model.train().to(device=device, memory_format=torch.channels_last)
        if cfg.precision == "auto":  # a resumed run keeps what it chose
            choice = resumed_precision(payload, legacy_precision(payload["pretrain_config"])["precision"])
        if probe is not None:
            probe.load_state_dict(payload["probe"])
        opt = torch.optim.Adam(params(), lr=cfg.lr)
        # Scheduler first: its constructor rewrites the group's lr, which the optimizer's
        # saved state then puts back to the value the interrupted run would have used.
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: lr_factor(s, total, cfg.warmup_steps, cfg.final_lr_fraction))
        opt.load_state_dict(payload["optimizer"])  # (moves the state to the parameters' device)
        sched.load_state_dict(payload["scheduler"])
        start_epoch, start_step = payload["epoch"], payload["step"]
        history, elapsed = payload["history"], payload["elapsed_s"]
        partial = payload.get("epoch_losses", [])
        # Step losses saved before the read-out term existed lack its entry (index 4): add a 0.
        partial = [row[:4] + [0.0] + row[4:] if len(row) == (5 if probe is not None else 4) else row for row in partial]
        print(f"resuming from {last}: epoch {start_epoch}, step {start_step}")

    def first_batch_loss(m: torch.nn.Module, precision: str) -> torch.Tensor:  # what --precision auto times
        x, uv, joints = crops.batch(epoch_batches(len(crops), cfg.batch_size, cfg.seed, 0)[0])
        return step_loss(m, x.to(device), make_targets(joints.to(device), uv.to(device)), device, precision,
                         cfg.loss_weights).total

    if choice is None:
        choice = choose_precision(cfg.precision, device, lambda: precision_trial(model, first_batch_loss, device))
    precision = choice.precision

    def forward(x: torch.Tensor, targets: Targets) -> tuple[LossTerms, torch.Tensor | None]:
        """The step's loss terms, and the probe's output where there is a probe (None else)."""
        if probe is None:
            return step_loss(model, x, targets, device, precision, cfg.loss_weights), None
        with trunk_features(model) as features, autocast(device, precision):
            pred = model(x.contiguous(memory_format=torch.channels_last))
            probed = probe(features[0])
        return detnet_loss(pred.heatmaps.float(), pred.delta.float(), pred.location.float(), targets,
                           cfg.loss_weights), probed

    forward = maybe_compile(forward, cfg.compile)

    def save(epoch: int, step: int, epoch_losses: list, elapsed: float) -> None:
        save_checkpoint(last, model, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        epoch=epoch, step=step, history=history, elapsed_s=elapsed,
                        epoch_losses=epoch_losses, precision=choice.record(), **probe_state(),
                        reference_bone_mm=bone_mm, pretrain_config=json.loads(json.dumps(asdict(cfg))))

    def probe_state() -> dict:
        return {"probe": probe.state_dict()} if probe is not None else {}

    out.mkdir(parents=True, exist_ok=True)
    epoch_losses = {start_epoch: partial}  # the losses of an interrupted epoch come back with it

    def step_fn(epoch: int, step: int, index: torch.Tensor) -> dict:
        g = batch_generator(cfg.seed, epoch, step)
        x, uv, joints = crops.batch(index)
        if cfg.augment:
            x, uv, joints = augment_batch(x, uv, joints, g, cfg.augmentation)
        targets = make_targets(joints.to(device), uv.to(device))
        terms, probed = forward(x.to(device), targets)
        total, logged = terms.total, list(terms)
        if probed is not None:
            p_loss = probe_loss(probed, targets.location)
            total, logged = total + cfg.probe_weight * p_loss, logged + [p_loss]
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        losses = epoch_losses.setdefault(epoch, [])
        losses.append([float(t.detach()) for t in logged])
        return {"loss": f"{np.mean([row[0] for row in losses[-50:]]):.3f}"}

    def end_epoch(epoch: int, seconds: float) -> None:
        losses = epoch_losses.pop(epoch, [])
        mean = np.mean(losses, 0) if losses else np.full(6 if probe else 5, np.nan)
        history.append({"epoch": epoch + 1, "loss": float(mean[0]), "heatmap": float(mean[1]),
                        "delta": float(mean[2]), "location": float(mean[3]),
                        **({"readout": float(mean[4])} if cfg.loss_readout else {}),
                        **({"probe": float(mean[5])} if probe else {}),
                        "seconds": seconds, "lr": sched.get_last_lr()[0]})

    def save_state(epoch: int, step: int, elapsed: float) -> None:
        save(epoch, step, epoch_losses.get(epoch, []) if step else [], elapsed)

    print(f"pretrain: {len(crops)} crops, {cfg.trunk} trunk, {cfg.epochs} epochs x {per_epoch} "
          f"steps of {cfg.batch_size}, lr {cfg.lr}, {precision} ({choice.reason}), augment {cfg.augment}, "
          f"{device}, compile {cfg.compile}, threads {torch.get_num_threads()}")
    schedule = Schedule.of(cfg, len(crops), start_epoch, start_step)
    stopped, elapsed = run_epochs(schedule, step_fn, end_epoch, save_state, elapsed, last)
    summary = {"config": json.loads(json.dumps(asdict(cfg))), "crops": len(crops), "history": history,
               "train_seconds": elapsed, "reference_bone_mm": bone_mm, "finished": not stopped,
               "precision": choice.record(), "device": str(device)}
    if not stopped:
        final = out / f"detnet_{cfg.trunk}.pt"
        save_checkpoint(final, model, reference_bone_mm=bone_mm, history=history,
                        pretrain_config=summary["config"], train_seconds=elapsed, precision=choice.record(),
                        **probe_state())
        summary["checkpoint"] = str(final)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if history:
        h = history[-1]
        print(f"summary: {len(history)} epochs, last loss {h['loss']:.3f} (heatmap {h['heatmap']:.4f}, "
              f"location {h['location']:.3f}), {elapsed / 60:.1f} min training"
              + (f", model {summary.get('checkpoint')}" if not stopped else ", interrupted"))
    return summary


def parse_args(argv: list[str] | None = None) -> tuple[PretrainConfig, bool]:
    """The command line as (config, resume)."""
    return parse_resumable(PretrainConfig, "python -m adapter pretrain", __doc__.splitlines()[0], argv)


def main(argv: list[str] | None = None) -> int:
    cfg, resume = parse_args(argv)
    print("config:", json.dumps(asdict(cfg)))
    summary = pretrain(cfg, resume=resume)
    return 0 if summary["finished"] else 130
