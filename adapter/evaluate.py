"""Baseline evaluation per camera and per camera pair (the layout of the paper's Table 2).

    python -m adapter evaluate --checkpoint models/pretrained/detnet_light.pt \
        --data data/h1 data/h2 --out docs/results/baseline_cross

For each headset test split: every crop is predicted once; then per camera Mono (mean
per-joint error of that camera's own predictions), and per camera pair Mono-M, Dual-M with
R from S2DHand's initialisation step (per-frame Kabsch of the two views' wrist-aligned
predictions, chordal mean on SO(3); no labels), the angle between that R and the rig's true
relative rotation, PCK/AUC (20-50 mm), per-joint errors and errors of visible vs occluded
joints. All errors root-relative, mm, after the reference scale alignment (handpose.metrics).
Beside the paper's R it reports handpose.rotation.estimate_rotation's (the predicted 2D
joints mapped back to the full image with each crop's transform, plus the intrinsics), the
route a device that knows its intrinsics would take.
The true R comes from the ground truth itself (Kabsch of all frames' labels, exact for a
rigid rig), so evaluation needs nothing but the split's annotations.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from handpose.crop import INPUT_SIZE, LABEL_FRAMES, crop_to_full, heatmap_to_crop, ray_to_camera
from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
from handpose.metrics import AUC_RANGE_MM, dual_m, joint_errors, mono_m, pck, pck_auc
from handpose.skeleton import JOINT_NAMES, mirror_joints, mirror_uv


@dataclass(frozen=True)
class CameraPredictions:
    """One camera over F frames of a split: frames (F,) ids; pred (F, 21, 3) root-relative in
    the camera frame (any scale); conf (F, 21); gt (F, 21, 3) mm; visible (F, 21) bool;
    optionally the predicted 2D joints uv (F, 21, 2) in full-image px and intrinsics K (3, 3)."""

    frames: np.ndarray
    pred: np.ndarray
    conf: np.ndarray
    gt: np.ndarray
    visible: np.ndarray
    uv: np.ndarray | None = None
    K: np.ndarray | None = None


def common_frames(a: CameraPredictions, b: CameraPredictions) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of the frames both cameras saw, in frame order."""
    _, ia, ib = np.intersect1d(a.frames, b.frames, return_indices=True)
    return ia, ib


def true_rotation(a: CameraPredictions, b: CameraPredictions) -> np.ndarray:
    """The rig's R (view 1 -> view 2) from the labels of the common frames: one Kabsch over
    all their wrist-aligned joints, exact for a rigid rig. (3, 3)"""
    ia, ib = common_frames(a, b)
    return kabsch(wrist_align(a.gt[ia]).reshape(-1, 3), wrist_align(b.gt[ib]).reshape(-1, 3))


def evaluate_pair(a: CameraPredictions, b: CameraPredictions, r_learned: np.ndarray | None = None) -> dict:
    """Mono-M, Dual-M (R from the predictions, the paper's convention), and the R error of
    one camera pair; with `r_learned` (an adapted model's R) also Dual-M and the R error
    with that rotation."""
    ia, ib = common_frames(a, b)
    if len(ia) == 0:
        raise ValueError("the two cameras share no frame")
    pa, pb, ga, gb = a.pred[ia], b.pred[ib], a.gt[ia], b.gt[ib]
    r_est = mean_rotation(kabsch(wrist_align(pa), wrist_align(pb)))
    r_true = true_rotation(a, b)
    return {"frames": int(len(ia)),
            "mono_m": mono_m(pa, pb, ga, gb),
            "dual_m": dual_m(pa, pb, ga, gb, r_est),
            "dual_m_true_r": dual_m(pa, pb, ga, gb, r_true),
            "r_error_deg": float(rotation_angle(r_est, r_true)),
            "r_true_angle_deg": float(rotation_angle(r_true)),
            "r_est": r_est.tolist(),
            **({} if r_learned is None else {
                "dual_m_learned_r": dual_m(pa, pb, ga, gb, r_learned),
                "r_learned_error_deg": float(rotation_angle(r_learned, r_true))}),
            **_estimated_rotation(a, b, ia, ib, r_true)}


def _estimated_rotation(a: CameraPredictions, b: CameraPredictions, ia: np.ndarray, ib: np.ndarray,
                        r_true: np.ndarray) -> dict:
    """handpose.rotation.estimate_rotation on the predictions: the robust 3D route, and the
    2D + 3D route where the predicted 2D joints and the intrinsics are known."""
    from handpose.rotation import estimate_rotation

    two_d = a.uv is not None and b.uv is not None and a.K is not None and b.K is not None
    r, report = estimate_rotation(a.pred[ia], b.pred[ib], a.conf[ia], b.conf[ib],
                                  a.uv[ia] if two_d else None, b.uv[ib] if two_d else None,
                                  a.K if two_d else None, b.K if two_d else None)
    return {"r_estimate_method": report.method, "r_estimate_ok": bool(report.ok),
            "r_estimate_error_deg": float(rotation_angle(r, r_true)),
            "dual_m_estimated_r": dual_m(a.pred[ia], b.pred[ib], a.gt[ia], b.gt[ib], r)}


def evaluate_predictions(cams: dict[str, CameraPredictions]) -> dict:
    """The full report of one split from its per-camera predictions (pure numpy)."""
    per_camera, all_err, all_vis = {}, [], []
    for name, c in cams.items():
        err = joint_errors(c.pred, c.gt)
        all_err.append(err)
        all_vis.append(c.visible)
        vis = c.visible.astype(bool)
        per_camera[name] = {
            "frames": int(len(c.frames)), "mono": float(err.mean()),
            "visible_mm": float(err[vis].mean()) if vis.any() else None,
            "occluded_mm": float(err[~vis].mean()) if (~vis).any() else None,
            "occluded_fraction": float(1.0 - vis.mean()),
            "auc_20_50": pck_auc(err)}
    err = np.concatenate(all_err)
    vis = np.concatenate(all_vis).astype(bool)
    pairs = {f"{a}-{b}": evaluate_pair(cams[a], cams[b]) for a, b in itertools.combinations(sorted(cams), 2)}
    thresholds = np.linspace(*AUC_RANGE_MM, 31)
    return {
        "cameras": per_camera, "pairs": pairs,
        "mean": {k: float(np.mean([p[k] for p in pairs.values()]))
                 for k in ("mono_m", "dual_m", "dual_m_true_r", "dual_m_estimated_r", "r_error_deg",
                           "r_estimate_error_deg")},
        "per_joint_mm": {n: float(e) for n, e in zip(JOINT_NAMES, err.mean(0))},
        "visible_mm": float(err[vis].mean()) if vis.any() else None,
        "occluded_mm": float(err[~vis].mean()) if (~vis).any() else None,
        "pck_thresholds_mm": thresholds.tolist(), "pck": pck(err, thresholds).tolist(),
        "auc_20_50": pck_auc(err)}


@torch.no_grad()
def predict_split(model: torch.nn.Module, root: str | Path, split: str = "test",
                  batch_size: int = 64, cameras: list[str] | None = None,
                  device: str = "cpu", frame: str = "camera") -> dict[str, CameraPredictions]:
    """Predict every crop of a split once (fp32, on `device`: cpu, cuda, cuda:N), grouped
    by camera. Left hands are mirrored into the network by the loader; predictions and
    labels are mirrored back to the true camera frame here, so pairs can be related by the
    rig's rotation. `frame`: what the network's joints are taken to be in: 'camera' (as they
    come), or 'ray': the crop's ray frame, rotated to the camera frame with each crop's K and
    box (handpose.crop.crop_ray_rotation; a device that knows its intrinsics can do this)."""
    if frame not in LABEL_FRAMES:
        raise ValueError(f"unknown frame {frame!r}; expected one of {LABEL_FRAMES}")
    from adapter.data.datasets import SingleViewDataset
    from adapter.runtime import resolve_device

    dev = resolve_device(device)
    ds = SingleViewDataset(root, split, mirror_left=True, cameras=cameras)
    model.eval().to(dev)
    rows: dict[str, list] = {}
    for start in tqdm(range(0, len(ds), batch_size), desc=f"predict {Path(root).name}/{split}", leave=False):
        items = [ds[i] for i in range(start, min(start + batch_size, len(ds)))]
        x = torch.stack([torch.as_tensor(it["image"]) for it in items]).to(dev)
        out = model(x)
        joints = wrist_align(out.joints.double().cpu().numpy())
        uv_crop = heatmap_to_crop(out.peaks.double().cpu().numpy())
        for k, (it, j, c, uv) in enumerate(zip(items, joints, out.confidence.double().cpu().numpy(), uv_crop)):
            row = int(ds.rows[start + k])
            gt = np.asarray(it["joints"], dtype=np.float64)
            if it.get("mirrored", False):
                j, gt, uv = mirror_joints(j), mirror_joints(gt), mirror_uv(uv, INPUT_SIZE)
            if frame == "ray":  # (after un-mirroring: the rotation is the captured crop's)
                j = ray_to_camera(j, np.asarray(it["ray_rotation"], dtype=np.float64))
            uv_full = crop_to_full(uv, ds.ann["crop_affine"][row].astype(np.float64))
            rows.setdefault(str(it["camera"]), []).append(
                (int(it["frame"]), j, c, gt, np.asarray(it["visible"]), uv_full, ds.ann["K"][row]))
    cams = {}
    for cam, r in rows.items():
        r.sort(key=lambda t: t[0])
        cams[cam] = CameraPredictions(*(np.stack([t[k] for t in r]) for k in range(6)),
                                      K=np.asarray(r[0][6], dtype=np.float64))
    return cams


def markdown_table(reports: dict[str, dict], title: str) -> str:
    """Pairs x headsets, Mono-M / Dual-M / R error, like the paper's Table 2."""
    names = list(reports)
    pairs = sorted({p for r in reports.values() for p in r["pairs"]})
    head = "| pair | " + " | ".join(f"{n} Mono-M | {n} Dual-M | {n} R err (°) | {n} R err 2D+3D (°)"
                                   for n in names) + " |"
    lines = [f"### {title}", "", head, "|" + " --- |" * (1 + 4 * len(names))]
    for p in pairs + ["mean"]:
        cells = []
        for n in names:
            r = reports[n]["mean"] if p == "mean" else reports[n]["pairs"].get(p)
            cells += ["-"] * 4 if r is None else [f"{r['mono_m']:.1f}", f"{r['dual_m']:.1f}", f"{r['r_error_deg']:.1f}",
                                                  f"{r['r_estimate_error_deg']:.1f}"]
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from adapter.checkpoint import load_checkpoint, trained_frame

    p = argparse.ArgumentParser(prog="python -m adapter evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", nargs="+", required=True, help="headset dataset roots")
    p.add_argument("--split", default="test")
    p.add_argument("--out", type=Path, required=True, help="output path without extension (.json, .md)")
    p.add_argument("--title", default=None)
    p.add_argument("--device", default="cpu", help="where to predict: cpu, cuda, cuda:N (default: %(default)s)")
    p.add_argument("--frame", choices=LABEL_FRAMES, default=None,
                   help="the network's joints are in the camera frame, or in each crop's ray frame and "
                        "rotated to the camera with the crop's K and box (default: the frame the model "
                        "was trained in, camera if it does not say)")
    a = p.parse_args(argv)
    from adapter.runtime import resolve_device

    resolve_device(a.device)  # an unavailable device is refused before the model and data are read
    model, payload = load_checkpoint(a.checkpoint)
    frame = a.frame or trained_frame(payload)
    reports = {}
    for root in a.data:
        reports[Path(root).name] = evaluate_predictions(
            predict_split(model, root, a.split, device=a.device, frame=frame))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    record = {"checkpoint": str(a.checkpoint), "split": a.split, "trunk": model.cfg.trunk, "frame": frame,
              "reports": reports}
    a.out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    table = markdown_table(reports, a.title or f"{a.checkpoint.name} on {a.split}")
    a.out.with_suffix(".md").write_text(table)
    print(table)
    for name, r in reports.items():
        print(f"summary {name}: Mono-M {r['mean']['mono_m']:.1f} mm, Dual-M {r['mean']['dual_m']:.1f} mm, "
              f"R error {r['mean']['r_error_deg']:.1f}°, AUC {r['auc_20_50']:.3f}, "
              f"visible {r['visible_mm']:.1f} mm vs occluded {r['occluded_mm'] or float('nan'):.1f} mm")
    return 0
