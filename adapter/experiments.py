"""The paper's experiments on the synthetic headsets, as a resumable runner.

    python -m adapter experiments table2 --pretrained cross=models/pretrained/detnet_light.pt \
        --data data/h1 data/h2 --epochs 1 --out docs/results/table2

Every cell (setting, headset, camera pair) is one S2DHand adaptation of the pre-trained
model to that pair's `adapt` split, then an evaluation on the pair's `test` split. A cell's
result is written to <out>/cells/<setting>_<headset>_<pair>.json when it is done (its
adaptation state and model under --work, runs/experiments/ by default), and a
finished cell is skipped on the next run, so an interrupted run (a session ends every process
after 3 hours) continues where it stopped; an interrupted adaptation resumes from its own
state. After every cell the tables (<out>.md, <out>.json) are rebuilt from the cells.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from adapter.adapt import AdaptConfig, adapt
from adapter.checkpoint import load_checkpoint
from adapter.evaluate import evaluate_pair, predict_split


def pair_name(a: str, b: str) -> str:
    return f"{a}-{b}"


def run_cell(path: Path, setting: str, checkpoint: str, root: str, cams: tuple[str, str],
             base: AdaptConfig, work: Path) -> dict:
    """Baseline and adapted figures of one (setting, headset, pair) cell."""
    t0 = time.perf_counter()
    model, _ = load_checkpoint(checkpoint)
    preds = predict_split(model, root, "test", cameras=list(cams))
    before = evaluate_pair(preds[cams[0]], preds[cams[1]])
    cfg = replace(base, checkpoint=checkpoint, data=root, cams=cams, out=str(work))
    summary = adapt(cfg, resume=True)
    if not summary["finished"]:
        raise KeyboardInterrupt("adaptation interrupted")
    adapted, payload = load_checkpoint(summary["checkpoint"])
    preds = predict_split(adapted, root, "test", cameras=list(cams))
    after = evaluate_pair(preds[cams[0]], preds[cams[1]], r_learned=payload["rotation"].numpy())
    cell = {"setting": setting, "headset": Path(root).name, "pair": pair_name(*cams),
            "baseline": before, "s2dhand": after, "adapt_seconds": summary["adapt_seconds"],
            "cell_seconds": time.perf_counter() - t0, "epochs": cfg.epochs, "pairs": summary["pairs"],
            "config": summary["config"]}
    path.write_text(json.dumps(cell, indent=2) + "\n")
    return cell


def relative(before: float, after: float) -> float:
    """Relative improvement in percent (positive = lower error)."""
    return 100.0 * (before - after) / before


def table2(cells: list[dict]) -> str:
    """Baseline vs S2DHand per pair, Mono-M and Dual-M, with relative improvements."""
    lines = ["| setting | headset | pair | Mono-M base | Mono-M S2DHand | Δ% | Dual-M base | Dual-M S2DHand | Δ% "
             "| R err base (°) | R err learned (°) |", "|" + " --- |" * 11]
    for c in sorted(cells, key=lambda c: (c["setting"], c["headset"], c["pair"])):
        b, a = c["baseline"], c["s2dhand"]
        lines.append(f"| {c['setting']} | {c['headset']} | {c['pair']} | {b['mono_m']:.1f} | {a['mono_m']:.1f} | "
                     f"{relative(b['mono_m'], a['mono_m']):+.1f} | {b['dual_m']:.1f} | {a['dual_m']:.1f} | "
                     f"{relative(b['dual_m'], a['dual_m']):+.1f} | {b['r_error_deg']:.1f} | "
                     f"{a['r_learned_error_deg']:.1f} |")
    for setting in sorted({c["setting"] for c in cells}):
        cs = [c for c in cells if c["setting"] == setting]
        mono = np.mean([relative(c["baseline"]["mono_m"], c["s2dhand"]["mono_m"]) for c in cs])
        dual = np.mean([relative(c["baseline"]["dual_m"], c["s2dhand"]["dual_m"]) for c in cs])
        better = sum(c["s2dhand"]["mono_m"] < c["baseline"]["mono_m"] and
                     c["s2dhand"]["dual_m"] < c["baseline"]["dual_m"] for c in cs)
        lines.append(f"| {setting} | mean | {len(cs)} pairs | | | {mono:+.1f} | | | {dual:+.1f} | | |")
        lines.append(f"| {setting} | | improved in both | {better}/{len(cs)} | | | | | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from adapter.data.datasets import camera_pairs

    p = argparse.ArgumentParser(prog="python -m adapter experiments", description=__doc__.splitlines()[0])
    p.add_argument("table", choices=["table2"])
    p.add_argument("--pretrained", nargs="+", required=True, help="setting=checkpoint, e.g. cross=models/...")
    p.add_argument("--data", nargs="+", required=True, help="headset dataset roots")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--work", type=Path, default=Path("runs/experiments"),
                   help="where each cell's adaptation state and model go (not committed)")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--limit", type=int, default=0, help="adapt on the first N pairs only")
    p.add_argument("--n-init", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=AdaptConfig.batch_size)
    p.add_argument("--pairs", nargs="*", default=None, help="only these pairs, e.g. top_left-top_right")
    a = p.parse_args(argv)
    settings = dict(s.split("=", 1) for s in a.pretrained)
    base = AdaptConfig(epochs=a.epochs, limit=a.limit, n_init=a.n_init, batch_size=a.batch_size)
    cells_dir = a.out / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    todo = [(s, ck, root, cams) for s, ck in settings.items() for root in a.data for cams in camera_pairs(root)
            if a.pairs is None or pair_name(*cams) in a.pairs]
    for i, (setting, ck, root, cams) in enumerate(todo):
        name = f"{setting}_{Path(root).name}_{pair_name(*cams)}"
        path = cells_dir / f"{name}.json"
        if path.exists():
            print(f"[{i + 1}/{len(todo)}] {name}: done, skipped")
            continue
        print(f"[{i + 1}/{len(todo)}] {name}: adapting", flush=True)
        cell = run_cell(path, setting, ck, root, cams, base, a.work / a.out.name / name)
        print(f"[{i + 1}/{len(todo)}] {name}: Mono-M {cell['baseline']['mono_m']:.1f} -> "
              f"{cell['s2dhand']['mono_m']:.1f}, Dual-M {cell['baseline']['dual_m']:.1f} -> "
              f"{cell['s2dhand']['dual_m']:.1f} mm ({cell['cell_seconds'] / 60:.1f} min)", flush=True)
        cells = [json.loads(f.read_text()) for f in sorted(cells_dir.glob("*.json"))]
        a.out.with_suffix(".json").write_text(json.dumps(cells, indent=2) + "\n")
        a.out.with_suffix(".md").write_text(table2(cells))
    cells = [json.loads(f.read_text()) for f in sorted(cells_dir.glob("*.json"))]
    if cells:
        a.out.with_suffix(".md").write_text(table2(cells))
        a.out.with_suffix(".json").write_text(json.dumps(cells, indent=2) + "\n")
        print(table2(cells))
    print(f"summary: {len(cells)} of {len(todo)} cells done; tables in {a.out.with_suffix('.md')}")
    return 0
