"""The momentum teacher H(θ̄) of S2DHand adaptation (paper Fig. 3): its prediction of one
view (`TeacherView`, `teacher_predict`), the initialisation step's R0 from its predictions
(`initial_rotation_from`), its update θ̄ <- m θ̄ + (1 - m) θ (`ema_update`), where the
student's delta / location targets count (`target_weights`), and, for --frame ray, its
views rotated from the crops' ray frames to the cameras and labels back."""

from __future__ import annotations

from typing import NamedTuple

import torch

from adapter import s2dhand
from adapter.detnet import DetNet
from adapter.errors import ConfigError
from adapter.loss import cell_gaussians
from adapter.pairset import PairSet
from adapter.runtime import autocast

WEIGHTS_3D = ("teacher", "peak", "label")


def check_weight_3d(kind: str) -> str:
    """`kind` if it is one of WEIGHTS_3D, else a ConfigError naming the choices."""
    if kind not in WEIGHTS_3D:
        raise ConfigError(f"weight_3d must be one of {WEIGHTS_3D}, got {kind!r}")
    return kind


class TeacherView(NamedTuple):
    """The teacher on one view: wrist-aligned scale-free joints (B, 21, 3), confidences
    (B, 21), heatmaps (B, 21, S, S), heatmap peaks (B, 21, 2) in cells (col, row)."""

    joints: torch.Tensor
    confidence: torch.Tensor
    heatmaps: torch.Tensor
    peaks: torch.Tensor


@torch.no_grad()
def teacher_predict(model: DetNet, x: torch.Tensor, precision: str = "fp32",
                    device: torch.device = torch.device("cpu")) -> TeacherView:
    """The teacher on a batch x (B, 3, 128, 128) (moved to the model's `device`), under the
    precision's autocast; the view comes back on the CPU in fp32, where the pseudo-labels
    are made."""
    with autocast(device, precision):
        out = model(x.to(device).contiguous(memory_format=torch.channels_last))
    joints = out.joints.float().cpu()
    return TeacherView(joints - joints[:, :1], out.confidence.float().cpu(), out.heatmaps.float().cpu(),
                       out.peaks.float().cpu())


def target_weights(kind: str, own: TeacherView, other: TeacherView) -> torch.Tensor | None:
    """Where one view's delta / location targets count, (B, 21, S, S), or None for the
    teacher's heatmaps (the paper's H*, `kind="teacher"`).

    The paper weights D* and L* by the teacher's heatmap of the same view, so a joint counts
    about as its confidence squared; but a joint the view is unsure of is exactly one whose
    pseudo-label came from the other view and improved (measured by
    diagnostics.label_quality_by_confidence, docs/results/diagnostics/label_quality_*.json:
    the labels gain over the teacher mostly in the low-confidence quartiles). "peak" counts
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


def in_camera(view: TeacherView, rays: torch.Tensor) -> TeacherView:
    """A view whose joints are in its crops' ray frames, with them rotated to the camera:
    rays (B, 3, 3) the crops' camera -> ray rotations (rows: J_cam = J_ray @ R). The wrist
    stays at the origin; confidences, heatmaps and peaks are 2D and unchanged."""
    return view._replace(joints=view.joints @ rays.to(view.joints.dtype))


def to_ray(joints: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Camera-frame joints (B, 21, 3) into the crops' ray frames (J_ray = J_cam @ R.T)."""
    return joints @ rays.to(joints.dtype).transpose(-1, -2)


@torch.no_grad()
def initial_rotation_from(model: DetNet, pairs: PairSet, n: int, precision: str = "fp32", batch: int = 64,
                          device: torch.device = torch.device("cpu"), frame: str = "camera") -> torch.Tensor:
    """Paper step "Initialisation": R0 = mean over the first n pairs of rot(J̄1_i, J̄2_i)
    (frame "ray": the joints first rotated from the crops' ray frames to the cameras)."""
    j1s, j2s = [], []
    for start in range(0, min(n, len(pairs)), batch):
        idx = torch.arange(start, min(start + batch, n, len(pairs)))
        x1, x2 = pairs.batch(idx)
        v1, v2 = teacher_predict(model, x1, precision, device), teacher_predict(model, x2, precision, device)
        if frame == "ray":
            v1, v2 = in_camera(v1, pairs.rays[idx, 0]), in_camera(v2, pairs.rays[idx, 1])
        j1s.append(v1.joints)
        j2s.append(v2.joints)
    return s2dhand.initial_rotation(torch.cat(j1s), torch.cat(j2s))


@torch.no_grad()
def ema_update(teacher: torch.nn.Module, student: torch.nn.Module, momentum: float) -> None:
    """θ̄ <- m θ̄ + (1 - m) θ for parameters; BatchNorm statistics follow the same average."""
    for t, s in zip(teacher.state_dict().values(), student.state_dict().values()):
        if t.dtype.is_floating_point:
            t.mul_(momentum).add_(s, alpha=1.0 - momentum)
        else:
            t.copy_(s)
