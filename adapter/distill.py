"""Distillation of an off-the-shelf estimator (MediaPipe Hands) into DetNet on real crops.

    python -m adapter distill --init models/pretrained/detnet_light.pt --out runs/real/distill \
        [--train-frames 0 60] [--labels-3d fused] [--epochs 8]

The teacher's predictions are the capture's npz (../shared/data/multiview_real: MediaPipe
Hands 0.10.21, every camera and frame on its own), so MediaPipe itself is not needed here.
Crops: the real JPEGs of ../shared/data/real_pairs cut around MediaPipe's own 2D (the boxes
a detector gives; adapter.data.real_pairs.crop_frame), only for the frames in
`train_frames` [first, end): the other frames are held out, neither their images nor their
predictions are read (nor are they used for the rotations below).

Which label feeds which term of the DetNet loss (adapter.loss, the weights unchanged):
- heatmap term (100 x): Gaussians at MediaPipe's 2D image landmarks mapped into the crop
  (its 2D is good: docs/results/real_pairs.md);
- delta (bone directions, 1 x) and location (root-relative joints / 0->9 bone, 10 x)
  terms: the 3D label, `labels_3d`:
  'world': MediaPipe's world landmarks of that camera alone (its 3D is poor: docs/results/real_pairs.md);
  'fused': S2DHand's dual-view merge without calibration: every other camera c' of
  `cams` that saw the hand in that frame has its world landmarks rotated into this camera
  by the relative R estimated from MediaPipe's own predictions (handpose.rotation.
  estimate_rotation: 2D + 3D + intrinsics, over the training frames; `rotation='paper'`:
  S2DHand's 3D-only per-frame Kabsch + chordal mean), brought to this view's 0->9 bone,
  and averaged joint by joint with this view's (a plain mean: MediaPipe gives no per-joint
  confidence to attend on, only a per-hand handedness score). With `--cams A B` that is
  exactly a pair's two views.
Rehearsal (`--rehearsal data/source`): synthetic crops mixed into the same batches with
their own ground truth in every term (heatmaps from their 2D, delta / location from their
3D), so the real-image fine-tune does not forget the synthetic domain.
No calibration and no reference are read to make a label. The training itself is
adapter.pretrain's loop (`pretrain(cfg, crops=CropSet)`), fine-tuning `--init`, at
`--precision` (auto: fp32 where bf16 is not native; adapter.runtime) on `--device`.
Caveat for any evaluation against bench.bench_real's reference: it is MediaPipe's 2D
triangulated, so a model distilled from MediaPipe is flattered by it, as MediaPipe is.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from adapter.augment import AugmentConfig
from adapter.cli import parse_resumable, setting
from adapter.errors import ConfigError
from adapter.pretrain import CropSet, PretrainConfig, pretrain
from adapter.runtime import PRECISIONS

LABELS_3D = ("world", "fused")
ROTATIONS = ("estimated", "paper")


@dataclass(frozen=True)
class DistillConfig:
    """Every setting of one distillation; the command line is built from these fields."""

    init: str = setting("models/pretrained/detnet_light.pt", "the DetNet to fine-tune")
    out: str = setting("runs/real/distill", "folder for detnet_<trunk>.pt, last.pt, summary.json, distill.json")
    capture: str = setting("", "the capture's npz ('': ../shared/data/multiview_real/mediapipe_4cams.npz)")
    images: str = setting("", "the capture's JPEG folder ('': ../shared/data/real_pairs)")
    cams: tuple[int, ...] = setting((0, 1, 2, 3), "cameras whose crops are labelled and trained on")
    train_frames: tuple[int, int] = setting((0, 60), "frames [first, end) trained on; all others are held out")
    labels_3d: str = setting("fused", "3D label of the delta / location terms", choices=LABELS_3D)
    rotation: str = setting("estimated", "the relative R of the fusion: estimate_rotation (2D+3D+K) or "
                            "the paper's 3D-only Kabsch mean", choices=ROTATIONS)
    epochs: int = setting(8, "passes over the crops")
    batch_size: int = setting(32, "crops per step")
    lr: float = setting(2e-4, "Adam learning rate after the warm-up (fine-tuning: below pre-training's 1e-3)")
    loss_readout: float = setting(0.0, "weight of the loss's read-out term (adapter.loss; 0: the reference's loss)")
    warmup_steps: int = setting(10, "steps of linear warm-up")
    final_lr_fraction: float = setting(0.05, "the cosine decay ends at this fraction of --lr")
    precision: str = setting("auto", "fp32, bf16, or auto (fp32 where bf16 is not native; adapter.runtime)",
                             choices=PRECISIONS)
    device: str = setting("cpu", "torch device: cpu, cuda or cuda:N (refused where it is not available)")
    augment: bool = setting(True, "augmentation (the --aug-* settings)")
    seed: int = setting(0, "seed of the batch order and augmentation")
    threads: int = setting(1, "torch intra-op threads (0: torch's default)")
    limit: int = setting(0, "use only the first N crops (0: all); for tests")
    rehearsal: tuple[str, ...] = setting((), "synthetic sets whose train-split crops are mixed in with their own "
                                         "labels, against forgetting (none by default)")
    rehearsal_count: int = setting(0, "how many rehearsal crops (the first N; 0: as many as real crops)")
    augmentation: AugmentConfig = setting(default_factory=AugmentConfig, prefix="aug")


@dataclass
class TeacherCrops:
    """The labelled real crops: `crops` (CropSet: images (N, 3, 128, 128) uint8 RGB, uv
    (N, 21, 2) crop px = MediaPipe's 2D, joints (N, 21, 3) mm wrist-relative camera axes =
    the 3D label); cams, frames (N,) which camera and capture frame each crop is;
    rotations {(a, b): R (3, 3), x_b = R @ x_a} the fusion used (empty for 'world')."""

    crops: CropSet
    cams: np.ndarray
    frames: np.ndarray
    rotations: dict[tuple[int, int], np.ndarray]


def fuse_views(own: np.ndarray, others: list[np.ndarray]) -> np.ndarray:
    """Plain per-joint mean of one view's wrist-relative 3D (21, 3) and other views' 3D
    already rotated into its axes (each (21, 3)), every other view first brought to this
    view's wrist -> middle-MCP bone. Returns (21, 3) in the own view's axes and scale."""
    from handpose.geometry import bone_length, scale_to_bone, wrist_align

    own = wrist_align(own)
    views = [own] + [scale_to_bone(wrist_align(o), bone_length(own)) for o in others]
    return np.mean(views, axis=0)


def teacher_rotations(world: dict[int, tuple[np.ndarray, np.ndarray]], uv: np.ndarray, K: np.ndarray,
                      cams: tuple[int, ...], frames: np.ndarray, how: str) -> dict[tuple[int, int], np.ndarray]:
    """Relative R (x_b = R @ x_a) of every camera pair a < b of `cams`, from MediaPipe's own
    predictions on `frames` only (the training frames) where both saw the hand. world: cam
    -> (its frames (M,), world landmarks (M, 21, 3)); uv (C, F, 21, 2) full-image px; K
    (C, 3, 3). how: 'estimated' (estimate_rotation, 2D+3D+K) or 'paper' (3D Kabsch mean)."""
    from handpose.geometry import kabsch, mean_rotation, wrist_align
    from handpose.rotation import estimate_rotation

    out = {}
    for ia, a in enumerate(cams):
        for b in cams[ia + 1:]:
            common = np.intersect1d(np.intersect1d(world[a][0], world[b][0]), frames)
            if len(common) < 3:
                continue
            ja = world[a][1][np.searchsorted(world[a][0], common)]
            jb = world[b][1][np.searchsorted(world[b][0], common)]
            if how == "paper":
                out[(a, b)] = mean_rotation(kabsch(wrist_align(ja), wrist_align(jb)))
            else:
                out[(a, b)] = estimate_rotation(ja, jb, None, None, uv[a, common], uv[b, common], K[a], K[b])[0]
    return out


def rotate_into(joints: np.ndarray, rotations: dict[tuple[int, int], np.ndarray], src: int, dst: int) -> np.ndarray:
    """Camera src's 3D (..., 21, 3) in camera dst's axes, with `rotations` {(a, b): R,
    x_b = R @ x_a, a < b}."""
    if src < dst:
        return joints @ rotations[(src, dst)].T  # x_dst = R x_src: rows P_dst = P_src @ R.T
    return joints @ rotations[(dst, src)]  # x_src = R x_dst: rows P_dst = P_src @ R


def teacher_crops(cfg: DistillConfig) -> TeacherCrops:
    """Cut and label the training frames' crops of `cfg.cams` (see the module docstring for
    which label is which). Frames outside cfg.train_frames are never opened."""
    from adapter.data.real_pairs import available_frames, crop_frame, images_dir, load_capture, mediapipe_world

    first, end = cfg.train_frames
    if not 0 <= first < end:
        raise ConfigError(f"--train-frames needs 0 <= first < end, got {first} {end}")
    capture = load_capture(cfg.capture or None)
    root = Path(cfg.images) if cfg.images else images_dir()
    cams = tuple(capture.camera(c) for c in cfg.cams)
    if len(set(cams)) != len(cams):
        raise ConfigError(f"--cams lists a camera twice: {cfg.cams}")
    if cfg.labels_3d not in LABELS_3D or cfg.rotation not in ROTATIONS:
        raise ConfigError(f"--labels-3d one of {LABELS_3D}, --rotation one of {ROTATIONS}")
    if cfg.labels_3d == "fused" and len(cams) < 2:
        raise ConfigError("--labels-3d fused needs two or more --cams")
    frames_all = np.arange(first, min(end, capture.det_mask.shape[1]))
    world = {}
    for c in cams:
        wf, w = mediapipe_world(capture.path, c)
        keep = (wf >= first) & (wf < end)  # held-out frames' predictions are dropped on reading
        world[c] = (wf[keep], w[keep])
    rotations = (teacher_rotations(world, capture.uv, capture.K, cams, frames_all, cfg.rotation)
                 if cfg.labels_3d == "fused" else {})

    images, uvs, joints, which, frame_ids = [], [], [], [], []
    for c in cams:
        own_frames = np.intersect1d(available_frames(capture, root, c), world[c][0])
        for f in own_frames[(own_frames >= first) & (own_frames < end)]:
            if cfg.limit and len(images) >= cfg.limit:
                break
            f = int(f)
            crop, affine = crop_frame(capture, root, c, f)
            w_own = world[c][1][np.searchsorted(world[c][0], f)]
            if cfg.labels_3d == "fused":
                others = [rotate_into(world[o][1][np.searchsorted(world[o][0], f)], rotations, o, c)
                          for o in cams if o != c and f in world[o][0] and (min(c, o), max(c, o)) in rotations]
                w_own = fuse_views(w_own, others)
            uv = capture.uv[c, f] @ affine[:, :2].T + affine[:, 2]
            images.append(np.ascontiguousarray(crop.transpose(2, 0, 1)))
            uvs.append(uv)
            joints.append(w_own - w_own[0])
            which.append(c)
            frame_ids.append(f)
    if not images:
        raise ConfigError(f"no crop of cameras {cams} in frames {first}-{end - 1}")
    crops = CropSet(torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(uvs).astype(np.float32)),
                    torch.from_numpy(np.stack(joints).astype(np.float32)))
    return TeacherCrops(crops, np.array(which), np.array(frame_ids), rotations)


def distill(cfg: DistillConfig, resume: bool = False) -> dict:
    """Label the training frames' crops (`teacher_crops`) and fine-tune cfg.init on them
    with adapter.pretrain's loop. Writes <out>/detnet_<trunk>.pt (its payload carries
    `distill_config`), summary.json (pretrain's) and distill.json (this config, the crops
    per camera, the frames trained on, the fusion's rotations). resume: continue from
    <out>/last.pt (saved every epoch and on SIGTERM/SIGINT). Returns distill.json's dict."""
    from adapter.checkpoint import load_checkpoint, save_checkpoint

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    teacher = teacher_crops(cfg)
    crops = teacher.crops
    if cfg.rehearsal:
        from adapter.pretrain import load_crops

        synth = load_crops(cfg.rehearsal, "train", cfg.rehearsal_count or len(crops))
        crops = CropSet(torch.cat([crops.images, synth.images]), torch.cat([crops.uv, synth.uv]),
                        torch.cat([crops.joints, synth.joints]))
    trunk = load_checkpoint(cfg.init)[0].cfg.trunk
    pcfg = PretrainConfig(data=("<real crops: adapter.distill>",), out=cfg.out, trunk=trunk, epochs=cfg.epochs,
                          batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=cfg.warmup_steps,
                          final_lr_fraction=cfg.final_lr_fraction, precision=cfg.precision, device=cfg.device,
                          augment=cfg.augment,
                          seed=cfg.seed, threads=cfg.threads, init=cfg.init, augmentation=cfg.augmentation,
                          loss_readout=cfg.loss_readout)
    summary = pretrain(pcfg, resume=resume, crops=crops)
    record = {"config": json.loads(json.dumps(asdict(cfg))), "crops": len(teacher.crops),
              "rehearsal_crops": len(crops) - len(teacher.crops),
              "crops_per_camera": {int(c): int((teacher.cams == c).sum()) for c in np.unique(teacher.cams)},
              "frames_trained": sorted({int(f) for f in teacher.frames}),
              "rotations": {f"{a}-{b}": np.round(r, 6).tolist() for (a, b), r in teacher.rotations.items()},
              "labels": {"heatmap": "MediaPipe 2D image landmarks (crop px)",
                         "delta_location": {"world": "MediaPipe world landmarks of the camera itself",
                                            "fused": f"mean of the camera's and the other views' MediaPipe world "
                                                     f"landmarks rotated by R ({cfg.rotation})"}[cfg.labels_3d]},
              "train_seconds": summary["train_seconds"], "history": summary["history"],
              "finished": summary["finished"], "checkpoint": summary.get("checkpoint")}
    if summary["finished"]:
        final = Path(summary["checkpoint"])
        model, payload = load_checkpoint(final)
        extra = {k: v for k, v in payload.items() if k not in ("format", "state_dict", "config")}
        save_checkpoint(final, model, **extra, distill_config=record["config"],
                        distill_frames_trained=record["frames_trained"])
    (Path(cfg.out) / "distill.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def parse_args(argv: list[str] | None = None) -> tuple[DistillConfig, bool]:
    """The command line as (config, resume)."""
    return parse_resumable(DistillConfig, "python -m adapter distill", __doc__.splitlines()[0], argv)


def main(argv: list[str] | None = None) -> int:
    cfg, resume = parse_args(argv)
    print("config:", json.dumps(asdict(cfg)))
    record = distill(cfg, resume=resume)
    print(f"distilled: {record['crops']} crops of frames {cfg.train_frames[0]}-{cfg.train_frames[1] - 1}, "
          f"{cfg.labels_3d} 3D labels, {record['train_seconds'] / 60:.1f} min, model {record['checkpoint']}")
    return 0 if record["finished"] else 130
