"""Diagnostic, not a product path: how DetNet's joints are read from its maps, and how the two
views are fused, measured on every data set there is, with no training.

    .venv/bin/python -m diagnostics.readout            # writes docs/results/readout.{json,md}
    .venv/bin/python -m diagnostics.readout \
        --models "previous default=runs/real/distill_fused_rehearsal/detnet_light.pt" \
        "shipped real=models/pretrained/detnet_light_real.pt" "synthetic cross=models/pretrained/detnet_light.pt" \
        "synthetic in-domain=models/pretrained/detnet_light_indomain.pt"

Read-outs (adapter.detnet): `argmax` (DetNet's, the paper's: the location maps at the heatmap
argmax), `local1` / `local2` / `local3` (heatmap-weighted over a 3x3 / 5x5 / 7x7 window around
the argmax, read_local), `weighted` (heatmap-weighted over the whole map, read_weighted).
Fusions of the two views (handpose.geometry.fuse with per-joint weights from the two heatmap
maxima c1, c2): `average` (beta = 1, the paper's Dual-M), `linear` (c1 / (c1 + c2)),
`softmax` (beta = e), `pick` (beta = inf, the more confident view per joint: the bundle's).

Data: the real capture (adapter.data.real_pairs, 4 cameras, 6 pairs; reference: MediaPipe's
2D triangulated, so it flatters MediaPipe and the model distilled from it; the held-out frames
60-99 are those the shipped model never saw), the real STB pair (independent labels; R =
identity, the pair is rectified), and the synthetic headset test splits h1, h2 (per-view
Mono only, 400 crops each; their pairs with the true R for fusion). Dual-M with the paper's
3D-only initial R (estimated from the same read-out's predictions) and with the calibrated /
true R. Every figure is millimetres, wrist-aligned, bone-scaled (handpose.metrics).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from adapter.checkpoint import load_checkpoint
from adapter.detnet import read_joints, read_local, read_weighted
from adapter.paths import REPO_ROOT as ROOT
from adapter.real_eval.capture import PAIRS
from handpose.crop import normalise_image
from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
from handpose.metrics import dual_m, joint_errors, mono_m
from handpose.pose import to_millimetres, unmirror_joints

READOUTS = ("argmax", "local1", "local2", "local3", "weighted")
FUSIONS = ("average", "linear", "softmax", "pick")
MODELS = {"shipped real (distilled)": "models/pretrained/detnet_light_real.pt",
          "synthetic cross": "models/pretrained/detnet_light.pt",
          "synthetic in-domain": "models/pretrained/detnet_light_indomain.pt"}
HELD_OUT = (60, 100)
OUT_JSON = ROOT / "docs" / "results" / "readout.json"
OUT_MD = ROOT / "docs" / "results" / "readout.md"


@torch.no_grad()
def read_all(model, crops: np.ndarray, left: bool, bone_mm: float) -> dict[str, dict]:
    """crops (N, 128, 128[, 3]) uint8 -> {readout: {joints (N, 21, 3) mm wrist-aligned, conf (N, 21)}}."""
    model.eval()
    out = {r: {"joints": [], "conf": []} for r in READOUTS}
    for i in range(0, len(crops), 64):
        x = normalise_image(crops[i:i + 64])
        if left:
            x = x[..., ::-1].copy()
        o = model(torch.from_numpy(np.ascontiguousarray(x)))
        h, loc = o.heatmaps.float(), o.location.float()
        joints = {"argmax": read_joints(h, loc)[0], "weighted": read_weighted(h, loc),
                  **{f"local{k}": read_local(h, loc, k) for k in (1, 2, 3)}}
        for r, j in joints.items():
            mm = wrist_align(to_millimetres(unmirror_joints(j.double().numpy(), left), bone_mm))
            out[r]["joints"].append(mm)
            out[r]["conf"].append(o.confidence.double().numpy())
    return {r: {k: np.concatenate(v) for k, v in d.items()} for r, d in out.items()}


def fusion_conf(c1: np.ndarray, c2: np.ndarray, rule: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per-joint weights (a, b) of one fusion rule, as handpose.metrics.dual_m takes them
    (w1 = a / (a + b))."""
    if rule == "average":
        return None, None
    if rule == "linear":
        return c1, c2
    if rule == "softmax":
        m = np.maximum(c1, c2)
        return np.exp(c1 - m), np.exp(c2 - m)
    if rule == "pick":
        return (c1 >= c2).astype(float) + 0.5 * (c1 == c2), (c2 >= c1).astype(float) + 0.5 * (c1 == c2)
    raise ValueError(rule)


def pair_scores(v1: dict, v2: dict, g1, g2, r_true) -> dict:
    out = {}
    for rd in READOUTS:
        j1, j2 = v1[rd]["joints"], v2[rd]["joints"]
        c1, c2 = v1[rd]["conf"], v2[rd]["conf"]
        r_paper = mean_rotation(kabsch(j1, j2))
        row = {"mono": mono_m(j1, j2, g1, g2),
               "r_paper_error_deg": float(rotation_angle(r_paper, r_true))}
        for fu in FUSIONS:
            w1, w2 = fusion_conf(c1, c2, fu)
            row[f"dual_{fu}_paper_r"] = dual_m(j1, j2, g1, g2, r_paper, w1, w2)
            row[f"dual_{fu}_true_r"] = dual_m(j1, j2, g1, g2, r_true, w1, w2)
        out[rd] = row
    return out


def mean_rows(rows: list[dict]) -> dict:
    return {rd: {k: float(np.mean([r[rd][k] for r in rows])) for k in rows[0][rd]} for rd in rows[0]}


def real_capture(models: dict) -> dict:
    """Every read-out and fusion of each model on the capture's crops (adapter.real_eval's
    capture set), mean of the 6 pairs, on all frames and on the held-out ones."""
    from adapter.real_eval.capture import load_capture_set

    _, _, s = load_capture_set()
    frames = s.frames
    crops = {c: images for c, (images, _) in s.crops.items()}
    result = {}
    for name, (model, bone) in models.items():
        preds = {c: read_all(model, crops[c], False, bone) for c in crops}
        per = {"all": [], "held_out": []}
        for a, b in PAIRS:
            common = np.intersect1d(frames[a], frames[b])
            for part, fr in (("all", common), ("held_out", common[(common >= HELD_OUT[0]) & (common < HELD_OUT[1])])):
                ia, ib = np.searchsorted(frames[a], fr), np.searchsorted(frames[b], fr)
                v1 = {rd: {k: v[ia] for k, v in d.items()} for rd, d in preds[a].items()}
                v2 = {rd: {k: v[ib] for k, v in d.items()} for rd, d in preds[b].items()}
                per[part].append(pair_scores(v1, v2, s.reference_at(a, fr), s.reference_at(b, fr),
                                              s.pair_rotations[(a, b)]))
        result[name] = {part: mean_rows(rows) for part, rows in per.items()}
        print(f"real capture: {name} done", flush=True)
    return result


def stb(models: dict) -> dict:
    from adapter.demo import stb_crops
    from adapter.paths import STB_DIR

    crops, truth = stb_crops(STB_DIR)
    out = {}
    for name, (model, bone) in models.items():
        p = read_all(model, crops, True, bone)
        v1 = {rd: {k: v[:1] for k, v in d.items()} for rd, d in p.items()}
        v2 = {rd: {k: v[1:] for k, v in d.items()} for rd, d in p.items()}
        out[name] = pair_scores(v1, v2, truth[None], truth[None], np.eye(3))
    return out


def synthetic(models: dict, limit: int) -> dict:
    from adapter.data.datasets import SingleViewDataset

    out = {name: {} for name in models}
    for h in ("h1", "h2"):
        root = ROOT / "data" / h
        if not (root / "test").exists():
            continue
        ds = SingleViewDataset(root, "test", mirror_left=True)
        n = min(limit, len(ds))
        items = [ds[i] for i in range(n)]
        crops = np.stack([np.round((np.asarray(it["image"]).transpose(1, 2, 0) + 0.5) * 255).astype(np.uint8)
                          for it in items])
        gt = np.stack([np.asarray(it["joints"], dtype=np.float64) for it in items])
        for name, (model, bone) in models.items():
            p = read_all(model, crops, False, bone)
            out[name][h] = {rd: float(joint_errors(p[rd]["joints"], gt).mean()) for rd in READOUTS}
    return out


def markdown(report: dict) -> str:
    lines = ["# Read-out and fusion, measured without training", "",
             "Written by `python -m diagnostics.readout` (its docstring says what each column is). "
             f"CPU {report['machine']['cpu']}, {report['machine']['cores']} cores, "
             f"load {report['machine']['load_1min']} at the start, "
             f"{report['seconds']:.0f} s.", ""]

    def table(title: str, block: dict, r_key: str) -> None:
        lines.extend([f"## {title}", "",
                      "| model | read-out | Mono-M | " + " | ".join(f"Dual-M {f}" for f in FUSIONS)
                      + " | R err paper |",
                      "| --- | --- | --- | " + " | ".join("---" for _ in FUSIONS) + " | --- |"])
        for name, rows in block.items():
            for rd in READOUTS:
                r = rows[rd]
                lines.append(f"| {name} | {rd} | {r['mono']:.1f} | "
                             + " | ".join(f"{r[f'dual_{f}_{r_key}']:.1f}" for f in FUSIONS)
                             + f" | {r['r_paper_error_deg']:.1f}° |")
        lines.append("")

    real = report["real"]
    for part, label in (("held_out", "held-out frames 60-99"), ("all", "all frames")):
        for r_key, r_label in (("paper_r", "paper's 3D-only R"), ("true_r", "calibrated R")):
            table(f"Real capture, {label}, {r_label} (mean of 6 pairs; reference flatters MediaPipe and the "
                  "distilled model)", {n: v[part] for n, v in real.items()}, r_key)
    table("STB pair (independent labels, R = identity)", report["stb"], "true_r")
    if any(report["synthetic"].values()):
        lines.extend(["## Synthetic headset test splits, per-view Mono (mm)", "",
                      "| model | split | " + " | ".join(READOUTS) + " |",
                      "| --- | --- | " + " | ".join("---" for _ in READOUTS) + " |"])
        for name, splits in report["synthetic"].items():
            for h, row in splits.items():
                lines.append(f"| {name} | {h} | " + " | ".join(f"{row[r]:.1f}" for r in READOUTS) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--synthetic-limit", type=int, default=400)
    p.add_argument("--models", nargs="+", metavar="NAME=PATH", default=None,
                   help="checkpoints to score (default: the three shipped ones)")
    args = p.parse_args(argv)
    chosen = dict(m.split("=", 1) for m in args.models) if args.models else MODELS
    from bench.common import machine

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    t0 = time.perf_counter()
    models = {}
    for name, path in chosen.items():
        model, payload = load_checkpoint(ROOT / path)
        models[name] = (model, float(payload.get("reference_bone_mm", 80.0)))
    report = {"machine": machine(), "real": real_capture(models), "stb": stb(models),
              "synthetic": synthetic(models, args.synthetic_limit)}
    report["seconds"] = time.perf_counter() - t0
    OUT_JSON.write_text(json.dumps(report, indent=2) + "\n")
    OUT_MD.write_text(markdown(report) + "\n")
    print(markdown(report))
    print(f"wrote {OUT_JSON.relative_to(ROOT)} and {OUT_MD.relative_to(ROOT)} in {report['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
