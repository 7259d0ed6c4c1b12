"""S2DHand adaptation (paper section 4, Fig. 3): a pre-trained single-view DetNet adapted to
one fixed camera pair from unlabeled image pairs, without camera parameters.

    python -m adapter adapt --checkpoint models/pretrained/detnet_light.pt \
        --data data/h1 --cams top_left top_right --out runs/adapt_h1_tl_tr

The loop, in the paper's order, for every batch of pairs (x1, x2) (`adaptation_step`; the teacher's
pieces are adapter.teacher's, the settings adapter.adapt_config's):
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

Every setting is a field of `AdaptConfig`, and its command-line option is built from it
(adapter.cli). The epoch loop around the step (resume, SIGTERM, saves every `save_every`
steps and at epoch ends) is adapter.training's, shared with pre-training. A diagnosis can
put in its own initial R or pseudo-label function (`adapt(..., initial_rotation=, labels=)`).
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from adapter import s2dhand
from adapter.adapt_config import AdaptConfig, check_resumable, config_record, stored_config
from adapter.checkpoint import (
    file_sha256,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from adapter.cli import parse_resumable
from adapter.detnet import DetNet
from adapter.errors import ConfigError, StaleStateError, TrainingError
from adapter.loss import LossTerms, Targets, make_targets
from adapter.pairset import PairSet, load_pairs, open_pairs, pairs_fingerprint
from adapter.runtime import (
    PrecisionChoice,
    choose_precision,
    maybe_compile,
    precision_trial,
    resolve_device,
    resumed_precision,
    step_loss,
)
from adapter.teacher import (
    TeacherView,
    ema_update,
    in_camera,
    initial_rotation_from,
    target_weights,
    teacher_predict,
    to_ray,
)
from adapter.training import Schedule, epoch_batches, run_epochs, steps_per_epoch
from handpose.bundle import json_safe
from handpose.geometry import rotation_angle
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM

__all__ = ["AdaptConfig", "StaleStateError", "PairSet", "TeacherView", "LabelFn", "adapt", "load_pairs",
           "open_pairs", "paper_labels", "config_record", "stored_config", "check_resumable", "main"]


LabelFn = Callable[[torch.Tensor, TeacherView, TeacherView, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""A pseudo-label function: (the batch's indices into the pairs (B,), the teacher on view 1,
on view 2, the current R (3, 3) float64, x2 = R @ x1) -> labels (y1, y2), each (B, 21, 3)
root-relative in the teacher's scale-free unit. Views and labels are in the camera frames
(with --frame ray, `adapt` rotates the views there first and the labels back after). The
paper's is `paper_labels(cfg)`; a diagnosis may put others in (diagnostics/in_domain_cell.py:
oracle labels)."""


def paper_labels(cfg: AdaptConfig) -> LabelFn:
    """The paper's pseudo-labels with the config's switches: y = α ABM + (1 - α) RGR
    (s2dhand.pseudo_labels) of the teacher's two views with the current R."""

    def labels(index: torch.Tensor, v1: TeacherView, v2: TeacherView, r: torch.Tensor):
        return s2dhand.pseudo_labels(v1.joints, v2.joints, v1.confidence, v2.confidence, r.float(),
                                     alpha=cfg.alpha, beta=cfg.beta, use_abm=cfg.use_abm, use_rgr=cfg.use_rgr,
                                     iters=cfg.rgr_iters, scale=cfg.scale)

    return labels


def targets_to(t: Targets, device: torch.device) -> Targets:
    """The targets on `device` (they are made on the CPU, with the pseudo-labels)."""
    return Targets(*(None if v is None else v.to(device) for v in t))


def first_batch_loss(cfg: AdaptConfig, teacher: DetNet, student: torch.nn.Module, pairs: PairSet,
                     precision: str, device: torch.device) -> torch.Tensor:
    """The student's loss on the first batch of epoch 0, the teacher's fp32 predictions as
    targets (no pseudo-labels: enough for `--precision auto` to time and compare a step)."""
    x1, x2 = pairs.batch(epoch_batches(len(pairs), cfg.batch_size, cfg.seed, 0)[0])
    v1, v2 = teacher_predict(teacher, x1, "fp32", device), teacher_predict(teacher, x2, "fp32", device)
    t = make_targets(torch.cat([v1.joints, v2.joints]), heatmaps=torch.cat([v1.heatmaps, v2.heatmaps]),
                     bone_norm=cfg.bone_norm)
    return step_loss(student, torch.cat([x1, x2]).to(device), targets_to(t, device), device, precision,
                     cfg.loss_weights).total


def freeze_batchnorm(model: torch.nn.Module) -> None:
    """BatchNorm layers normalise with their stored statistics and never update them, while
    the rest of `model` trains."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


@dataclass
class AdaptState:
    """An adaptation in progress, what the steps change and a save writes: the student θ and
    its optimiser, the teacher θ̄, R and R0 (3, 3) float64 (x2 = R @ x1), the epochs' history,
    the steps' log, and where the run goes on (epoch, step) after `elapsed` training seconds."""

    student: DetNet
    teacher: DetNet
    optimizer: torch.optim.Optimizer
    rotation: torch.Tensor
    rotation0: torch.Tensor
    history: list[dict] = field(default_factory=list)
    steps_log: list[dict] = field(default_factory=list)
    epoch: int = 0
    step: int = 0
    elapsed: float = 0.0


@dataclass(frozen=True)
class AdaptRun:
    """What every step of one adaptation uses unchanged: the config, the pairs, the
    pseudo-label function, the student's forward and loss (`forward(x, targets)`, compiled
    with --compile), the device and precision, the pre-trained file's sha256, the reference
    bone in mm, the resumable state's path and the per-step callback."""

    cfg: AdaptConfig
    pairs: PairSet
    labels: LabelFn
    forward: Callable[[torch.Tensor, Targets], LossTerms]
    device: torch.device
    choice: PrecisionChoice
    source_sha256: str
    bone_mm: float
    last: Path
    on_step: Callable[[dict], None] | None = None


def resumed_state(last: Path, cfg: AdaptConfig, source_sha256: str, student: DetNet, teacher: DetNet,
                  optimizer: torch.optim.Optimizer) -> tuple[AdaptState, PrecisionChoice]:
    """The state saved in `last`, loaded into the models and the optimiser, and the precision
    it trained with; a StaleStateError where it is not this run (check_resumable)."""
    saved = read_checkpoint(last)
    check_resumable(saved, cfg, source_sha256, last)
    student.load_state_dict(saved["state_dict"])
    teacher.load_state_dict(saved["teacher"])
    optimizer.load_state_dict(saved["optimizer"])
    state = AdaptState(student, teacher, optimizer, saved["rotation"].double(), saved["rotation0"].double(),
                       saved["history"], saved["steps_log"], saved["epoch"], saved["step"], saved["elapsed_s"])
    choice = resumed_precision(saved, stored_config(saved["adapt_config"])["precision"])
    print(f"resuming from {last}: epoch {state.epoch}, step {state.step}")
    return state, choice


def initial_state(cfg: AdaptConfig, student: DetNet, teacher: DetNet, optimizer: torch.optim.Optimizer,
                  pairs: PairSet, device: torch.device, initial_rotation: np.ndarray | torch.Tensor | None
                  ) -> tuple[AdaptState, PrecisionChoice]:
    """A new run: the precision chosen (runtime.choose_precision, on the first batch) and the
    paper's initialisation step, R0 from the teacher on the first n_init pairs (or the R0 given)."""
    choice = choose_precision(cfg.precision, device, lambda: precision_trial(
        student, lambda m, p: first_batch_loss(cfg, teacher, m, pairs, p, device), device))
    if initial_rotation is not None:
        r0 = torch.as_tensor(np.asarray(initial_rotation), dtype=torch.float64)
        print(f"initial R given: {rotation_angle(r0.numpy()):.1f}°")
    else:
        t0 = time.perf_counter()
        r0 = initial_rotation_from(teacher, pairs, cfg.n_init, choice.precision, device=device,
                                   frame=cfg.frame).double()
        print(f"initial R from {min(cfg.n_init, len(pairs))} pairs: {rotation_angle(r0.numpy()):.1f}° "
              f"({time.perf_counter() - t0:.1f} s)")
    return AdaptState(student, teacher, optimizer, r0.clone(), r0), choice


def adaptation_step(run: AdaptRun, state: AdaptState, epoch: int, step: int, index: torch.Tensor) -> dict:
    """One step of Fig. 3 on the pairs `index` (B,): steps 1-5 of the module docstring. Logs
    the step in state.steps_log (skipped, nothing updated, where the loss or a gradient is
    not finite) and returns the progress bar's fields."""
    cfg, pairs, ray = run.cfg, run.pairs, run.cfg.frame == "ray"
    x1, x2 = pairs.batch(index)
    # 1. teacher predicts both views
    v1 = teacher_predict(state.teacher, x1, run.choice.precision, run.device)
    v2 = teacher_predict(state.teacher, x2, run.choice.precision, run.device)
    j1, c1, j2, c2 = v1.joints, v1.confidence, v2.joints, v2.confidence
    if not all(bool(torch.isfinite(t).all()) for t in (j1, c1, j2, c2)):
        raise TrainingError(f"the teacher's predictions are not finite at epoch {epoch}, step "
                            f"{step}; {run.last} holds the last saved state")
    # 2. pseudo-labels (ABM + RGR) with the current R; in the ray frame R relates the
    # cameras, so the views are rotated to them first and the labels back to each crop
    cam1, cam2 = (in_camera(v1, pairs.rays[index, 0]), in_camera(v2, pairs.rays[index, 1])) if ray else (v1, v2)
    y1, y2 = run.labels(index, cam1, cam2, state.rotation)
    if ray:
        y1, y2 = to_ray(y1, pairs.rays[index, 0]), to_ray(y2, pairs.rays[index, 1])
    r_batch = s2dhand.batch_rotation(cam1.joints.double(), cam2.joints.double())
    w1, w2 = target_weights(cfg.weight_3d, v1, v2), target_weights(cfg.weight_3d, v2, v1)
    targets = make_targets(torch.cat([y1, y2]), heatmaps=torch.cat([v1.heatmaps, v2.heatmaps]),
                           weight=None if w1 is None else torch.cat([w1, w2]), bone_norm=cfg.bone_norm)
    # 3. student step on both views
    terms = run.forward(torch.cat([x1, x2]).to(run.device), targets_to(targets, run.device))
    state.optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    # A step whose loss or gradient is not finite (bf16 overflow, a degenerate batch) is
    # skipped and logged: one Adam step on inf / NaN would poison student, teacher and R.
    grads = [q.grad for q in state.student.parameters() if q.grad is not None]
    finite = bool(torch.isfinite(terms.total) & torch.isfinite(torch.nn.utils.get_total_norm(grads)))
    if finite:
        state.optimizer.step()
        # 4. teacher EMA; 5. R EMA on SO(3)
        ema_update(state.teacher, state.student, cfg.teacher_momentum)
        state.rotation = s2dhand.update_rotation(state.rotation, r_batch, cfg.rotation_momentum).double()
    shift = float(torch.cat([y1 - j1, y2 - j2]).norm(dim=-1).mean()) * run.bone_mm
    state.steps_log.append({"epoch": epoch, "step": step, "skipped": not finite,
                            "loss": json_safe(float(terms.total.detach())),  # inf / NaN: null
                            "heatmap": json_safe(float(terms.heatmap.detach())),
                            "location": json_safe(float(terms.location.detach())),
                            "pseudo_shift_mm": shift,
                            "view1_weight": float((c1 > c2).float().mean()),
                            "r_drift_deg": float(rotation_angle(state.rotation.numpy(), state.rotation0.numpy()))})
    if run.on_step is not None:
        run.on_step({**state.steps_log[-1], "steps_per_epoch": steps_per_epoch(len(pairs), cfg.batch_size, "pairs"),
                     "epochs": cfg.epochs})
    return {"loss": f"{float(terms.total.detach()):.3f}", "drift": f"{state.steps_log[-1]['r_drift_deg']:.2f}°"}


def end_epoch(run: AdaptRun, state: AdaptState, epoch: int, seconds: float) -> None:
    """The epoch's means of its finite steps into state.history; a TrainingError where it had none."""
    epoch_steps = [s for s in state.steps_log if s["epoch"] == epoch]
    ep = [s for s in epoch_steps if not s.get("skipped")]  # states from before skipping have no key
    if not ep:
        raise TrainingError(f"no step of epoch {epoch + 1} had a finite loss and gradient; "
                            f"{run.last} holds the last saved state")
    state.history.append({"epoch": epoch + 1, **{k: float(np.mean([s[k] for s in ep]))
                          for k in ("loss", "heatmap", "location", "pseudo_shift_mm")},
                          "r_drift_deg": ep[-1]["r_drift_deg"],
                          "skipped_steps": len(epoch_steps) - len(ep)})


def save_state(run: AdaptRun, state: AdaptState, epoch: int, step: int, elapsed: float) -> None:
    """The resumable state (student, teacher, optimiser, R, R0, logs, config) to run.last,
    to go on at (epoch, step)."""
    save_checkpoint(run.last, state.student, teacher=state.teacher.state_dict(), optimizer=state.optimizer.state_dict(),
                    rotation=state.rotation, rotation0=state.rotation0, epoch=epoch, step=step, history=state.history,
                    steps_log=state.steps_log, elapsed_s=elapsed, reference_bone_mm=run.bone_mm,
                    adapt_config=config_record(run.cfg), source_sha256=run.source_sha256,
                    precision=run.choice.record())


def adapt(cfg: AdaptConfig, resume: bool = False, pairs: PairSet | None = None, *,
          initial_rotation: np.ndarray | torch.Tensor | None = None, labels: LabelFn | None = None,
          on_step: Callable[[dict], None] | None = None) -> dict:
    """Run the adaptation; returns the summary (also <out>/log.json). Writes the adapted model
    to <out>/adapted.pt (teacher weights, learned R) and the resumable state to <out>/last.pt
    (every `save_every` steps, at every epoch's end, and when stopped).

    pairs: the unlabeled pairs, already in memory (else loaded from cfg.data). Injection
    points for diagnoses, outside the config (a resumed state does not know them):
    initial_rotation (3, 3), x2 = R0 @ x1, in place of the initialisation step; labels, a
    `LabelFn` in place of the paper's pseudo-labels. Nothing is written before the pairs,
    the checkpoint and the batch size have been found usable. on_step: called after every
    step with its log entry plus steps_per_epoch and epochs (the job worker records progress)."""
    out = Path(cfg.out)
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    ray = cfg.frame == "ray"
    pairs = pairs if pairs is not None else load_pairs(cfg.data, cfg.split, cfg.cams, cfg.limit, cfg.max_skipped,
                                                       rays=ray)
    if ray and pairs.rays is None:
        raise ConfigError("adapt --frame ray: these pairs came without their crops' ray rotations "
                          "(load_pairs(..., rays=True))")
    per_epoch = steps_per_epoch(len(pairs), cfg.batch_size, "pairs")
    torch.manual_seed(cfg.seed)
    student, payload = load_checkpoint(cfg.checkpoint)
    source_sha256 = file_sha256(cfg.checkpoint)
    bone_mm = float(payload.get("reference_bone_mm", DEFAULT_REFERENCE_BONE_MM))
    student.to(device=device, memory_format=torch.channels_last)  # faster in fp32 and bf16 (runtime.step_loss)
    teacher = copy.deepcopy(student).eval()
    student.train()
    if cfg.freeze_bn:
        freeze_batchnorm(student)
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    last = out / "last.pt"
    if resume and last.exists():
        state, choice = resumed_state(last, cfg, source_sha256, student, teacher, opt)
    else:
        state, choice = initial_state(cfg, student, teacher, opt, pairs, device, initial_rotation)
    out.mkdir(parents=True, exist_ok=True)
    forward = maybe_compile(partial(step_loss, student, device=device, precision=choice.precision,
                                    weights=cfg.loss_weights), cfg.compile)
    run = AdaptRun(cfg, pairs, labels if labels is not None else paper_labels(cfg), forward, device, choice,
                   source_sha256, bone_mm, last, on_step)
    print(f"adapt: {len(pairs)} pairs {cfg.cams[0]}-{cfg.cams[1]}, {cfg.epochs} epochs x {per_epoch} "
          f"steps of {cfg.batch_size}, lr {cfg.lr}, alpha {cfg.alpha}, beta {cfg.beta}, "
          f"ABM {cfg.use_abm}, RGR {cfg.use_rgr}, {choice.precision} ({choice.reason}), {device}, "
          f"compile {cfg.compile}")
    schedule = Schedule.of(cfg, len(pairs), state.epoch, state.step)
    stopped, elapsed = run_epochs(schedule, partial(adaptation_step, run, state), partial(end_epoch, run, state),
                                  partial(save_state, run, state), state.elapsed, last)
    r, r0, history = state.rotation, state.rotation0, state.history
    summary = {"config": config_record(cfg), "source_sha256": source_sha256, "pairs": len(pairs),
               "skipped_pairs": pairs.skipped,
               "history": history, "adapt_seconds": elapsed, "finished": not stopped,
               "rotation0": r0.tolist(), "rotation": r.tolist(),
               "r_drift_deg": float(rotation_angle(r.numpy(), r0.numpy())),
               "precision": choice.record(), "device": str(device)}
    if not stopped:
        final = out / "adapted.pt"
        save_checkpoint(final, teacher, rotation=r, rotation0=r0, reference_bone_mm=bone_mm,
                        cams=list(cfg.cams), pairs_fingerprint=pairs_fingerprint(pairs), n_pairs=len(pairs),
                        adapt_config=summary["config"], source_sha256=source_sha256, history=history,
                        precision=choice.record())
        summary["checkpoint"] = str(final)
    (out / "log.json").write_text(json.dumps({**summary, "steps": state.steps_log}, indent=2) + "\n")
    if history:
        h = history[-1]
        print(f"summary: {len(history)} epochs on {len(pairs)} pairs, last loss {h['loss']:.3f}, "
              f"pseudo-labels moved {h['pseudo_shift_mm']:.1f} mm from the teacher, "
              f"R drift {summary['r_drift_deg']:.2f}°, {elapsed / 60:.1f} min"
              + (f", model {summary.get('checkpoint')}" if not stopped else ", interrupted"))
    return summary


def main(argv: list[str] | None = None) -> int:
    cfg, resume = parse_resumable(AdaptConfig, "python -m adapter adapt", __doc__.splitlines()[0], argv)
    print("config:", json.dumps(asdict(cfg), default=str))
    return 0 if adapt(cfg, resume=resume)["finished"] else 130
