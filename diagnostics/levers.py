"""Diagnostic, not a product path: why DetNet's 3D lags, lever by lever. Each lever is one short
fine-tuning of the same start (the shipped source model) on the same source crops, same seed,
batch order and augmentation draws, with one thing changed; at a few points of its learning
curve it is scored on fixed subsets of the source and headset test splits.

    .venv/bin/python -m diagnostics.levers                  # every lever, resumable
    .venv/bin/python -m diagnostics.levers --levers baseline probe
    .venv/bin/python -m diagnostics.levers --report         # the tables and the plot only

Levers: `baseline` (the shipped recipe), `location_x3` (location-loss weight 30, not 10),
`heatmap_x3` (heatmap-loss weight 300, not 100),
`grayscale` (every source crop to luminance: --aug-grayscale-p 1, not 0.4), `probe`
(adapter.probe's pooled-features joint regression trained on the same trunk, weight 10; its
joints are scored beside the maps'), `occlusion` (the same first source crops rendered with
--object-prob 1, not 0.15: the same hands, poses and cameras, more occluders; when missing
the runner says how to render them). Scores at each point, per test subset: Mono (mean
per-joint error, mm, root-relative, scale-aligned as handpose.metrics does) with the location
maps read at the heatmap's argmax (DetNet's read-out), averaged weighted by the heatmap
(adapter.detnet.read_weighted) and at the true joint's cell, each split into orientation
(median angle of the best rotation about the wrist, degrees) and articulation (mean error
left after it, mm; handpose.metrics.orientation_split); for the visible joints the share
whose heatmap peak is within one cell of the truth and the median peak distance (cells,
Chebyshev); and the loss's heatmap term beside an all-zero heatmap's (how far the heatmaps
are from the trivial solution).

Two stages (`--stage train | score`, both by default): training needs only the source crops
and keeps a copy of each lever's resumable state at every scoring point
(runs/levers/<lever>/step_NNNNN.pt; a cut-off run continues from runs/levers/<lever>/last.pt);
scoring fills docs/results/levers.json one point at a time (saved after each), then writes
docs/results/levers_tables.md and docs/results/levers.png (`--report`: only those two).
A thin caller of adapter.pretrain.pretrain: each lever is a PretrainConfig change; nothing
is replaced.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from adapter.augment import AugmentConfig
from adapter.checkpoint import load_checkpoint
from adapter.detnet import read_at_cells, read_weighted
from adapter.loss import gaussian_heatmaps
from adapter.pretrain import CropSet, PretrainConfig, load_crops, pretrain
from adapter.probe import PooledProbe, trunk_features
from handpose.crop import crop_to_heatmap
from handpose.geometry import wrist_align
from handpose.metrics import joint_errors, orientation_split

OUT = Path("docs/results/levers")
OCCLUSION_DATA = "runs/levers/source_occ100"


@dataclass(frozen=True)
class Lever:
    """One change to the baseline fine-tuning: PretrainConfig fields, or the occluded crops."""

    what: str
    changes: dict = field(default_factory=dict)
    occluded: bool = False


LEVERS = {
    "baseline": Lever("the shipped recipe, fine-tuned further"),
    "location_x3": Lever("location-loss weight 30 (x3)", {"loss_location": 30.0}),
    "grayscale": Lever("every source crop to luminance (--aug-grayscale-p 1; baseline 0.4)",
                       {"augmentation": AugmentConfig(grayscale_p=1.0)}),
    "heatmap_x3": Lever("heatmap-loss weight 300 (x3)", {"loss_heatmap": 300.0}),
    "probe": Lever("+ pooled-features joint regression probe on the trunk (adapter.probe), weight 10",
                   {"probe_weight": 10.0}),
    "occlusion": Lever("the same crops rendered with --object-prob 1 (baseline 0.15)", occluded=True),
}


@dataclass(frozen=True)
class EvalSet:
    """Fixed test crops: crops (CropSet) and visible (N, 21) bool."""

    crops: CropSet
    visible: np.ndarray


def eval_set(roots: list[str], split: str, n: int) -> EvalSet:
    """`n` crops spread evenly over the split (every k-th), shared out over the roots."""
    from adapter.data.datasets import SingleViewDataset

    images, uv, joints, visible = [], [], [], []
    for i, root in enumerate(roots):
        ds = SingleViewDataset(root, split, mirror_left=True)
        k = n // len(roots) + (i < n % len(roots))
        for idx in np.linspace(0, len(ds) - 1, k).round().astype(int):
            item = ds[int(idx)]
            images.append(np.round((np.asarray(item["image"]) + 0.5) * 255.0).astype(np.uint8))
            uv.append(np.asarray(item["uv"], np.float32))
            joints.append(np.asarray(item["joints"], np.float32))
            visible.append(np.asarray(item["visible"], bool))
    crops = CropSet(*(torch.from_numpy(np.stack(a)) for a in (images, uv, joints)))
    return EvalSet(crops, np.stack(visible))


def reading_scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Mono, orientation and articulation of one reading. pred (N, 21, 3) any scale, gt mm."""
    orientation, articulation = orientation_split(pred, gt)
    return {"mono_mm": float(joint_errors(pred, gt).mean()),
            "orientation_deg": float(np.median(orientation)),
            "articulation_mm": float(articulation.mean())}


@torch.no_grad()
def score(model: torch.nn.Module, probe: PooledProbe | None, es: EvalSet, batch: int = 64) -> dict:
    """Every score of one model on one EvalSet (see the module docstring)."""
    model.eval()
    argmax, true_cell, weighted, probed, peaks, fit = [], [], [], [], [], []
    cells = torch.from_numpy(np.round(crop_to_heatmap(es.crops.uv.numpy())).astype(np.int64))
    for start in range(0, len(es.crops), batch):
        index = torch.arange(start, min(start + batch, len(es.crops)))
        x = es.crops.batch(index)[0]
        with trunk_features(model) as features:
            out = model(x)
        argmax.append(out.joints)
        true_cell.append(read_at_cells(out.location, cells[index]))
        weighted.append(read_weighted(out.heatmaps, out.location))
        peaks.append(out.peaks)
        target = gaussian_heatmaps(es.crops.uv[index])
        fit.append(torch.stack([((out.heatmaps - target) ** 2).mean((0, 2, 3)).sum() * len(index),
                                (target ** 2).mean((0, 2, 3)).sum() * len(index)]))
        if probe is not None:
            probed.append(probe.eval()(features[0]))
    gt = es.crops.joints.double().numpy()
    distance = (torch.cat(peaks) - cells).abs().amax(-1).numpy()  # cells, Chebyshev
    result = {"argmax": reading_scores(torch.cat(argmax).double().numpy(), gt),
              "true_cell": reading_scores(torch.cat(true_cell).double().numpy(), gt),
              "heatmap_weighted": reading_scores(torch.cat(weighted).double().numpy(), gt),
              "peak_within_1_cell_visible": float((distance <= 1)[es.visible].mean()),
              "peak_distance_cells_median_visible": float(np.median(distance[es.visible])),
              # the loss's heatmap term (without its weight) against that of an all-zero heatmap
              "heatmap_term": float(0.5 * torch.stack(fit).sum(0)[0] / len(es.crops)),
              "heatmap_term_all_zero": float(0.5 * torch.stack(fit).sum(0)[1] / len(es.crops))}
    if probe is not None:
        result["probe"] = reading_scores(torch.cat(probed).double().numpy(), gt)
    return result


def mean_pose_mm(es: EvalSet) -> float:
    """The floor a model must beat: the subset's own mean wrist-aligned pose for every crop."""
    g = wrist_align(es.crops.joints.double().numpy())
    return float(joint_errors(np.broadcast_to(g.mean(0), g.shape), g).mean())


def load() -> float:
    return os.getloadavg()[0]


def position(state: Path, per_epoch: int) -> int:
    """Steps a lever's resumable state has done (0 without one)."""
    if not state.exists():
        return 0
    payload = torch.load(state, map_location="cpu", weights_only=True)
    return payload["epoch"] * per_epoch + payload["step"]


def lever_config(a: argparse.Namespace, name: str, lever: Lever) -> PretrainConfig:
    """The lever's PretrainConfig: one epoch over the first steps x batch crops, fp32 (this CPU
    emulates bf16), then the lever's changes."""
    data = a.occlusion_data if lever.occluded else a.source
    return replace(PretrainConfig(data=(data,), out=str(a.work / name), epochs=1, batch_size=a.batch_size, lr=a.lr,
                                  warmup_steps=a.warmup, precision="fp32", seed=a.seed, threads=a.threads, init=a.init,
                                  limit=a.steps * a.batch_size),
                   **lever.changes)


def snapshot(work: Path, step: int) -> Path:
    return work / f"step_{step:05d}.pt"


def train_lever(a: argparse.Namespace, name: str) -> bool:
    """Train one lever to a.steps, keeping a copy of its state at every scoring point
    (<work>/<lever>/step_NNNNN.pt); resumes from what is there. False: its data is missing."""
    lever = LEVERS[name]
    cfg = lever_config(a, name, lever)
    if lever.occluded and not (Path(cfg.data[0]) / "train" / "annotations.npz").exists():
        print(f"skip {name}: {cfg.data[0]} missing; render the first {cfg.limit} train crops of {a.source} "
              f"again with --object-prob 1 (python -m adapter.data synth with its --seed and --test-frac, a "
              f"--count that gives >= {cfg.limit} train crops, --out {cfg.data[0]})")
        return False
    work, crops = Path(cfg.out), None
    points = list(range(a.every, a.steps + 1, a.every))
    while True:
        done = position(work / "last.pt", a.steps)
        if done in points and not snapshot(work, done).exists():
            shutil.copyfile(work / "last.pt", snapshot(work, done))
        if done >= a.steps:
            return True
        crops = crops or load_crops(cfg.data, cfg.split, cfg.limit)
        nxt = min(p for p in points if p > done)
        pretrain(replace(cfg, stop_after=0 if nxt == a.steps else nxt - done), resume=True, crops=crops)
        if position(work / "last.pt", a.steps) != nxt:  # stopped by a signal: end here, resumable
            raise SystemExit(130)


def complete(point: dict) -> bool:
    """Whether a recorded point has every reading `score` gives now (older records lack some)."""
    return all("heatmap_term" in v for v in point.values() if isinstance(v, dict))


def score_lever(a: argparse.Namespace, name: str, sets: dict[str, EvalSet], record: dict, save) -> None:
    """Score every snapshot of one lever the record does not hold yet; saves after each."""
    lever = LEVERS[name]
    cfg = lever_config(a, name, lever)
    entry = record["levers"].setdefault(name, {"what": lever.what, "config": json.loads(json.dumps(asdict(cfg))),
                                                "points": []})
    scored = {p["step"] for p in entry["points"] if complete(p)}
    for step in range(a.every, a.steps + 1, a.every):
        if step in scored or not snapshot(Path(cfg.out), step).exists():
            continue
        model, payload = load_checkpoint(snapshot(Path(cfg.out), step))
        probe = None
        if "probe" in payload:
            probe = PooledProbe.for_model(model)
            probe.load_state_dict(payload["probe"])
        t0 = time.perf_counter()
        point = {"step": step, "samples": step * a.batch_size, "load": load(),
                 **{k: score(model, probe, es) for k, es in sets.items()},
                 "score_s": time.perf_counter() - t0, "train_s": float(payload["elapsed_s"])}
        entry["points"] = sorted([p for p in entry["points"] if p["step"] != step] + [point],
                                 key=lambda p: p["step"])
        save()
        print(f"{name} step {step}: " + ", ".join(f"{k} Mono {point[k]['argmax']['mono_mm']:.1f} (true cell "
                                                  f"{point[k]['true_cell']['mono_mm']:.1f}) mm" for k in sets),
              flush=True)


def report(record: dict, out: Path) -> str:
    """The tables (markdown) and the learning-curve plot of a record."""
    sets = list(record["mean_pose_mm"])
    lines = [f"Start ({record['init']}, step 0) and each lever at each point; per test subset: Mono with the "
             "location maps read at the argmax / heatmap-weighted / at the true cell (mm), orientation (median °) "
             "and articulation (mm) of the argmax and true-cell readings, visible joints' peaks within one cell "
             "(median distance in cells). Mean-pose floor: " +
             ", ".join(f"{s} {v:.1f} mm" for s, v in record["mean_pose_mm"].items()) + ".", ""]
    head = "| lever | samples | " + " | ".join(
        f"{s} Mono argmax / weighted / true cell | {s} orient. ° argmax / true | {s} artic. mm argmax / true | "
        f"{s} peak ≤1 (median)"
        for s in sets) + " |"
    lines += [head, "|" + " --- |" * (2 + 4 * len(sets))]

    def row(name: str, p: dict) -> str:
        cells = []
        for s in sets:
            r = p[s]
            w = r.get("heatmap_weighted", {}).get("mono_mm", float("nan"))
            cells += [f"{r['argmax']['mono_mm']:.1f} / {w:.1f} / {r['true_cell']['mono_mm']:.1f}",
                      f"{r['argmax']['orientation_deg']:.1f} / {r['true_cell']['orientation_deg']:.1f}",
                      f"{r['argmax']['articulation_mm']:.1f} / {r['true_cell']['articulation_mm']:.1f}",
                      f"{100 * r['peak_within_1_cell_visible']:.0f} % "
                      f"({r.get('peak_distance_cells_median_visible', float('nan')):.0f})"]
        return f"| {name} | {p['samples']} | " + " | ".join(cells) + " |"

    lines.append(row("start", record["start"]))
    for name, entry in record["levers"].items():
        lines += [row(name, p) for p in entry["points"]]
    probes = [(p, entry) for name, entry in record["levers"].items() for p in entry["points"] if "probe" in p[sets[0]]]
    if probes:
        lines += ["", "The probe's own joints (pooled-features regression) beside the location maps of the same "
                  "run:", "",
                  "| samples | " + " | ".join(f"{s} probe Mono / orient. ° / artic. mm" for s in sets) + " |",
                  "|" + " --- |" * (1 + len(sets))]
        for p, _ in probes:
            lines.append(f"| {p['samples']} | " + " | ".join(
                f"{p[s]['probe']['mono_mm']:.1f} / {p[s]['probe']['orientation_deg']:.1f} / "
                f"{p[s]['probe']['articulation_mm']:.1f}" for s in sets) + " |")
    table = "\n".join(lines) + "\n"
    out.with_name(out.name + "_tables.md").write_text(table)
    _plot(record, sets, out.with_suffix(".png"))
    return table


def _plot(record: dict, sets: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("argmax", "mono_mm", "Mono, argmax (mm)"), ("true_cell", "mono_mm", "Mono, true cell (mm)"),
               ("argmax", "orientation_deg", "orientation, argmax (°)"),
               ("argmax", "articulation_mm", "articulation, argmax (mm)")]
    fig, axes = plt.subplots(len(sets), len(metrics), figsize=(4 * len(metrics), 3.2 * len(sets)), squeeze=False)
    for i, s in enumerate(sets):
        for k, (reading, key, title) in enumerate(metrics):
            ax = axes[i, k]
            for c, (name, entry) in enumerate(record["levers"].items()):
                pts = [record["start"]] + entry["points"]
                ax.plot([p["samples"] for p in pts], [p[s][reading][key] for p in pts], "o-", label=name, ms=3,
                        color=f"C{c}")
                if name == "probe" and reading == "argmax":
                    ax.plot([p["samples"] for p in entry["points"]], [p[s]["probe"][key] for p in entry["points"]],
                            "x--", label="probe's own joints", ms=4, color=f"C{c}")
            start = record["start"][s][reading][key]
            shown = [v for line in ax.get_lines() for v in line.get_ydata() if v <= 1.5 * start]
            ax.set_ylim(0.95 * min(shown), 1.05 * max(shown))  # a collapsed lever runs off the top
            ax.set_title(f"{s}: {title}", fontsize=9)
            ax.set_xlabel("samples seen", fontsize=8)
            ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levers", nargs="+", default=list(LEVERS), choices=list(LEVERS))
    p.add_argument("--init", default="models/pretrained/detnet_light.pt", help="the common start")
    p.add_argument("--source", default="data/source", help="labelled source crops (train split)")
    p.add_argument("--occlusion-data", default=OCCLUSION_DATA,
                   help="the occlusion lever's crops: --source's generator settings and seed, --object-prob 1")
    p.add_argument("--headsets", nargs="+", default=["data/h1", "data/h2"])
    p.add_argument("--steps", type=int, default=36, help="steps of each lever")
    p.add_argument("--every", type=int, default=12, help="score every N steps")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4, help="Adam lr after the warm-up (cosine to 5 %%)")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--eval-crops", type=int, default=128, help="crops in each test subset")
    p.add_argument("--out", type=Path, default=OUT, help="path without extension (.json, _tables.md, .png)")
    p.add_argument("--work", type=Path, default=Path("runs/levers"), help="the levers' training folders")
    p.add_argument("--stage", choices=("all", "train", "score"), default="all")
    p.add_argument("--report", action="store_true", help="only write the tables and the plot")
    return p


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    torch.set_num_threads(a.threads)
    path = a.out.with_suffix(".json")
    record = json.loads(path.read_text()) if path.exists() else {}
    if a.report:
        print(report(record, a.out))
        return 0
    settings = {k: getattr(a, k) for k in ("init", "source", "headsets", "steps", "every", "batch_size", "lr",
                                           "warmup", "seed", "eval_crops")}
    if record and record.get("settings") != settings:
        print(f"error: {path} holds another run's settings {record.get('settings')}; move it or pass --out",
              file=sys.stderr)
        return 1
    for name in a.levers if a.stage != "score" else ():  # training first: it needs only the source crops
        train_lever(a, name)
    if a.stage == "train":
        return 0
    sets = {"source": eval_set([a.source], "test", a.eval_crops),
            "headset": eval_set(a.headsets, "test", a.eval_crops)}
    if not record:
        model, _ = load_checkpoint(a.init)
        record = {"settings": settings, "init": a.init, "command": " ".join(sys.argv),
                  "machine": subprocess.run(["uname", "-srm"], capture_output=True, text=True).stdout.strip(),
                  "mean_pose_mm": {k: mean_pose_mm(es) for k, es in sets.items()},
                  "start": {"step": 0, "samples": 0, "load": load(), **{k: score(model, None, es)
                                                                       for k, es in sets.items()}},
                  "levers": {}}

    def save() -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=1) + "\n")

    if not complete(record["start"]):
        model, _ = load_checkpoint(a.init)
        record["start"] = {"step": 0, "samples": 0, "load": load(), **{k: score(model, None, es)
                                                                      for k, es in sets.items()}}
    save()
    for name in a.levers:
        score_lever(a, name, sets, record, save)
    print(report(record, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
