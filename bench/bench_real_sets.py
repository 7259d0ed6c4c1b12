"""Every real evaluation set, every model: per set (adapter.real_eval.registry) and view Mono-M,
per pair Mono-M and Dual-M, of every checkpoint in models/pretrained/ (each with its own
read-out and frame) and of MediaPipe Hands 0.10.21 on the same crops (in its side
environment, scripts/mediapipe-env), the median 2D error of each method's served 2D where a
set has 2D labels, each set's role and what of it trained anything.

    scripts/mediapipe-env                      # once: .venv-mediapipe (git-ignored)
    .venv/bin/python -m bench.bench_real_sets  # every registered set
    .venv/bin/python -m bench.bench_real_sets --sets capture --no-mediapipe

Mono-M in mm, wrist-aligned and scaled to the reference's 0->9 bone (handpose.metrics), the
project's metric; Dual-M with the set's calibrated R (the estimator's and the paper's initial
R in the JSON). MediaPipe is scored on the crops where it found a hand (the tables say how
many), the networks on every crop. Sets whose data is not here are skipped, with the reason.

Writes bench/results/real_sets.json and docs/results/real_sets.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from adapter.paths import REPO_ROOT as ROOT
from adapter.real_eval.page import fmt, write_page
from adapter.real_eval.registry import SETS, Registered
from adapter.real_eval.scorer import score_set
from bench.common import machine, write_json

MODELS_DIR = ROOT / "models" / "pretrained"
DOC = ROOT / "docs" / "results" / "real_sets.md"
MEDIAPIPE = "MediaPipe Hands"
COMMAND = ".venv/bin/python -m bench.bench_real_sets"


def checkpoints(folder: Path = MODELS_DIR) -> dict[str, Path]:
    """Every checkpoint in models/pretrained/: stem -> path, sorted."""
    return {p.stem: p for p in sorted(Path(folder).glob("*.pt"))}


def predict_all(s, models: dict[str, Path], mediapipe: bool) -> tuple[dict[str, dict], dict]:
    """Every model's predictions on a set's crops and MediaPipe's (if asked); and MediaPipe's
    found / attempt counts. Returns (methods, mediapipe_info)."""
    from adapter.real_eval.predict import model_predictions

    methods = {name: model_predictions(path, s) for name, path in models.items()}
    info = {}
    if mediapipe:
        from adapter.real_eval.mediapipe_runner import ATTEMPTS
        from adapter.real_eval.mediapipe_side import mediapipe_set_predictions

        mp = mediapipe_set_predictions(s)
        methods[MEDIAPIPE] = mp
        att = np.concatenate([v["attempt"] for v in mp["cams"].values()])
        info = {"crops": int(len(att)), "found": int((att >= 0).sum()),
                "by_attempt": {a: int((att == k).sum()) for k, a in enumerate(ATTEMPTS)}}
    return methods, info


def score_registered(entry: Registered, models: dict[str, Path], mediapipe: bool) -> dict:
    """One registered set: loaded, predicted, scored (scorer.score_set) and described; a set
    whose data is not here comes back as {"skipped": reason}."""
    from adapter.data.datasets import DataError

    base = {"role": entry.role, "trained": entry.trained, "trained_nothing": entry.trained is None,
            "about": entry.about, "train_frames": list(entry.train_frames) if entry.train_frames else None}
    try:
        s = entry.load()
    except (DataError, FileNotFoundError) as exc:
        return base | {"skipped": str(exc)}
    methods, info = predict_all(s, models, mediapipe)
    return base | {"views": list(s.views), "frames": {s.views[c]: int(len(f)) for c, f in s.frames.items()},
                   "pairs": [f"{a}-{b}" for a, b in s.pairs] if s.has_3d else [], "has_2d": s.uv is not None,
                   "has_3d": s.has_3d, "people": s.people,
                   "left_hands": 0 if s.left is None else int(sum(np.sum(v) for v in s.left.values())),
                   "mediapipe": info, "scores": score_set(s, methods, entry.train_frames)}


def cell(row: dict, key: str, px: bool = True) -> str:
    """'mono (2D px) [scored/frames]' of one row for the tables ('2D px' alone for a set
    without 3D)."""
    text = fmt(row.get(key))
    if px and fmt(row.get("px_2d_median")) != "-":
        text = (f"{fmt(row['px_2d_median'])} px" if row.get(key) is None
                else f"{text} ({fmt(row['px_2d_median'])} px)")
    if row.get("scored", 0) != row.get("frames", 0):
        text += f" [{row['scored']}/{row['frames']}]"
    return text


def pair_cell(row: dict) -> str:
    """'Mono-M / Dual-M [scored/frames]' of one pair row (means: Mono-M and Dual-M over pairs)."""
    mono = row.get("mono_m_pairs", row.get("mono_m"))
    text = f"{fmt(mono)} / {fmt(row.get('dual_m_calibrated_r'))}"
    partial = "pairs" not in row and row["scored"] != row["frames"]  # a pair's row, not a mean's
    return text + (f" [{row['scored']}/{row['frames']}]" if partial else "")


def table_rows(name: str, rec: dict, methods: list[str]) -> list[list[str]]:
    """The table's rows of one scored set: per subset the mean over views and pairs, each view,
    each pair; cells: Mono-M (2D px) for views, Mono-M / Dual-M for pairs."""
    sc, out = rec["scores"], []
    for sub, means in sc["mean"].items():
        out.append([name, sub, "mean of views", *(cell(means[m], "mono_m") for m in methods)])
        if rec["pairs"]:
            out.append([name, sub, "mean of pairs", *(pair_cell(means[m]) for m in methods)])
        for v, per in sc["views"].items():
            if sub in per:
                out.append([name, sub, v, *(cell(per[sub][m], "mono_m") for m in methods)])
        for p, per in sc["pairs"].items():
            if sub in per:
                out.append([name, sub, f"pair {p}", *(pair_cell(per[sub][m]) for m in methods)])
    return out


def summary_rows(report: dict) -> list[list[str]]:
    """One row per scored set: set, role, crops, labels, subset (held_out where some frames
    trained, else all) and per method its mean over views (Mono-M (2D px) or 2D px alone)."""
    out = []
    for name, rec in report["sets"].items():
        if "skipped" in rec:
            continue
        means = rec["scores"]["mean"]
        sub = "held_out" if "held_out" in means else "all"
        labels = "3D + 2D" if rec.get("has_3d", True) else "2D"
        out.append([name, rec["role"], str(sum(rec["frames"].values())), labels, sub,
                    *(cell(means[sub][m], "mono_m") for m in report["methods"])])
    return out


def _end_load(report: dict) -> str:
    end = report.get("machine_end")
    return f", {end['load_1min']} at the end" if end else ""


def markdown(report: dict) -> str:
    """docs/results/real_sets.md from the report (bench/results/real_sets.json)."""
    methods = report["methods"]
    m = report["machine"]
    lines = ["# Real evaluation sets: every model and MediaPipe on the same crops", "",
             f"Generated by `{report['command']}` on {m['cores']} cores ({m['cpu']}, load {m['load_1min']} at the "
             f"start{_end_load(report)}), "
             f"{m['date']}, {report['seconds'] / 60:.1f} min. Errors in mm, wrist-aligned and scaled to the "
             "reference's 0->9 bone (handpose.metrics), the project's metric. Views: Mono-M (the view's own "
             "prediction), in brackets the median 2D error in px of the method's served 2D (full-image px) against "
             "the set's 2D labels; pairs: Mono-M / Dual-M with the set's calibrated R. [k/n]: the method answered "
             "on k of the n crops (MediaPipe finds no hand on some) and is scored there only.", "",
             "## The sets", "", "| set | role | trained nothing | what of it trained | views | frames | about |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, rec in report["sets"].items():
        frames = "-" if "skipped" in rec else sum(rec["frames"].values())
        views = "-" if "skipped" in rec else len(rec["views"])
        lines.append(f"| {name} | {rec['role']} | {'yes' if rec['trained_nothing'] else 'no'} | "
                     f"{rec['trained'] or '-'} | {views} | {frames} | {rec['about']} |")
    skipped = {k: r["skipped"] for k, r in report["sets"].items() if "skipped" in r}
    if skipped:
        lines += ["", "Skipped (data not here): " + "; ".join(f"{k}: {v}" for k, v in skipped.items())]
    lines += ["", "## Summary", "",
              "Per set the mean over its views of Mono-M (mm) and, in brackets, the median 2D error (px) of the "
              "served 2D; a set labelled in 2D only gives the 2D error alone. Crops: the set's frames over all its "
              "views (one crop per hand and view); subset: held_out where some of a set's frames trained a model.",
              "", "| set | role | crops | labels | subset | " + " | ".join(methods) + " |",
              "| --- | --- | --- | --- | --- |" + " --- |" * len(methods)]
    lines += ["| " + " | ".join(r) + " |" for r in summary_rows(report)]
    lines += ["", "## Methods", ""]
    lines += [f"- **{k}**: {v}" for k, v in methods.items()]
    for name, rec in report["sets"].items():
        if "skipped" in rec:
            continue
        lines += ["", f"## {name} ({rec['role']})", ""]
        if rec["mediapipe"]:
            mp = rec["mediapipe"]
            lines += [f"MediaPipe found a hand on {mp['found']} of {mp['crops']} crops ("
                      + "; ".join(f"{v} {k}" for k, v in mp["by_attempt"].items()) + "); the networks answer on "
                      "every crop: the subset 'answered' scores every method on the crops where all of them "
                      "answered.", ""]
        lines += ["| subset | view / pair | " + " | ".join(methods) + " |", "| --- | --- |" + " --- |" * len(methods)]
        lines += ["| " + " | ".join(r[1:]) + " |" for r in table_rows(name, rec, list(methods))]
    lines += ["", "## Command", "", f"    {report['command']}", ""]
    return "\n".join(lines)


def print_report(report: dict) -> None:
    """The table on stdout: one line per set, subset and view / pair, a column per method."""
    methods = list(report["methods"])
    rows = [["set", "subset", "view / pair", *methods]]
    for name, rec in report["sets"].items():
        if "skipped" in rec:
            print(f"{name}: skipped ({rec['skipped']})")
            continue
        rows += table_rows(name, rec, methods)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(v.ljust(w) if i < 3 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths))))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=None, help=f"registered sets to score (default all: {sorted(SETS)})")
    p.add_argument("--models", type=Path, default=MODELS_DIR, help="folder of checkpoints scored (every *.pt)")
    p.add_argument("--no-mediapipe", action="store_true", help="leave MediaPipe out (no side environment needed)")
    a = p.parse_args(argv)
    unknown = sorted(set(a.sets or ()) - set(SETS))
    if unknown:
        raise SystemExit(f"no set {unknown}: registered are {sorted(SETS)}")
    from adapter.real_eval.mediapipe_side import SideEnvMissing, side_python

    if not a.no_mediapipe:
        try:
            side_python()
        except SideEnvMissing as exc:
            raise SystemExit(f"{exc}\n(or pass --no-mediapipe)") from None
    t0 = time.perf_counter()
    start = machine()
    models = checkpoints(a.models)
    sets = {}
    for name in a.sets or SETS:
        sets[name] = score_registered(SETS[name], models, not a.no_mediapipe)
        print(f"{name}: {'skipped' if 'skipped' in sets[name] else 'scored'} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    names = {k: str(v.resolve().relative_to(ROOT)) if v.resolve().is_relative_to(ROOT) else str(v)
             for k, v in models.items()}
    if not a.no_mediapipe:
        from adapter.real_eval.mediapipe_side import VERSION

        names[MEDIAPIPE] = (f"mediapipe=={VERSION} (side environment .venv-mediapipe), world landmarks and 2D "
                            "landmarks on the same 128 px crops (adapter/real_eval/mediapipe_runner.py)")
    command = " ".join([COMMAND, *(sys.argv[1:] if argv is None else argv)])
    report = {"machine": start, "command": command, "methods": names, "sets": sets,
              "machine_end": machine(), "seconds": time.perf_counter() - t0}
    print_report(report)
    write_json("real_sets.json", report)
    write_page(DOC, markdown(report))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
