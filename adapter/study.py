"""The paper's two training-free studies on the synthetic headsets: Fig. 6 (the initial R and
the fused error against the number of pairs N it is averaged over) and Fig. 7 (pseudo-label
error with and without rotation-guided refinement, per interval of the teacher's error).

    python -m adapter study --checkpoint models/pretrained/detnet_light.pt \
        --data data/h1 data/h2 --out docs/results/study_cross

Both use the pre-trained model's predictions on every camera pair's `adapt` split (the pairs
S2DHand adapts on; their labels are read here for scoring only) and, for Fig. 6, on its `test`
split. Predictions are cached under --cache. Writes <out>.json, <out>.md, <out>_fig6.png and
<out>_fig7.png.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from adapter import s2dhand
from adapter.evaluate import CameraPredictions, common_frames, predict_split, true_rotation
from handpose.crop import LABEL_FRAMES
from handpose.geometry import kabsch, rotation_angle, wrist_align
from handpose.metrics import dual_m, joint_errors

INTERVALS_MM = (0.0, 40.0, 55.0, 70.0, 85.0, 100.0, math.inf)
N_VALUES = (10, 30, 100, 300, 1000, 1200)
_FIELDS = ("frames", "pred", "conf", "gt", "visible", "uv", "K")  # CameraPredictions, as cached


def cached_predictions(checkpoint: str, root: str, split: str, cache: Path,
                       frame: str = "camera") -> dict[str, CameraPredictions]:
    """Every camera's predictions on one split, in the camera frame (`frame`: what the
    network's joints are taken to be in, as in `predict_split`), computed once per
    (checkpoint file's bytes, root, split, frame): the key hashes the checkpoint, so a
    retrained model never reads stale predictions cached under the same file name."""
    from adapter.checkpoint import file_sha256, load_checkpoint

    digest = file_sha256(checkpoint)[:12]
    tag = "" if frame == "camera" else f"_{frame}"  # (camera-frame caches keep their old names)
    path = cache / f"{Path(checkpoint).stem}-{digest}_{Path(root).name}_{split}{tag}.npz"
    if path.exists():
        z = np.load(path)
        cams = sorted({k.split("/")[0] for k in z.files})
        return {c: CameraPredictions(**{f: z[f"{c}/{f}"] for f in _FIELDS}) for c in cams}
    model, _ = load_checkpoint(checkpoint)
    preds = predict_split(model, root, split, frame=frame)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{f"{c}/{f}": getattr(p, f) for c, p in preds.items() for f in _FIELDS})
    return preds


def pseudo_label_errors(a: CameraPredictions, b: CameraPredictions, r: np.ndarray, alpha: float = 0.7,
                        beta: float = math.inf, iters: int = 20) -> dict[str, np.ndarray]:
    """Per-pair error (mm, mean over the 21 joints of both views) of the teacher's own
    predictions and of the pseudo-labels built from them with R: ABM only (without RGR),
    RGR only, and both (alpha * ABM + (1 - alpha) * RGR, the paper's y). Each label is scored
    against its own view's ground truth after the evaluation's wrist and bone alignment.
    Returns {"teacher", "abm", "rgr", "abm_rgr"}: each (F,)."""
    ia, ib = common_frames(a, b)
    j1, j2 = torch.from_numpy(a.pred[ia]), torch.from_numpy(b.pred[ib])
    c1, c2 = torch.from_numpy(a.conf[ia]), torch.from_numpy(b.conf[ib])
    g1, g2 = a.gt[ia], b.gt[ib]
    r_t = torch.from_numpy(np.asarray(r, dtype=np.float64))

    def err(y1: torch.Tensor, y2: torch.Tensor) -> np.ndarray:
        return (joint_errors(y1.numpy(), g1).mean(-1) + joint_errors(y2.numpy(), g2).mean(-1)) / 2.0

    abm = s2dhand.attention_merge(j1, j2, c1, c2, r_t, beta=beta)
    rgr = s2dhand.rotation_refine(j1, j2, r_t, iters=iters)
    both = s2dhand.pseudo_labels(j1, j2, c1, c2, r_t, alpha=alpha, beta=beta, iters=iters)  # what adapt uses
    return {"teacher": err(j1, j2), "abm": err(*abm), "rgr": err(*rgr), "abm_rgr": err(*both)}


def by_interval(teacher: np.ndarray, labels: dict[str, np.ndarray],
                edges: tuple[float, ...] = INTERVALS_MM) -> list[dict]:
    """Mean of each label error over the pairs whose teacher error falls in each interval."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (teacher >= lo) & (teacher < hi)
        rows.append({"interval_mm": [lo, hi], "pairs": int(m.sum()),
                     **{k: (float(v[m].mean()) if m.any() else None) for k, v in labels.items()}})
    return rows


def initialisation_curve(adapt_a: CameraPredictions, adapt_b: CameraPredictions, test_a: CameraPredictions,
                         test_b: CameraPredictions, r_true: np.ndarray,
                         ns: tuple[int, ...] = N_VALUES) -> list[dict]:
    """For each N: R0 from the first N adapt pairs, two ways, the paper's (chordal mean of
    per-pair Kabsch) and the robust one (confidence-weighted Kabsch per pair, geodesic-median
    mean); its error against the rig's R in degrees and Dual-M (mm) of the test pairs fused
    with it."""
    ia, ib = common_frames(adapt_a, adapt_b)
    ta, tb = common_frames(test_a, test_b)
    j1, j2 = torch.from_numpy(adapt_a.pred[ia]), torch.from_numpy(adapt_b.pred[ib])
    w = torch.from_numpy(adapt_a.conf[ia] * adapt_b.conf[ib])
    rows = []
    for n in ns:
        if n > len(ia):
            continue
        row = {"n": n}
        for name, kw in (("paper", {}), ("robust", {"weights": w[:n], "robust": True})):
            r0 = s2dhand.initial_rotation(j1[:n], j2[:n], **kw).numpy()
            row[f"{name}_r_error_deg"] = float(rotation_angle(r0, r_true))
            row[f"{name}_dual_m"] = dual_m(test_a.pred[ta], test_b.pred[tb], test_a.gt[ta], test_b.gt[tb], r0)
        rows.append(row)
    return rows


def orientation_error(c: CameraPredictions) -> np.ndarray:
    """Per-frame angle (degrees) of the rotation that best maps the wrist-aligned prediction
    onto the ground truth: how wrong the predicted 3D orientation of the hand is. (F,)"""
    return rotation_angle(kabsch(wrist_align(c.pred), wrist_align(c.gt)))


def mean_pose_error(c: CameraPredictions) -> float:
    """Mean per-joint error (mm) of an oracle constant predictor: the split's mean
    wrist-aligned ground-truth pose, the same for every frame (a floor a model must beat)."""
    g = wrist_align(c.gt)
    return float(joint_errors(np.broadcast_to(g.mean(0), g.shape), c.gt).mean())


def study(checkpoint: str, roots: list[str], cache: Path, frame: str = "camera") -> dict:
    """Fig. 6 and Fig. 7 data over every camera pair of every headset; `frame` as in
    `predict_split` (ray: the views related in their cameras, as `adapt --frame ray` does)."""
    from adapter.data.datasets import camera_pairs

    pairs, pooled, orientation, mean_pose = [], {}, {}, {}
    for root in roots:
        adapt_p = cached_predictions(checkpoint, root, "adapt", cache, frame)
        test_p = cached_predictions(checkpoint, root, "test", cache, frame)
        orientation[Path(root).name] = {cam: float(np.median(orientation_error(c))) for cam, c in adapt_p.items()}
        mean_pose[Path(root).name] = {cam: {"model": float(joint_errors(c.pred, c.gt).mean()),
                                            "mean_pose": float(mean_pose_error(c))} for cam, c in adapt_p.items()}
        for c1, c2 in camera_pairs(root):
            a, b = adapt_p[c1], adapt_p[c2]
            r_true = true_rotation(a, b)
            ia, ib = common_frames(a, b)
            r0 = s2dhand.initial_rotation(torch.from_numpy(a.pred[ia]), torch.from_numpy(b.pred[ib])).numpy()
            entry = {"headset": Path(root).name, "pair": f"{c1}-{c2}",
                     "r_true_angle_deg": float(rotation_angle(r_true)),
                     "r0_error_deg": float(rotation_angle(r0, r_true)),
                     "init_curve": initialisation_curve(a, b, test_p[c1], test_p[c2], r_true)}
            for r_name, r in (("r0", r0), ("true_r", r_true)):
                errs = pseudo_label_errors(a, b, r)
                entry[f"labels_{r_name}"] = {k: float(v.mean()) for k, v in errs.items()}
                for k, v in errs.items():
                    pooled.setdefault(r_name, {}).setdefault(k, []).append(v)
            pairs.append(entry)
    fig7 = {}
    for r_name, errs in pooled.items():
        cat = {k: np.concatenate(v) for k, v in errs.items()}
        fig7[r_name] = {"mean": {k: float(v.mean()) for k, v in cat.items()},
                        "intervals": by_interval(cat["teacher"], cat)}
    ns = [r["n"] for r in pairs[0]["init_curve"]]
    fig6 = [{"n": n, **{k: float(np.mean([next(r[k] for r in p["init_curve"] if r["n"] == n) for p in pairs]))
                        for k in ("paper_r_error_deg", "robust_r_error_deg", "paper_dual_m", "robust_dual_m")}}
            for n in ns]
    return {"checkpoint": checkpoint, "data": roots, "frame": frame, "pairs": pairs, "fig6": fig6, "fig7": fig7,
            "median_orientation_error_deg": orientation, "model_vs_mean_pose_mm": mean_pose}


def markdown(result: dict) -> str:
    lines = [f"Checkpoint `{result['checkpoint']}`, data {', '.join(result['data'])}; "
             f"{len(result['pairs'])} camera pairs, their `adapt` splits; the network's joints read in the "
             f"{result.get('frame', 'camera')} frame.", "",
             "Median per-frame orientation error of the predictions (°, Kabsch angle prediction -> truth): " +
             "; ".join(f"{h} " + ", ".join(f"{c} {v:.0f}" for c, v in cams.items())
                       for h, cams in result["median_orientation_error_deg"].items()), "",
             "Per-camera error of the model vs an oracle constant mean pose (mm): " +
             "; ".join(f"{h} " + ", ".join(f"{c} {v['model']:.1f} vs {v['mean_pose']:.1f}" for c, v in cams.items())
                       for h, cams in result["model_vs_mean_pose_mm"].items()), "",
             "Fig. 6: initial R against N (mean over pairs)", "",
             "| N | R error paper (°) | R error robust (°) | Dual-M paper R (mm) | Dual-M robust R (mm) |",
             "| --- | --- | --- | --- | --- |"]
    for r in result["fig6"]:
        lines.append(f"| {r['n']} | {r['paper_r_error_deg']:.1f} | {r['robust_r_error_deg']:.1f} | "
                     f"{r['paper_dual_m']:.1f} | {r['robust_dual_m']:.1f} |")
    for r_name, title in (("r0", "with the initial R (what adaptation uses)"), ("true_r", "with the rig's true R")):
        f = result["fig7"][r_name]
        lines += ["", f"Fig. 7: pseudo-label error per teacher-error interval, {title} (mm)", "",
                  "| teacher error | pairs | teacher | ABM (without RGR) | RGR only | ABM + RGR |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for row in f["intervals"] + [{"interval_mm": ["all", ""], "pairs": sum(x["pairs"] for x in f["intervals"]),
                                      **f["mean"]}]:
            lo, hi = row["interval_mm"]
            label = f"{lo:g}-{hi:g}" if lo != "all" else "all"
            cells = " | ".join("-" if row[k] is None else f"{row[k]:.1f}" for k in ("teacher", "abm", "rgr", "abm_rgr"))
            lines.append(f"| {label} | {row['pairs']} | {cells} |")
    lines += ["", "Per pair (mean over the adapt split, mm; R errors in degrees)", "",
              "| headset | pair | R angle | R0 error | teacher | ABM | ABM + RGR | ABM (true R) | ABM + RGR (true R) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for p in result["pairs"]:
        a, t = p["labels_r0"], p["labels_true_r"]
        lines.append(f"| {p['headset']} | {p['pair']} | {p['r_true_angle_deg']:.1f} | {p['r0_error_deg']:.1f} | "
                     f"{a['teacher']:.1f} | {a['abm']:.1f} | {a['abm_rgr']:.1f} | {t['abm']:.1f} | "
                     f"{t['abm_rgr']:.1f} |")
    return "\n".join(lines) + "\n"


def plot(result: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.5))
    ns = [r["n"] for r in result["fig6"]]
    for name, style in (("paper", "o-"), ("robust", "s--")):
        ax1.plot(ns, [r[f"{name}_r_error_deg"] for r in result["fig6"]], style, label=name)
        ax2.plot(ns, [r[f"{name}_dual_m"] for r in result["fig6"]], style, label=name)
    for ax, ylabel in ((ax1, "initial R error (°)"), (ax2, "Dual-M with R0 (mm)")):
        ax.set_xscale("log")
        ax.set_xlabel("pairs N")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("Fig. 6: initialisation against N (mean over camera pairs)")
    fig.tight_layout()
    p6 = out.parent / f"{out.name}_fig6.png"
    fig.savefig(p6, dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, (r_name, title) in zip(axes, (("r0", "initial R"), ("true_r", "true R"))):
        rows = [r for r in result["fig7"][r_name]["intervals"] if r["pairs"]]
        x = np.arange(len(rows))
        for k, (key, label) in enumerate((("teacher", "teacher"), ("abm", "without RGR (ABM)"),
                                          ("abm_rgr", "with RGR (ABM + RGR)"))):
            ax.bar(x + (k - 1) * 0.27, [r[key] for r in rows], 0.27, label=label)
        ax.set_xticks(x, [f"{r['interval_mm'][0]:g}-{r['interval_mm'][1]:g}\n({r['pairs']})" for r in rows],
                      fontsize=8)
        ax.set_xlabel("teacher error interval, mm (pairs)")
        ax.set_title(f"pseudo-labels with the {title}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("error (mm)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 7: pseudo-label error with and without RGR")
    fig.tight_layout()
    p7 = out.parent / f"{out.name}_fig7.png"
    fig.savefig(p7, dpi=120)
    plt.close(fig)
    return [p6, p7]


def main(argv: list[str] | None = None) -> int:
    from adapter.checkpoint import load_checkpoint, trained_frame

    p = argparse.ArgumentParser(prog="python -m adapter study", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", nargs="+", required=True, help="headset dataset roots")
    p.add_argument("--out", type=Path, required=True, help="output prefix, e.g. docs/results/study_cross")
    p.add_argument("--cache", type=Path, default=Path("runs/study"), help="prediction cache (not committed)")
    p.add_argument("--frame", choices=LABEL_FRAMES, default=None,
                   help="the network's joints are in the camera frame or in each crop's ray frame "
                        "(default: the frame the model was trained in)")
    a = p.parse_args(argv)
    frame = a.frame or trained_frame(load_checkpoint(a.checkpoint)[1])
    result = study(a.checkpoint, a.data, a.cache, frame)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    a.out.with_suffix(".md").write_text(markdown(result))
    figs = plot(result, a.out)
    print(markdown(result))
    f = result["fig7"]["r0"]["mean"]
    print(f"summary: {len(result['pairs'])} pairs; with R0 teacher {f['teacher']:.1f} mm, ABM {f['abm']:.1f}, "
          f"ABM + RGR {f['abm_rgr']:.1f}; wrote {a.out.with_suffix('.md')}, " + ", ".join(map(str, figs)))
    return 0
