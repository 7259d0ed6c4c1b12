"""The paper's experiments on the synthetic headsets, as a resumable runner.

    python -m adapter experiments table2 --pretrained cross=models/pretrained/detnet_light.pt \
        --data data/h1 data/h2 --epochs 1 --out docs/results/table2
    python -m adapter experiments table3 ...   # none / ABM only / RGR only / both
    python -m adapter experiments table5 ...   # alpha in {0.3, 0.5, 0.7, 0.9}, beta in {1, e, inf}
    python -m adapter experiments fig6 ...     # N in {10, 100, 1000} pairs for the initial R

Every cell (setting, headset, camera pair, variant) is one S2DHand adaptation of the
pre-trained model to that pair's `adapt` split, then an evaluation on the pair's `test`
split. A cell's result is written to <out>/cells/<setting>_<headset>_<pair>[_<variant>].json
when it is done (its
adaptation state and model under --work, runs/experiments/ by default), and a
finished cell is skipped on the next run, so an interrupted run (a session ends every process
after 3 hours) continues where it stopped; an interrupted adaptation resumes from its own
state. After every cell the tables (<out>.md, <out>.json) are rebuilt from the cells.
A cell whose exact configuration was already run for another table (--reuse <dir>/cells)
is copied from there instead of being run again (Table 2's cells are Table 3's "both" and
Table 5's alpha 0.7 / beta inf).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from adapter.adapt import AdaptConfig, adapt, config_record, stored_config
from adapter.checkpoint import file_sha256, load_checkpoint, settings_differ
from adapter.cli import add_config_arguments, config_from_args
from adapter.errors import StaleStateError
from adapter.evaluate import evaluate_pair, predict_split

# Each table's variants: overrides of the adaptation config (the paper's defaults otherwise).
VARIANTS: dict[str, dict[str, dict]] = {
    "table2": {"": {}},
    "table3": {"none": {"use_abm": False, "use_rgr": False}, "abm": {"use_rgr": False},
               "rgr": {"use_abm": False}, "both": {}},
    "table5": {"alpha0.3": {"alpha": 0.3}, "alpha0.5": {"alpha": 0.5}, "alpha0.7": {}, "alpha0.9": {"alpha": 0.9},
               "beta1": {"beta": 1.0}, "betae": {"beta": math.e}, "betainf": {}},
    "fig6": {"n10": {"n_init": 10}, "n100": {"n_init": 100}, "n1000": {}},
}
LABELS = {"none": "none", "abm": "ABM only", "rgr": "RGR only", "both": "ABM + RGR", "alpha0.3": "α 0.3",
          "alpha0.5": "α 0.5", "alpha0.7": "α 0.7", "alpha0.9": "α 0.9", "beta1": "β 1", "betae": "β e",
          "betainf": "β ∞", "n10": "N 10", "n100": "N 100", "n1000": "N 1000"}


# AdaptConfig fields each cell sets itself (and stop_after: a cell runs to its end)
_PER_CELL = ("checkpoint", "data", "split", "cams", "out", "stop_after")


def pair_name(a: str, b: str) -> str:
    return f"{a}-{b}"


def _same_run(cell: dict, setting: str, headset: str, pair: str, config: dict, source_sha256: str) -> bool:
    """Whether a finished cell is the very adaptation asked for (its output folder, device
    and compilation aside): same cell, same settings (precision "auto" matches the one the
    cell ran with) and the same pre-trained bytes (a cell without a recorded hash is never
    reused: its model file may have been replaced since)."""
    return (cell["setting"], cell["headset"], cell["pair"]) == (setting, headset, pair) and \
        not settings_differ(stored_config(cell["config"]), stored_config(config), ("out",)) and \
        cell.get("source_sha256") == source_sha256


def check_finished_cell(cell: dict, path: Path, checkpoint: str, source_sha256: str) -> None:
    """Refuse to count a finished cell into a table it no longer belongs to: one made from
    other pre-trained bytes (the file under the same name replaced since). Cells from before
    hashes were recorded are taken as they are."""
    if cell.get("source_sha256") not in (None, source_sha256):
        raise StaleStateError(f"{path} was made from another pre-trained model than {checkpoint} is now; "
                              "write this table to another --out, or delete the cell to rerun it")


def find_reusable(dirs: list[Path], setting: str, headset: str, pair: str, config: dict,
                  source_sha256: str) -> Path | None:
    for d in dirs:
        for f in sorted(d.glob("*.json")):
            if _same_run(json.loads(f.read_text()), setting, headset, pair, config, source_sha256):
                return f
    return None


def run_cell(path: Path, setting: str, cfg: AdaptConfig, variant: str = "") -> dict:
    """Baseline and adapted figures of one (setting, headset, pair, variant) cell."""
    t0 = time.perf_counter()
    checkpoint, root, cams = cfg.checkpoint, cfg.data, cfg.cams
    model, _ = load_checkpoint(checkpoint)
    # --frame ray: the baseline is read in the ray frame too, so a cell compares like with like
    preds = predict_split(model, root, "test", cameras=list(cams), device=cfg.device, frame=cfg.frame)
    before = evaluate_pair(preds[cams[0]], preds[cams[1]])
    try:
        summary = adapt(cfg, resume=True)
    except StaleStateError as exc:  # a work folder left by another model or config: start over
        print(f"starting afresh: {exc}")
        summary = adapt(cfg)  # a fresh run writes over that folder's state and model
    if not summary["finished"]:
        raise KeyboardInterrupt("adaptation interrupted")
    adapted, payload = load_checkpoint(summary["checkpoint"])
    preds = predict_split(adapted, root, "test", cameras=list(cams), device=cfg.device, frame=cfg.frame)
    after = evaluate_pair(preds[cams[0]], preds[cams[1]], r_learned=payload["rotation"].numpy())
    cell = {"setting": setting, "headset": Path(root).name, "pair": pair_name(*cams), "variant": variant,
            "baseline": before, "s2dhand": after, "adapt_seconds": summary["adapt_seconds"],
            "cell_seconds": time.perf_counter() - t0, "epochs": cfg.epochs, "pairs": summary["pairs"],
            "config": summary["config"], "source_sha256": summary["source_sha256"]}
    path.write_text(json.dumps(cell, indent=2) + "\n")
    return cell


def relative(before: float, after: float) -> float:
    """Relative improvement in percent (positive = lower error)."""
    return 100.0 * (before - after) / before


def mean_relative(cells: list[dict], metric: str) -> float:
    """Mean relative improvement (%) of `metric` ("mono_m" or "dual_m") over the cells."""
    return float(np.mean([relative(c["baseline"][metric], c["s2dhand"][metric]) for c in cells]))


def improved_in_both(cells: list[dict]) -> int:
    """How many cells are better after adaptation in Mono-M and in Dual-M."""
    return sum(c["s2dhand"]["mono_m"] < c["baseline"]["mono_m"] and c["s2dhand"]["dual_m"] < c["baseline"]["dual_m"]
               for c in cells)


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
        mono, dual, better = mean_relative(cs, "mono_m"), mean_relative(cs, "dual_m"), improved_in_both(cs)
        lines.append(f"| {setting} | mean | {len(cs)} pairs | | | {mono:+.1f} | | | {dual:+.1f} | | |")
        lines.append(f"| {setting} | | improved in both | {better}/{len(cs)} | | | | | | | |")
    return "\n".join(lines) + "\n"


def variant_table(cells: list[dict], variants: list[str]) -> str:
    """Pairs x variants: Mono-M / Dual-M after adaptation, the mean relative improvement of
    each variant over the baseline, and how many pairs each variant improves in both."""
    head = "| setting | headset | pair | baseline | " + " | ".join(LABELS[v] for v in variants) + " |"
    lines = ["Mono-M / Dual-M in mm", "", head, "|" + " --- |" * (4 + len(variants))]
    groups: dict[tuple, dict] = {}
    for c in cells:
        groups.setdefault((c["setting"], c["headset"], c["pair"]), {})[c["variant"]] = c
    for key in sorted(groups):
        g = groups[key]
        b = next(iter(g.values()))["baseline"]
        row = [f"{g[v]['s2dhand']['mono_m']:.1f} / {g[v]['s2dhand']['dual_m']:.1f}" if v in g else "-"
               for v in variants]
        lines.append(f"| {' | '.join(key)} | {b['mono_m']:.1f} / {b['dual_m']:.1f} | " + " | ".join(row) + " |")
    for setting in sorted({k[0] for k in groups}):
        gs = [g for k, g in groups.items() if k[0] == setting]
        mono, dual, both = [], [], []
        for v in variants:
            done = [g[v] for g in gs if v in g]
            mono.append(f"{mean_relative(done, 'mono_m'):+.1f}" if done else "-")
            dual.append(f"{mean_relative(done, 'dual_m'):+.1f}" if done else "-")
            better = improved_in_both(done)
            both.append(f"{better}/{len(done)}")
        lines.append(f"| {setting} | mean Δ% Mono-M | {len(gs)} pairs | | " + " | ".join(mono) + " |")
        lines.append(f"| {setting} | mean Δ% Dual-M | | | " + " | ".join(dual) + " |")
        lines.append(f"| {setting} | improved in both | | | " + " | ".join(both) + " |")
    return "\n".join(lines) + "\n"


def render(table: str, cells: list[dict]) -> str:
    return table2(cells) if table == "table2" else variant_table(cells, list(VARIANTS[table]))


def main(argv: list[str] | None = None) -> int:
    from adapter.data.datasets import camera_pairs

    p = argparse.ArgumentParser(prog="python -m adapter experiments", description=__doc__.splitlines()[0])
    p.add_argument("table", choices=list(VARIANTS))
    p.add_argument("--pretrained", nargs="+", required=True, help="setting=checkpoint, e.g. cross=models/...")
    p.add_argument("--data", nargs="+", required=True, help="headset dataset roots")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--work", type=Path, default=Path("runs/experiments"),
                   help="where each cell's adaptation state and model go (not committed)")
    p.add_argument("--pairs", nargs="*", default=None, help="only these pairs, e.g. top_left-top_right")
    p.add_argument("--variants", nargs="*", default=None, help="only these variants of the table")
    p.add_argument("--reuse", nargs="*", type=Path, default=[], help="cell folders of other tables to copy from")
    # every adaptation setting, as `adapt` takes it (one epoch here by default); a variant
    # overrides its own (VARIANTS); the cell says which pair, model and folders
    add_config_arguments(p, AdaptConfig, skip=_PER_CELL, defaults={"epochs": 1})
    a = p.parse_args(argv)
    settings = dict(s.split("=", 1) for s in a.pretrained)
    for ck in settings.values():
        if not Path(ck).is_file():
            p.error(f"pre-trained checkpoint {ck} does not exist")
    digests = {s: file_sha256(ck) for s, ck in settings.items()}  # once: what a reusable cell must match
    base = config_from_args(AdaptConfig, a, skip=_PER_CELL)
    variants = {k: v for k, v in VARIANTS[a.table].items() if a.variants is None or k in a.variants}
    cells_dir = a.out / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    todo = [(s, ck, root, cams, v) for s, ck in settings.items() for root in a.data for cams in camera_pairs(root)
            if a.pairs is None or pair_name(*cams) in a.pairs for v in variants]

    def write_tables() -> list[dict]:
        cells = [json.loads(f.read_text()) for f in sorted(cells_dir.glob("*.json"))]
        a.out.with_suffix(".json").write_text(json.dumps(cells, indent=2) + "\n")
        a.out.with_suffix(".md").write_text(render(a.table, cells))
        return cells

    for i, (setting, ck, root, cams, variant) in enumerate(todo):
        name = f"{setting}_{Path(root).name}_{pair_name(*cams)}" + (f"_{variant}" if variant else "")
        path = cells_dir / f"{name}.json"
        tag = f"[{i + 1}/{len(todo)}] {name}"
        if path.exists():
            check_finished_cell(json.loads(path.read_text()), path, ck, digests[setting])
            print(f"{tag}: done, skipped")
            continue
        cfg = replace(base, checkpoint=ck, data=root, cams=cams, out=str(a.work / a.out.name / name),
                      **variants[variant])
        config = config_record(cfg)
        found = find_reusable(a.reuse, setting, Path(root).name, pair_name(*cams), config, digests[setting])
        if found is not None:
            cell = {**json.loads(found.read_text()), "variant": variant, "reused_from": str(found)}
            path.write_text(json.dumps(cell, indent=2) + "\n")
            print(f"{tag}: same run as {found}, copied")
        else:
            print(f"{tag}: adapting", flush=True)
            cell = run_cell(path, setting, cfg, variant)
            print(f"{tag}: Mono-M {cell['baseline']['mono_m']:.1f} -> {cell['s2dhand']['mono_m']:.1f}, "
                  f"Dual-M {cell['baseline']['dual_m']:.1f} -> {cell['s2dhand']['dual_m']:.1f} mm "
                  f"({cell['cell_seconds'] / 60:.1f} min)", flush=True)
        write_tables()
    cells = write_tables()
    print(render(a.table, cells))
    print(f"summary: {len(cells)} of {len(todo)} cells done; tables in {a.out.with_suffix('.md')}")
    return 0
