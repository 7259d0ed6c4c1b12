"""The parts of the real-image report beyond the rows: what an adaptation run gained, means
over pairs in the tables' order, rows carried from a previous report whose runs are gone, and
the commands that reproduce it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from adapter.real_eval.capture import TRAIN_FRAMES
from adapter.real_eval.models import SHIPPED, adapted_name, method_name
from adapter.real_eval.rows import mean_row
from adapter.real_eval.sets import RealSet

BENCH = ".venv/bin/python -m bench.bench_real"


def adaptation_record(log: dict, rows: dict[str, dict], held_out: dict[str, dict], src: str) -> dict:
    """One adaptation run (its log.json) against its starting model `src` on the same pair:
    before -> after on all frames (`rows`) and on the held-out ones (`held_out`), by method name."""
    from adapter.checkpoint import legacy_precision

    before, after = rows[method_name(src)], rows[adapted_name(src)]
    cfg = log["config"]
    return {"epochs": cfg["epochs"], "batch_size": cfg["batch_size"],
            "precision": legacy_precision(cfg)["precision"],
            "pairs": log["pairs"], "steps_per_epoch": log["pairs"] // cfg["batch_size"],
            "minutes": log["adapt_seconds"] / 60.0,
            "mono_m_before": before["mono_m"], "mono_m_after": after["mono_m"],
            "dual_m_before": before["dual_m_paper_r"], "dual_m_paper_r_after": after["dual_m_paper_r"],
            "dual_m_learned_r_after": after.get("dual_m_learned_r"),
            "dual_m_estimated_r_before": before["dual_m_estimated_r"],
            "dual_m_estimated_r_after": after["dual_m_estimated_r"],
            "r_error_before_deg": before["r_paper_error_deg"],
            "r_error_learned_deg": after.get("r_learned_error_deg"),
            "held_out_mono_m_before": held_out[method_name(src)]["mono_m"],
            "held_out_mono_m_after": held_out[adapted_name(src)]["mono_m"],
            "held_out_dual_m_before": held_out[method_name(src)]["dual_m_paper_r"],
            "held_out_dual_m_after": held_out[adapted_name(src)]["dual_m_paper_r"],
            "history": log["history"]}


def method_order(m: str) -> tuple:
    """The tables' order: starting models, then distilled, then adapted; by name within."""
    return (m.startswith("adapted") or m.endswith("+ adapted"), m.startswith("distilled"), m)


def mean_over_pairs(pairs: dict[str, dict], part: str, sources: list[str]) -> dict[str, dict]:
    """Each method's mean_row over the pairs of report["pairs"] that have it, in `part`
    (methods | held_out | trained); for a starting model in `sources` adapted on some pairs
    only, its mean on those pairs again, so before / after compare like with like."""
    names = sorted({m for p in pairs.values() for m in p[part]}, key=method_order)
    out = {m: mean_row([p[part][m] for p in pairs.values() if m in p[part]]) for m in names}
    for src in sources:
        done = [k for k, p in pairs.items() if adapted_name(src) in p[part]]
        if done and len(done) < len(pairs):
            out[f"{method_name(src)} (adapted pairs only)"] = mean_row([pairs[k][part][method_name(src)] for k in done])
    return out


def carried(previous: dict, done: set[tuple[str, str]]) -> tuple[dict, dict]:
    """From the previous report: the adapted shipped models' all-frames pair rows and their
    adaptation records whose runs are gone from runs/real (not in `done`: (source, "a-b")),
    marked carried. Returns ({pair: {method: row}}, {adaptation key: record})."""
    rows, gains = {}, {}
    for key, p in previous.get("pairs", {}).items():
        for m, r in p.get("methods", {}).items():
            src = m.removeprefix("adapted ")
            if m.startswith("adapted ") and src in SHIPPED and (src, key) not in done:
                rows.setdefault(key, {})[m] = {**r, "carried": True}
    for k, g in previous.get("adaptation", {}).items():
        key, src = k.split(" ")[0], k.split("(")[-1].rstrip(")")
        if src in SHIPPED and (src, key) not in done:
            gains[k] = {**g, "carried": True}
    return rows, gains


def distill_command(rec: dict) -> str:
    """The `python -m adapter distill` line of a distillation record (its non-default settings)."""
    from dataclasses import asdict

    from adapter.distill import DistillConfig

    default = json.loads(json.dumps(asdict(DistillConfig())))
    parts = [".venv/bin/python -m adapter distill"]
    for k, v in rec["config"].items():
        if k == "augmentation":
            for ak, av in v.items():
                if av != default["augmentation"][ak]:
                    parts.append(f"--aug-{ak.replace('_', '-')} "
                                 + " ".join(map(str, av if isinstance(av, list) else [av])))
        elif v != default[k]:
            if isinstance(v, bool):
                parts.append(f"--{'' if v else 'no-'}{k.replace('_', '-')}")
            else:
                parts.append(f"--{k.replace('_', '-')} " + " ".join(map(str, v if isinstance(v, list) else [v])))
    return " ".join(parts)


def commands(distillations: dict[str, dict], adaptation: dict[str, dict], train_frames: tuple[int, int],
             synth_limit: int) -> list[str]:
    """The commands that make the report again: the distillations, the adaptations (one line
    per source model and length), then the tables."""
    by_length: dict[tuple[str, int, int], list[str]] = {}
    for key, g in adaptation.items():
        src = key.split("(")[-1].rstrip(")")
        by_length.setdefault((src, g["epochs"], g["batch_size"]), []).append(key.split(" ")[0])
    lines = [distill_command(rec) for rec in distillations.values()]
    lines += [f"{BENCH} adapt --model {src} --pairs {' '.join(keys)} --epochs {e} --batch-size {bs}"
              for (src, e, bs), keys in sorted(by_length.items())]
    lines += [BENCH + (f" --train-frames {train_frames[0]} {train_frames[1]}" if tuple(train_frames) != TRAIN_FRAMES
                       else "") + (f" --synthetic-limit {synth_limit}" if synth_limit != 400 else "")]
    return lines


def adaptation_means(rows: list[dict]) -> list[dict]:
    """The adapt command's table: per model (the starting one, then each read-out loss weight)
    the mean over its pairs of held-out / all Mono-M and Dual-M, and how many pairs' held-out
    Mono-M the adaptation lowered (`better_pairs`)."""
    keys = ("held_out_mono_m", "held_out_dual_m", "all_mono_m", "all_dual_m")
    means = []
    for name in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == name]
        better = sum(r["held_out_mono_m"] < s["held_out_mono_m"] for r in mine
                     for s in rows if s["loss_readout"] is None and s["pair"] == r["pair"])
        means.append({"model": name, "pairs": len(mine), "better_pairs": better,
                      **{k: float(np.mean([r[k] for r in mine])) for k in keys}})
    return means


def run_log(adapted: Path) -> dict:
    """The log.json beside an adapted.pt."""
    return json.loads((Path(adapted).parent / "log.json").read_text())


def adaptation_rows(s: RealSet, model: str, start: Path, runs: dict[float, dict[tuple[int, int], Path]],
                    train_frames: tuple[int, int] = TRAIN_FRAMES) -> list[dict]:
    """The adapt command's runs against their starting model `model` (checkpoint `start`),
    per pair: Mono-M and Dual-M (the paper's initial R) in mm on the held-out frames (outside
    `train_frames`) and on all frames; `runs` maps each read-out loss weight to its pairs'
    adapted.pt. The starting model's rows first (loss_readout None), then each weight's."""
    from adapter.real_eval.predict import model_predictions
    from adapter.real_eval.rows import pair_frames_row
    from adapter.real_eval.sets import frames_subsets

    pairs = sorted({ab for per in runs.values() for ab in per})
    first = model_predictions(start, s)
    rows = []
    for weight, per in [(None, {ab: start for ab in pairs})] + sorted(runs.items()):
        for (a, b), path in sorted(per.items()):
            pred = first if weight is None else model_predictions(path, s, (a, b))
            row = {"model": model if weight is None else f"adapted, loss_readout {weight:g}",
                   "loss_readout": weight, "pair": f"{a}-{b}"}
            if weight is not None:
                log = run_log(path)
                row.update(epochs=log["config"]["epochs"], batch_size=log["config"]["batch_size"],
                           adapt_pairs=log["pairs"], minutes=log["adapt_seconds"] / 60.0)
            for sub in ("held_out", "all"):
                r = pair_frames_row(s, a, b, pred, frames_subsets(train_frames, s.common_frames(a, b))[sub])
                row[f"{sub}_mono_m"], row[f"{sub}_dual_m"] = r["mono_m"], r["dual_m_paper_r"]
            rows.append(row)
    return rows
