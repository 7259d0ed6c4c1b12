"""S2DHand adaptation (paper section 4, Fig. 3): a pre-trained single-view DetNet adapted to
one fixed camera pair from unlabeled image pairs, without camera parameters.

    python -m adapter adapt --checkpoint models/pretrained/detnet_light.pt \
        --data data/h1 --cams top_left top_right --out runs/adapt_h1_tl_tr

The loop, in the paper's order, for every batch of pairs (x1, x2):
  1. the momentum teacher H(θ̄) predicts both views (joints, heatmaps, confidences);
  2. pseudo-labels ŷ = α ŷ_abm + (1 - α) ŷ_rgr from attention-based merging and
     rotation-guided refinement of the teacher's predictions with the current R;
  3. the student H(θ) takes one Adam step on the DetNet loss of both views, with the
     teacher's heatmaps as heatmap targets and D*, L* built from ŷ;
  4. θ̄ <- 0.99 θ̄ + 0.01 θ;
  5. R <- mean_SO(3)(η R, (1 - η) batch-mean rot(J̄1, J̄2)), η = 0.999.
R starts from the initialisation step on the first N pairs (N = 1000, the paper's point of
convergence). No labels, boxes, visibility or hand side are read: the pair loader is opened
with labels=False and has none to give. The adapted model is the teacher (the smoothed
weights the pseudo-labels came from; the student is kept in the state for resuming).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from adapter import s2dhand
from adapter.checkpoint import file_sha256, load_checkpoint, read_checkpoint, save_checkpoint
from adapter.detnet import DetNet
from adapter.loss import cell_gaussians, detnet_loss, make_targets
from adapter.pretrain import epoch_batches, stop_on_signal
from handpose.geometry import rotation_angle
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM


@dataclass(frozen=True)
class AdaptConfig:
    checkpoint: str = "models/pretrained/detnet_light.pt"
    data: str = "data/h1"
    split: str = "adapt"
    cams: tuple[str, str] = ("top_left", "top_right")
    out: str = "runs/adapt"
    epochs: int = 3
    batch_size: int = 32
    lr: float = 5e-4
    teacher_momentum: float = 0.99
    rotation_momentum: float = 0.999
    n_init: int = 1000  # pairs for the initial R
    limit: int = 0  # pairs to adapt on (0: all)
    alpha: float = 0.7
    beta: float = math.inf
    use_abm: bool = True
    use_rgr: bool = True
    rgr_iters: int = 20
    scale: str = "rms"  # view 2 -> view 1 scale before merging: rms | lsq | bone (s2dhand.relative_scale)
    weight_3d: str = "teacher"  # where D* / L* count: teacher | peak | label (target_weights)
    bf16: bool = True
    seed: int = 0
    stop_after: int = 0  # end this invocation after N steps, resumable (0: never)

    def __post_init__(self) -> None:
        check_weight_3d(self.weight_3d)  # refused when configured, before minutes of loading


def config_record(cfg: AdaptConfig) -> dict:
    """The config as stored in checkpoints, logs and experiment cells (JSON types: tuples
    become lists, inf stays a float), so stored and fresh configs compare equal."""
    return json.loads(json.dumps(asdict(cfg), default=str))


# Settings added after runs were first recorded, with the behaviour every run had before.
_BEFORE_ADDED = {"weight_3d": "teacher"}


def stored_config(record: dict) -> dict:
    """A stored config record, completed with the settings added since it was written (as
    those runs behaved), so it compares equal to the same run's fresh record."""
    return {**_BEFORE_ADDED, **record}


class StaleStateError(ValueError):
    """A resumable state in --out that was made from another pre-trained model or config."""


def check_resumable(state: dict, cfg: AdaptConfig, source_sha256: str, path: Path) -> None:
    """Refuse to continue a state that is not this run: a different pre-trained file (same
    name, new bytes included) or different settings. Only the length (epochs, stop_after) may
    differ: a finished run can be extended."""
    free = ("epochs", "stop_after")
    stored = {k: v for k, v in stored_config(state.get("adapt_config", {})).items() if k not in free}
    wanted = {k: v for k, v in config_record(cfg).items() if k not in free}
    if state.get("source_sha256") != source_sha256:
        raise StaleStateError(f"{path} was made from another pre-trained model than {cfg.checkpoint} "
                              f"(sha256 {str(state.get('source_sha256'))[:12]} vs {source_sha256[:12]}); "
                              "delete it or choose another --out")
    if stored != wanted:
        diff = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
        raise StaleStateError(f"{path} was made with other settings ({', '.join(diff)}); "
                              "delete it or choose another --out")


@dataclass
class PairSet:
    """Unlabeled pairs in memory: images1, images2 (N, 3, S, S) uint8; frame ids (N,)."""

    images1: torch.Tensor
    images2: torch.Tensor
    frames: np.ndarray

    def __len__(self) -> int:
        return self.images1.shape[0]

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.images1[index].float() / 255.0 - 0.5, self.images2[index].float() / 255.0 - 0.5)


def open_pairs(root: str, split: str, cams: tuple[str, str]):
    """The unlabeled pair loader for `root`: a generated headset set (its `split`, cameras
    `cams`, opened with labels=False) or a plain folder of pairs (view1/NAME.png beside
    view2/NAME.png, hand crops). Either way no label is ever read."""
    from adapter.data.datasets import FolderPairDataset, PairDataset

    if (Path(root) / "view1").is_dir():
        return FolderPairDataset(root)
    return PairDataset(root, split, cams[0], cams[1], labels=False)


def load_pairs(root: str, split: str, cams: tuple[str, str], limit: int = 0) -> PairSet:
    """Decode the unlabeled pairs of one camera pair into memory."""
    ds = open_pairs(root, split, cams)
    n = len(ds) if not limit else min(limit, len(ds))
    im1, im2, frames = [], [], []
    for i in tqdm(range(n), desc=f"loading pairs {cams[0]}-{cams[1]}", unit="pair", leave=False):
        item = ds[i]
        im1.append(np.round((np.asarray(item["image1"]) + 0.5) * 255.0).astype(np.uint8))
        im2.append(np.round((np.asarray(item["image2"]) + 0.5) * 255.0).astype(np.uint8))
        frames.append(int(item["frame"]))
    if not im1:
        raise ValueError(f"no pairs for {cams} in {root}/{split}")
    return PairSet(torch.from_numpy(np.stack(im1)), torch.from_numpy(np.stack(im2)), np.asarray(frames))


class TeacherView(NamedTuple):
    """The teacher on one view: wrist-aligned scale-free joints (B, 21, 3), confidences
    (B, 21), heatmaps (B, 21, S, S), heatmap peaks (B, 21, 2) in cells (col, row)."""

    joints: torch.Tensor
    confidence: torch.Tensor
    heatmaps: torch.Tensor
    peaks: torch.Tensor


@torch.no_grad()
def teacher_predict(model: DetNet, x: torch.Tensor, bf16: bool) -> TeacherView:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(x.contiguous(memory_format=torch.channels_last))
    joints = out.joints.float()
    return TeacherView(joints - joints[:, :1], out.confidence.float(), out.heatmaps.float(), out.peaks.float())


WEIGHTS_3D = ("teacher", "peak", "label")


def check_weight_3d(kind: str) -> str:
    """`kind` if it is one of WEIGHTS_3D, else a ValueError naming the choices."""
    if kind not in WEIGHTS_3D:
        raise ValueError(f"weight_3d must be one of {WEIGHTS_3D}, got {kind!r}")
    return kind


def target_weights(kind: str, own: TeacherView, other: TeacherView) -> torch.Tensor | None:
    """Where one view's delta / location targets count, (B, 21, S, S), or None for the
    teacher's heatmaps (the paper's H*, `kind="teacher"`).

    The paper weights D* and L* by the teacher's heatmap of the same view, so a joint counts
    about as its confidence squared; but a joint the view is unsure of is exactly one whose
    pseudo-label came from the other view and improved (measured in
    docs/results/diagnostics/label_quality_by_confidence.py: in the top confidence quartile
    the labels are no better than the teacher, in the bottom one 5 mm better). "peak" counts
    every joint alike with a unit Gaussian at the teacher's peak, as pre-training counts every
    labelled joint; "label" scales that Gaussian by max(conf own, conf other), the confidence
    of the view a beta = inf label was taken from. Heatmap targets stay the teacher's.
    Measured on one reduced in-domain cell, "peak" changed nothing (README, S2DHand)."""
    if check_weight_3d(kind) == "teacher":
        return None
    unit = cell_gaussians(own.peaks)
    if kind == "peak":
        return unit
    return unit * torch.maximum(own.confidence, other.confidence)[..., None, None]  # "label"


def json_number(x: torch.Tensor) -> float | None:
    """A scalar for the JSON log: None (null) where it is inf or NaN, which strict JSON lacks."""
    v = float(x.detach())
    return v if math.isfinite(v) else None


@torch.no_grad()
def initial_rotation_from(model: DetNet, pairs: PairSet, n: int, bf16: bool, batch: int = 64) -> torch.Tensor:
    """Paper step "Initialisation": R0 = mean over the first n pairs of rot(J̄1_i, J̄2_i)."""
    j1s, j2s = [], []
    for start in range(0, min(n, len(pairs)), batch):
        idx = torch.arange(start, min(start + batch, n, len(pairs)))
        x1, x2 = pairs.batch(idx)
        j1s.append(teacher_predict(model, x1, bf16).joints)
        j2s.append(teacher_predict(model, x2, bf16).joints)
    return s2dhand.initial_rotation(torch.cat(j1s), torch.cat(j2s))


@torch.no_grad()
def ema_update(teacher: torch.nn.Module, student: torch.nn.Module, momentum: float) -> None:
    """θ̄ <- m θ̄ + (1 - m) θ for parameters; BatchNorm statistics follow the same average."""
    for t, s in zip(teacher.state_dict().values(), student.state_dict().values()):
        if t.dtype.is_floating_point:
            t.mul_(momentum).add_(s, alpha=1.0 - momentum)
        else:
            t.copy_(s)


def adapt(cfg: AdaptConfig, resume: bool = False, pairs: PairSet | None = None) -> dict:
    """Run the adaptation; returns the summary (also <out>/log.json). Writes the adapted model
    to <out>/adapted.pt (teacher weights, learned R) and the resumable state to <out>/last.pt."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    pairs = pairs if pairs is not None else load_pairs(cfg.data, cfg.split, cfg.cams, cfg.limit)
    torch.manual_seed(cfg.seed)
    student, payload = load_checkpoint(cfg.checkpoint)
    source_sha256 = file_sha256(cfg.checkpoint)
    bone_mm = float(payload.get("reference_bone_mm", DEFAULT_REFERENCE_BONE_MM))
    student.to(memory_format=torch.channels_last)  # 25% faster bf16 convolutions here
    teacher = copy.deepcopy(student).eval()
    student.train()
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    last = out / "last.pt"
    start_epoch, start_step, history, steps_log, elapsed = 0, 0, [], [], 0.0
    if resume and last.exists():
        state = read_checkpoint(last)
        check_resumable(state, cfg, source_sha256, last)
        student.load_state_dict(state["state_dict"])
        teacher.load_state_dict(state["teacher"])
        opt.load_state_dict(state["optimizer"])
        r, r0 = state["rotation"].double(), state["rotation0"].double()
        start_epoch, start_step = state["epoch"], state["step"]
        history, steps_log, elapsed = state["history"], state["steps_log"], state["elapsed_s"]
        print(f"resuming from {last}: epoch {start_epoch}, step {start_step}")
    else:
        t0 = time.perf_counter()
        r0 = initial_rotation_from(teacher, pairs, cfg.n_init, cfg.bf16).double()
        r = r0.clone()
        print(f"initial R from {min(cfg.n_init, len(pairs))} pairs: {rotation_angle(r0.numpy()):.1f}° "
              f"({time.perf_counter() - t0:.1f} s)")

    def save(epoch: int, step: int) -> None:
        save_checkpoint(last, student, teacher=teacher.state_dict(), optimizer=opt.state_dict(),
                        rotation=r, rotation0=r0, epoch=epoch, step=step, history=history,
                        steps_log=steps_log, elapsed_s=elapsed, reference_bone_mm=bone_mm,
                        adapt_config=config_record(cfg), source_sha256=source_sha256)

    steps_per_epoch = len(pairs) // cfg.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{len(pairs)} pairs is less than one batch of {cfg.batch_size}")
    print(f"adapt: {len(pairs)} pairs {cfg.cams[0]}-{cfg.cams[1]}, {cfg.epochs} epochs x {steps_per_epoch} "
          f"steps of {cfg.batch_size}, lr {cfg.lr}, alpha {cfg.alpha}, beta {cfg.beta}, "
          f"ABM {cfg.use_abm}, RGR {cfg.use_rgr}")
    stopped, steps_run = False, 0
    with stop_on_signal() as flag:
        for epoch in range(start_epoch, cfg.epochs):
            batches = epoch_batches(len(pairs), cfg.batch_size, cfg.seed, epoch)
            first = start_step if epoch == start_epoch else 0
            bar = tqdm(range(first, steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step",
                       file=sys.stdout, mininterval=2.0)
            t0 = time.perf_counter()
            for step in bar:
                x1, x2 = pairs.batch(batches[step])
                # 1. teacher predicts both views
                v1, v2 = teacher_predict(teacher, x1, cfg.bf16), teacher_predict(teacher, x2, cfg.bf16)
                j1, c1, j2, c2 = v1.joints, v1.confidence, v2.joints, v2.confidence
                if not all(bool(torch.isfinite(t).all()) for t in (j1, c1, j2, c2)):
                    raise FloatingPointError(f"the teacher's predictions are not finite at epoch {epoch}, step "
                                             f"{step}; {last} holds the last saved state")
                # 2. pseudo-labels (ABM + RGR) with the current R
                y1, y2 = s2dhand.pseudo_labels(j1, j2, c1, c2, r.float(), alpha=cfg.alpha, beta=cfg.beta,
                                               use_abm=cfg.use_abm, use_rgr=cfg.use_rgr,
                                               iters=cfg.rgr_iters, scale=cfg.scale)
                w1, w2 = target_weights(cfg.weight_3d, v1, v2), target_weights(cfg.weight_3d, v2, v1)
                targets = make_targets(torch.cat([y1, y2]), heatmaps=torch.cat([v1.heatmaps, v2.heatmaps]),
                                       weight=None if w1 is None else torch.cat([w1, w2]))
                # 3. student step on both views
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    pred = student(torch.cat([x1, x2]).contiguous(memory_format=torch.channels_last))
                terms = detnet_loss(pred.heatmaps.float(), pred.delta.float(), pred.location.float(), targets)
                opt.zero_grad(set_to_none=True)
                terms.total.backward()
                # A step whose loss or gradient is not finite (bf16 overflow, a degenerate batch) is
                # skipped and logged: one Adam step on inf / NaN would poison student, teacher and R.
                grads = [q.grad for q in student.parameters() if q.grad is not None]
                finite = bool(torch.isfinite(terms.total) & torch.isfinite(torch.nn.utils.get_total_norm(grads)))
                if finite:
                    opt.step()
                    # 4. teacher EMA; 5. R EMA on SO(3)
                    ema_update(teacher, student, cfg.teacher_momentum)
                    r = s2dhand.update_rotation(r, s2dhand.batch_rotation(j1.double(), j2.double()),
                                                cfg.rotation_momentum).double()
                shift = float(torch.cat([y1 - j1, y2 - j2]).norm(dim=-1).mean()) * bone_mm
                steps_log.append({"epoch": epoch, "step": step, "skipped": not finite,
                                  "loss": json_number(terms.total),
                                  "heatmap": json_number(terms.heatmap),
                                  "location": json_number(terms.location),
                                  "pseudo_shift_mm": shift,
                                  "view1_weight": float((c1 > c2).float().mean()),
                                  "r_drift_deg": float(rotation_angle(r.numpy(), r0.numpy()))})
                bar.set_postfix(loss=f"{float(terms.total.detach()):.3f}", drift=f"{steps_log[-1]['r_drift_deg']:.2f}°")
                steps_run += 1
                if flag["stop"] or steps_run == cfg.stop_after:
                    elapsed += time.perf_counter() - t0
                    save(epoch, step + 1)
                    print(f"stopped: state saved to {last} (epoch {epoch}, step {step + 1}); --resume continues")
                    stopped = True
                    break
            if stopped:
                break
            elapsed += time.perf_counter() - t0
            epoch_steps = [s for s in steps_log if s["epoch"] == epoch]
            ep = [s for s in epoch_steps if not s.get("skipped")]  # states from before skipping have no key
            if not ep:
                raise FloatingPointError(f"no step of epoch {epoch + 1} had a finite loss and gradient; "
                                         f"{last} holds the last saved state")
            history.append({"epoch": epoch + 1, **{k: float(np.mean([s[k] for s in ep]))
                            for k in ("loss", "heatmap", "location", "pseudo_shift_mm")},
                            "r_drift_deg": ep[-1]["r_drift_deg"],
                            "skipped_steps": len(epoch_steps) - len(ep)})
            save(epoch + 1, 0)
    summary = {"config": config_record(cfg), "source_sha256": source_sha256, "pairs": len(pairs),
               "history": history, "adapt_seconds": elapsed, "finished": not stopped,
               "rotation0": r0.tolist(), "rotation": r.tolist(),
               "r_drift_deg": float(rotation_angle(r.numpy(), r0.numpy()))}
    if not stopped:
        final = out / "adapted.pt"
        save_checkpoint(final, teacher, rotation=r, rotation0=r0, reference_bone_mm=bone_mm,
                        cams=list(cfg.cams), pairs_fingerprint=pairs_fingerprint(pairs), n_pairs=len(pairs),
                        adapt_config=summary["config"], source_sha256=source_sha256, history=history)
        summary["checkpoint"] = str(final)
    (out / "log.json").write_text(json.dumps({**summary, "steps": steps_log}, indent=2) + "\n")
    if history:
        h = history[-1]
        print(f"summary: {len(history)} epochs on {len(pairs)} pairs, last loss {h['loss']:.3f}, "
              f"pseudo-labels moved {h['pseudo_shift_mm']:.1f} mm from the teacher, "
              f"R drift {summary['r_drift_deg']:.2f}°, {elapsed / 60:.1f} min"
              + (f", model {summary.get('checkpoint')}" if not stopped else ", interrupted"))
    return summary


def pairs_fingerprint(pairs: PairSet) -> str:
    """SHA-256 over the adaptation images, recorded so a bundle says what it was adapted on."""
    import hashlib

    h = hashlib.sha256()
    h.update(pairs.images1.numpy().tobytes())
    h.update(pairs.images2.numpy().tobytes())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m adapter adapt", description=__doc__.splitlines()[0])
    d = AdaptConfig()
    p.add_argument("--checkpoint", default=d.checkpoint)
    p.add_argument("--data", default=d.data)
    p.add_argument("--split", default=d.split)
    p.add_argument("--cams", nargs=2, default=list(d.cams))
    p.add_argument("--out", default=d.out)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--n-init", type=int, default=d.n_init)
    p.add_argument("--limit", type=int, default=d.limit)
    p.add_argument("--alpha", type=float, default=d.alpha)
    p.add_argument("--beta", type=float, default=d.beta, help="1, 2.718..., or inf")
    p.add_argument("--no-abm", dest="use_abm", action="store_false")
    p.add_argument("--no-rgr", dest="use_rgr", action="store_false")
    p.add_argument("--rgr-iters", type=int, default=d.rgr_iters)
    p.add_argument("--scale", choices=["rms", "lsq", "bone"], default=d.scale,
                   help="how view 2 is brought to view 1's scale before merging")
    p.add_argument("--weight-3d", choices=WEIGHTS_3D, default=d.weight_3d,
                   help="where the delta / location targets count (target_weights)")
    p.add_argument("--no-bf16", dest="bf16", action="store_false")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--stop-after", type=int, default=0)
    p.add_argument("--resume", action="store_true")
    a = p.parse_args(argv)
    cfg = AdaptConfig(checkpoint=a.checkpoint, data=a.data, split=a.split, cams=tuple(a.cams), out=a.out,
                      epochs=a.epochs, batch_size=a.batch_size, lr=a.lr, n_init=a.n_init, limit=a.limit,
                      alpha=a.alpha, beta=a.beta, use_abm=a.use_abm, use_rgr=a.use_rgr,
                      rgr_iters=a.rgr_iters, scale=a.scale, weight_3d=a.weight_3d, bf16=a.bf16, seed=a.seed,
                      stop_after=a.stop_after)
    print("config:", json.dumps(asdict(cfg), default=str))
    return 0 if adapt(cfg, resume=a.resume)["finished"] else 130
