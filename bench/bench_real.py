"""Real cameras, real images: Mono-M / Dual-M per camera and per pair of the capture in
../shared/data/real_pairs (+ multiview_real), against 3D joints triangulated from
MediaPipe's 2D over the four calibrated cameras (adapter.data.real_pairs).

    # 1. S2DHand on the real unlabeled pairs (resumable; each pair one `python -m adapter adapt`),
    #    then the runs' before / after table (bench/results/real_adapt.json)
    .venv/bin/python -m bench.bench_real adapt --pairs 0-2 1-3 2-3 --epochs 3 --batch-size 16
    # the adaptation's read-out loss weight, 0 (the paper's loss) against 30 (the distillation's)
    .venv/bin/python -m bench.bench_real adapt --model real --loss-readout 0 30 --epochs 2 --batch-size 16
    # 2. the tables: shipped models, MediaPipe, and every adapted model found in runs/real
    .venv/bin/python -m bench.bench_real
    # distillation (issue 20, 3(c)): MediaPipe's predictions on frames 0-59 as labels, then
    # the distilled model in the tables, held-out frames 60-99 beside all 100, and S2DHand on it
    .venv/bin/python -m adapter distill --labels-3d fused --out runs/real/distill_fused
    .venv/bin/python -m bench.bench_real adapt --model distill_fused --pairs 0-3 --epochs 2
    .venv/bin/python -m bench.bench_real

CAVEAT, printed beside every table: the reference is MediaPipe's own 2D triangulated, so it
flatters MediaPipe (its 2D errors are in the reference; its 3D is scored against a shape
built from its own 2D). Its global scale is not observable (the capture gives rotations,
not translations): the median wrist -> middle-MCP bone is set to 80 mm, which scales every
method's error alike. Adaptation and evaluation use the same 100 frames (the images there
are): S2DHand is transductive by design and reads no label or reference; the crops are cut
around MediaPipe's 2D boxes (a detector's output) for every method alike.

A model distilled from MediaPipe (adapter.distill, runs/real/distill*/) is flattered by
that reference as MediaPipe is, and more on the frames it was trained on: the tables give the
held-out frames (not in the distillation's train_frames) beside the trained ones and all
frames, and the real STB pair (independent labels) and a synthetic test split beside them.
Adapted runs of the shipped models that are no longer under runs/real are carried from the
previous bench/results/real.json (marked; all-frames figures only).

Writes bench/results/real.json and docs/results/real_pairs.md. A command line over
adapter.real_eval (the sets, predictions, rows, report and page that diagnostics and tests
share); `evaluate_all` runs its steps in order.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from adapter.data.real_pairs import images_dir
from adapter.paths import REPO_ROOT as ROOT
from adapter.real_eval.capture import (
    PAIRS,
    TRAIN_FRAMES,
    load_capture_set,
    mediapipe_fused_predictions,
    mediapipe_predictions,
)
from adapter.real_eval.models import (
    SHIPPED,
    adapted_name,
    adapted_runs,
    distill_records,
    method_name,
    run_dir,
    source_models,
)
from adapter.real_eval.page import CAVEAT, DISTILL_CAVEAT, markdown, write_page
from adapter.real_eval.predict import model_predictions
from adapter.real_eval.report import (
    adaptation_means,
    adaptation_record,
    adaptation_rows,
    carried,
    commands,
    mean_over_pairs,
    run_log,
)
from adapter.real_eval.rows import camera_table, pair_table
from adapter.real_eval.sets import RealSet, frames_subsets
from adapter.real_eval.side_sets import stb_row, synthetic_row, synthetic_splits
from bench.common import RESULTS, machine, print_table, write_json

DATA_DIR = ROOT / "data" / "real_pairs"  # the exported folders of pairs (git-ignored)
DOC = ROOT / "docs" / "results" / "real_pairs.md"
REPORT = RESULTS / "real.json"
MEDIAPIPE = "MediaPipe Hands 0.10.21 world landmarks (from the capture's npz)"


def parse_pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a pair is A-B with camera indices 0-3, got {text!r}") from None
    if (a, b) not in PAIRS:
        raise argparse.ArgumentTypeError(f"pair {text!r} is not one of {[f'{p[0]:d}-{p[1]:d}' for p in PAIRS]}")
    return a, b


def pair_folder(a: int, b: int) -> Path:
    return DATA_DIR / f"pair_{a}_{b}"


# --------------------------------------------------------------------- adaptation


def adapt_pairs(pairs: list[tuple[int, int]], model: str, epochs: int, batch_size: int,
                loss_readout: float = 0.0) -> dict[tuple[int, int], Path]:
    """Export each pair's crops (detector boxes, no label) to a folder of pairs and run
    `python -m adapter adapt` on it, fp32, resumable (--resume); finished runs are kept.
    Returns each pair's adapted.pt."""
    from adapter.data.real_pairs import RealPairDataset, export_pair_folder, load_capture

    checkpoint = source_models().get(model)
    if checkpoint is None:
        raise SystemExit(f"no model {model!r}: one of {sorted(source_models())}")
    capture = load_capture()
    done = {}
    for a, b in pairs:
        folder = export_pair_folder(RealPairDataset(a, b, capture=capture), pair_folder(a, b))
        out = run_dir(model, a, b, loss_readout)
        done[(a, b)] = out / "adapted.pt"
        if (out / "adapted.pt").is_file():
            print(f"pair {a}-{b}: {out / 'adapted.pt'} exists, kept")
            continue
        cmd = [sys.executable, "-m", "adapter", "adapt", "--checkpoint", str(Path(checkpoint).relative_to(ROOT)),
               "--data", str(folder.relative_to(ROOT)), "--out", str(out.relative_to(ROOT)),
               "--epochs", str(epochs), "--batch-size", str(batch_size), "--precision", "fp32", "--resume"]
        if loss_readout:
            cmd += ["--loss-readout", f"{loss_readout:g}"]
        print("+", " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}).returncode
        if rc:
            raise SystemExit(f"adaptation of pair {a}-{b} ended with {rc}; rerun to resume from {out}/last.pt")
        print(f"pair {a}-{b}: adapted in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    return done


def score_adaptations(model: str, runs: dict[float, dict[tuple[int, int], Path]],
                      train_frames: tuple[int, int] = TRAIN_FRAMES, command: str = "") -> dict:
    """The adapt command's runs against their starting model, per pair and averaged over the
    pairs (adapter.real_eval.report.adaptation_rows / adaptation_means). Prints the table;
    writes bench/results/real_adapt.json."""
    t0 = time.perf_counter()
    machine_start = machine()
    _, _, s = load_capture_set()
    start = source_models()[model]
    rows = adaptation_rows(s, model, start, runs, train_frames)
    means = adaptation_means(rows)
    pairs = sorted({ab for per in runs.values() for ab in per})
    print(f"\nS2DHand from {model} ({start.relative_to(ROOT)}), mean over pairs "
          f"{' '.join(f'{a}-{b}' for a, b in pairs)}; mm; held out: the frames outside the distillation's "
          f"{train_frames[0]}-{train_frames[1] - 1}; better: pairs whose held-out Mono-M the adaptation lowered")
    print_table(means, [("model", f"{'model':<28}", "<28"), ("pairs", "pairs", "d"), ("better_pairs", "better", "d"),
                        ("held_out_mono_m", "held-out Mono-M", ".2f"), ("held_out_dual_m", "held-out Dual-M", ".2f"),
                        ("all_mono_m", "all Mono-M", ".2f"), ("all_dual_m", "all Dual-M", ".2f")])
    report = {"machine": machine_start, "command": command, "caveat": CAVEAT, "source_model": model,
              "checkpoint": str(start.relative_to(ROOT)), "train_frames": list(train_frames),
              "mean": means, "pairs": rows, "machine_end": machine(), "seconds": time.perf_counter() - t0}
    write_json("real_adapt.json", report)
    return report


# --------------------------------------------------------------------- evaluation, step by step


def checked_distillations(train_frames: tuple[int, int]) -> dict[str, dict]:
    """The distillations under runs/real (their records), each distilled on `train_frames`."""
    records = distill_records()
    for k, rec in records.items():
        if tuple(rec["config"]["train_frames"]) != tuple(train_frames):
            raise SystemExit(f"{k} was distilled on frames {rec['config']['train_frames']}, the held-out "
                             f"tables are for --train-frames {train_frames}: move it away or pass its frames")
    return records


def predict_methods(capture, s: RealSet, train_frames: tuple[int, int], t0: float) -> dict[str, dict]:
    """Every method's predictions on every camera: MediaPipe (its world landmarks, and the
    distillation's fused labels) and each starting model (shipped, distilled)."""
    methods = {"MediaPipe (world)": mediapipe_predictions(capture, s.frames),
               "MediaPipe (fused 4 views)": mediapipe_fused_predictions(capture, s.frames, train_frames)}
    for name, path in source_models().items():
        methods[method_name(name)] = model_predictions(path, s)
        print(f"predicted {name} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return methods


def score_pairs(s: RealSet, methods: dict[str, dict], adapted: dict[tuple[str, int, int], Path],
                train_frames: tuple[int, int], previous: dict) -> tuple[dict, dict]:
    """Per pair every method's rows (all, held-out, trained frames), the adapted runs of that
    pair beside them, and what each adaptation gained; the adapted shipped models' rows of the
    `previous` report whose runs are gone are carried. Returns (pairs, adaptation)."""
    carried_rows, carried_gains = carried(previous, {(src, f"{a}-{b}") for src, a, b in adapted})
    pairs, adaptation = {}, dict(carried_gains)
    for a, b in s.pairs:
        pair_methods = dict(methods)
        for (src, pa, pb), path in adapted.items():
            if (pa, pb) == (a, b):
                pair_methods[adapted_name(src)] = model_predictions(path, s, (a, b))
        key = f"{a}-{b}"
        subsets = pair_table(s, a, b, pair_methods, train_frames)
        rows = {**subsets["all"], **carried_rows.get(key, {})}
        pairs[key] = {"cams": [s.views[a], s.views[b]], "angle_deg": rows["shipped cross"]["pair_angle_deg"],
                      "methods": rows, "held_out": subsets["held_out"], "trained": subsets["trained"]}
        for src in source_models():
            if adapted_name(src) in subsets["all"]:
                adaptation[f"{key} ({src})"] = adaptation_record(run_log(adapted[(src, a, b)]), rows,
                                                                 subsets["held_out"], src)
        print(f"pair {key}: " + ", ".join(f"{m} {r['mono_m']:.1f}/{r['dual_m_paper_r']:.1f}" for m, r in rows.items()),
              flush=True)
    return pairs, adaptation


def score_side_sets(adapted: dict[tuple[str, int, int], Path], synth_limit: int) -> tuple[dict, dict]:
    """The starting models and the adapted distillations on the STB pair and the synthetic
    test splits. Returns (stb, synthetic)."""
    scored = {method_name(k): p for k, p in source_models().items()}
    scored.update({adapted_name(src) + f" ({a}-{b})": p for (src, a, b), p in adapted.items() if src not in SHIPPED})
    stb = {m: stb_row(p) for m, p in scored.items()}
    synthetic = {f"{Path(r).name}/{sp}": {m: synthetic_row(p, r, sp, synth_limit) for m, p in scored.items()}
                 for r, sp in synthetic_splits(synth_limit)}
    return stb, synthetic


def evaluate_all(train_frames: tuple[int, int] = TRAIN_FRAMES, synth_limit: int = 400) -> int:
    """The tables: every method on the capture, per camera and per pair, their means, the
    distillations, STB and synthetic; writes bench/results/real.json and docs/results/real_pairs.md."""
    t0 = time.perf_counter()
    machine_start = machine()
    capture, ref, s = load_capture_set()
    print(f"reference: {ref.summary()['frames_valid']} frames, reprojection median "
          f"{ref.summary()['reprojection_px_median']:.1f} px; crops cut ({time.perf_counter() - t0:.0f} s)", flush=True)
    distillations = checked_distillations(train_frames)
    methods = predict_methods(capture, s, train_frames, t0)
    cameras = camera_table(s, methods)
    adapted = adapted_runs()
    previous = json.loads(REPORT.read_text()) if REPORT.is_file() else {}
    pairs, adaptation = score_pairs(s, methods, adapted, train_frames, previous)
    sources = list(source_models())
    mean, mean_held_out, mean_trained = (mean_over_pairs(pairs, part, sources)
                                         for part in ("methods", "held_out", "trained"))
    with_images = np.unique(np.concatenate(list(s.frames.values())))
    frames_count = {sub: int(len(v)) for sub, v in frames_subsets(train_frames, with_images).items()}
    print(f"STB and synthetic ({time.perf_counter() - t0:.0f} s)", flush=True)
    stb, synthetic = score_side_sets(adapted, synth_limit)
    names = {"MediaPipe (world)": MEDIAPIPE, "MediaPipe (fused 4 views)": MEDIAPIPE,
             **{method_name(k): str(Path(v).relative_to(ROOT)) for k, v in source_models().items()}}
    report = {"machine": machine_start, "caveat": CAVEAT, "distill_caveat": DISTILL_CAVEAT, "reference": ref.summary(),
              "capture": str(capture.path), "images": str(images_dir()), "box_margin": 1.375,
              "methods": names, "train_frames": list(train_frames), "frames_in_subsets": frames_count,
              "cameras": cameras, "pairs": pairs, "mean": mean, "mean_held_out": mean_held_out,
              "mean_trained": mean_trained, "adaptation": adaptation, "distillations": distillations,
              "stb": stb, "synthetic": synthetic, "synthetic_limit": synth_limit,
              "commands": commands(distillations, adaptation, train_frames, synth_limit),
              "machine_end": machine(), "seconds": time.perf_counter() - t0}
    print(markdown(report))
    write_json("real.json", report)
    write_page(DOC, markdown(report))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd")
    ad = sub.add_parser("adapt", help="S2DHand on the real unlabeled pairs, resumable")
    ad.add_argument("--pairs", nargs="+", type=parse_pair, default=list(PAIRS))
    ad.add_argument("--model", default="cross",
                    help="real (the shipped model, what a job adapts), cross, indomain or a distillation under "
                         "runs/real (distill_*)")
    ad.add_argument("--epochs", type=int, default=3)
    ad.add_argument("--batch-size", type=int, default=16)
    ad.add_argument("--loss-readout", type=float, nargs="+", default=[0.0],
                    help="adapt's read-out loss weight(s); each one its own runs, compared in one table")
    p.add_argument("--train-frames", type=int, nargs=2, default=list(TRAIN_FRAMES),
                   help="the distillations' training block [first, end); the other frames are the held-out ones")
    p.add_argument("--synthetic-limit", type=int, default=400,
                   help="crops of each synthetic test split scored per model (0: none)")
    a = p.parse_args(argv)
    if a.cmd == "adapt":
        runs = {w: adapt_pairs(a.pairs, a.model, a.epochs, a.batch_size, w) for w in a.loss_readout}
        command = (".venv/bin/python -m bench.bench_real adapt --model " + a.model + " --pairs "
                   + " ".join(f"{x}-{y}" for x, y in a.pairs) + " --loss-readout "
                   + " ".join(f"{w:g}" for w in a.loss_readout) + f" --epochs {a.epochs} --batch-size {a.batch_size}")
        score_adaptations(a.model, runs, tuple(a.train_frames), command)
        return 0
    return evaluate_all(tuple(a.train_frames), a.synthetic_limit)


if __name__ == "__main__":
    raise SystemExit(main())
