"""Real cameras, real images: Mono-M / Dual-M per camera and per pair of the capture in
../shared/data/real_pairs (+ multiview_real), against 3D joints triangulated from
MediaPipe's 2D over the four calibrated cameras (adapter.data.real_pairs).

    # 1. S2DHand on the real unlabeled pairs (resumable; each pair one `python -m adapter adapt`)
    python bench/bench_real.py adapt --pairs 0-2 1-3 2-3 --epochs 3 --batch-size 16
    # 2. the tables: shipped models, MediaPipe, and every adapted model found in runs/real
    python bench/bench_real.py

CAVEAT, printed beside every table: the reference is MediaPipe's own 2D triangulated, so it
flatters MediaPipe (its 2D errors are in the reference; its 3D is scored against a shape
built from its own 2D). Its global scale is not observable (the capture gives rotations,
not translations): the median wrist -> middle-MCP bone is set to 80 mm, which scales every
method's error alike. Adaptation and evaluation use the same 100 frames (the images there
are): S2DHand is transductive by design and reads no label or reference; the crops are cut
around MediaPipe's 2D boxes (a detector's output) for every method alike.

Writes bench/results/real.json and docs/results/real_pairs.md.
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

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script: make the repo's packages importable
    sys.path.insert(0, str(ROOT))

from bench.common import machine, write_json  # noqa: E402

PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
SHIPPED = {"cross": "models/pretrained/detnet_light.pt", "indomain": "models/pretrained/detnet_light_indomain.pt"}
DATA_DIR = ROOT / "data" / "real_pairs"  # the exported folders of pairs (git-ignored)
RUNS_DIR = ROOT / "runs" / "real"  # adaptation runs (git-ignored)
DOC = ROOT / "docs" / "results" / "real_pairs.md"
CAVEAT = ("Reference: MediaPipe's own 2D landmarks triangulated over the 4 calibrated cameras; it "
          "flatters MediaPipe (its 2D errors are built into the reference). Scale set by a median "
          "0->9 bone of 80 mm (not observable); same 100 frames for adaptation and evaluation "
          "(transductive, no label read).")


def parse_pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a pair is A-B with camera indices 0-3, got {text!r}") from None
    if (a, b) not in PAIRS:
        raise argparse.ArgumentTypeError(f"pair {text!r} is not one of {['%d-%d' % p for p in PAIRS]}")
    return a, b


def pair_folder(a: int, b: int) -> Path:
    return DATA_DIR / f"pair_{a}_{b}"


def run_dir(model: str, a: int, b: int) -> Path:
    return RUNS_DIR / f"{model}_{a}_{b}"


# --------------------------------------------------------------------- adaptation


def adapt_pairs(pairs: list[tuple[int, int]], model: str, epochs: int, batch_size: int) -> None:
    """Export each pair's crops (detector boxes, no label) to a folder of pairs and run
    `python -m adapter adapt` on it, fp32, resumable (--resume); finished runs are kept."""
    from adapter.data.real_pairs import RealPairDataset, export_pair_folder, load_capture

    capture = load_capture()
    for a, b in pairs:
        folder = export_pair_folder(RealPairDataset(a, b, capture=capture), pair_folder(a, b))
        out = run_dir(model, a, b)
        if (out / "adapted.pt").is_file():
            print(f"pair {a}-{b}: {out / 'adapted.pt'} exists, kept")
            continue
        cmd = [sys.executable, "-m", "adapter", "adapt", "--checkpoint", SHIPPED[model],
               "--data", str(folder.relative_to(ROOT)), "--out", str(out.relative_to(ROOT)),
               "--epochs", str(epochs), "--batch-size", str(batch_size), "--no-bf16", "--resume"]
        print("+", " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}).returncode
        if rc:
            raise SystemExit(f"adaptation of pair {a}-{b} ended with {rc}; rerun to resume from {out}/last.pt")
        print(f"pair {a}-{b}: adapted in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd")
    ad = sub.add_parser("adapt", help="S2DHand on the real unlabeled pairs, resumable")
    ad.add_argument("--pairs", nargs="+", type=parse_pair, default=list(PAIRS))
    ad.add_argument("--model", choices=sorted(SHIPPED), default="cross")
    ad.add_argument("--epochs", type=int, default=3)
    ad.add_argument("--batch-size", type=int, default=16)
    a = p.parse_args(argv)
    if a.cmd == "adapt":
        adapt_pairs(a.pairs, a.model, a.epochs, a.batch_size)
        return 0
    return evaluate_all()


if __name__ == "__main__":
    raise SystemExit(main())
