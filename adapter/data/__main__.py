"""Command line of the data package (docs/data.md).

    python -m adapter.data synth --domain headset --rig rigs/headset1.json --frames 2000 --out data/h1
    python -m adapter.data synth --domain source --count 20000 --out data/source
    python -m adapter.data sheet --root data/h1 --split test --out docs/contact_headset.png

Exit codes: 0 success, 1 a data or rig error (message on stderr), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adapter.data",
                                description="Synthetic dual-view hand data: generate, inspect.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="render a synthetic data set to disk")
    s.add_argument("--domain", choices=("headset", "source"), required=True)
    s.add_argument("--rig", help="rig JSON (headset domain), e.g. rigs/headset1.json")
    s.add_argument("--frames", type=int, help="headset: synchronised frames (all splits)")
    s.add_argument("--count", type=int, help="source: crops (all splits)")
    s.add_argument("--out", required=True, help="output folder (created)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--test-frac", type=float, default=None,
                   help="share of the test split (default 0.2 headset, 0.05 source)")
    s.add_argument("--train-frac", type=float, default=None,
                   help="headset: share of the labelled single-view train split (default "
                        "0.2); the rest is the unlabelled adapt split")
    s.add_argument("--left-frac", type=float, default=None,
                   help="share of left hands (default 0 headset, 0.5 source)")
    s.add_argument("--stb-frac", type=float, default=0.5,
                   help="share of poses taken from the real STB articulations (default 0.5)")
    s.add_argument("--object-prob", type=float, default=None,
                   help="probability of an occluding object (default 0.2 headset, 0.15 source)")
    s.add_argument("--color", choices=("gray", "rgb"), default=None,
                   help="image colour (default: gray for headset, rgb for source); gray "
                        "crops are stored as single-channel PNGs, loaded as 3 channels")
    s.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    s.add_argument("--force", action="store_true", help="replace an existing data set")
    s.add_argument("--quiet", action="store_true", help="no progress bar")

    c = sub.add_parser("sheet", help="write a contact sheet PNG of a generated split")
    c.add_argument("--root", required=True, help="data set folder (holding meta.json)")
    c.add_argument("--split", default="test")
    c.add_argument("--out", required=True, help="PNG to write")
    c.add_argument("--count", type=int, default=24)
    c.add_argument("--cols", type=int, default=6)
    c.add_argument("--scale", type=float, default=1.5)
    c.add_argument("--start", type=int, default=0, help="first sample (or frame) shown")
    c.add_argument("--by-camera", action="store_true",
                   help="one frame per row, its cameras side by side")
    c.add_argument("--rows", type=int, default=4, help="frames shown with --by-camera")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from adapter.errors import RigError

    try:
        if args.command == "synth":
            from .synth import main_synth

            return main_synth(args)
        from .sheet import main_sheet

        return main_sheet(args)
    except (RigError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
