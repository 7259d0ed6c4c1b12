"""Benchmark of the synthetic data generator: speed on N cores and occlusion per camera.

    .venv/bin/python -m bench.bench_datagen                 # 2 workers, 200 source + 2 x 100 frames
    .venv/bin/python -m bench.bench_datagen --source 400 --frames 200 --workers 2

Speed is measured on a small count and extrapolated (linearly; the generator has no
per-set cost beyond the worker start-up, which the measurement includes) to the full
sets: 20k source crops plus 4 cameras x 2k headset frames (the goal: at most 15 minutes on
2 cores), and both rigs. Occlusion is read from the generated labels: per camera, the
share of joints hidden by the hand surface ("occluded"), outside the crop, and not
visible at all; per camera pair, the share of joints visible in both views and the rig's
relative rotation angle. Prints a table and writes bench/results/datagen.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from adapter.data.rig import load_rig
from adapter.data.synth import GENERATOR_VERSION, Config, generate
from handpose.geometry import rotation_angle

REPO = Path(__file__).resolve().parents[1]

FULL_SOURCE = 20000
FULL_FRAMES = 2000


def _run(cfg: Config) -> tuple[float, int]:
    t0 = time.perf_counter()
    meta = generate(cfg, progress=False)
    elapsed = time.perf_counter() - t0
    return elapsed, sum(s["crops"] for s in meta["splits"].values())


def occlusion_table(root: Path, rig) -> dict:
    with np.load(root / "adapt" / "annotations.npz") as z:
        a = {k: z[k] for k in ("camera", "frame", "uv", "visible", "occluded")}
    in_crop = np.all((a["uv"] >= -0.5) & (a["uv"] <= 127.5), -1)
    per_cam = {}
    for cam in rig.names:
        m = a["camera"] == cam
        per_cam[cam] = {"occluded": float(a["occluded"][m].mean()),
                        "out_of_crop": float((~in_crop[m]).mean()),
                        "not_visible": float((~a["visible"][m]).mean()),
                        "crops": int(m.sum())}
    pairs = {}
    frames = np.unique(a["frame"])
    vis = {cam: np.stack([a["visible"][(a["camera"] == cam) & (a["frame"] == f)][0]
                          for f in frames]) for cam in rig.names}
    for i, c1 in enumerate(rig.names):
        for c2 in rig.names[i + 1:]:
            pairs[f"{c1}/{c2}"] = {
                "rotation_deg": float(rotation_angle(rig.relative_rotation(c1, c2))),
                "visible_in_both": float((vis[c1] & vis[c2]).mean()),
                "visible_in_either": float((vis[c1] | vis[c2]).mean()),
            }
    return {"cameras": per_cam, "pairs": pairs, "frames": int(len(frames))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--source", type=int, default=200, help="source crops to time")
    p.add_argument("--frames", type=int, default=100, help="headset frames per rig")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "datagen.json"))
    args = p.parse_args(argv)

    results = {"generator_version": GENERATOR_VERSION, "workers": args.workers,
               "cpu_count": os.cpu_count(), "platform": platform.platform(),
               "measured": {}, "occlusion": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = Config(domain="source", out=tmp / "source", seed=args.seed,
                     splits={"train": args.source, "test": 0}, left_fraction=0.5,
                     workers=args.workers)
        el, n = _run(cfg)
        results["measured"]["source"] = {"crops": n, "seconds": el, "crops_per_s": n / el}
        for rig_file in ("headset1.json", "headset2.json"):
            rig = load_rig(REPO / "rigs" / rig_file)
            cfg = Config(domain="headset", out=tmp / rig.name, seed=args.seed, rig=rig.spec,
                         splits={"adapt": args.frames, "test": 0, "train": 0},
                         workers=args.workers)
            el, n = _run(cfg)
            results["measured"][rig.name] = {"frames": args.frames, "crops": n, "seconds": el,
                                             "crops_per_s": n / el}
            results["occlusion"][rig.name] = occlusion_table(tmp / rig.name, rig)

    m = results["measured"]
    src_s = FULL_SOURCE / m["source"]["crops_per_s"]
    h1_s = FULL_FRAMES * 4 / m["headset1"]["crops_per_s"]
    h2_s = FULL_FRAMES * 4 / m["headset2"]["crops_per_s"]
    results["extrapolated"] = {
        "source_20k_s": src_s, "headset1_2k_frames_s": h1_s, "headset2_2k_frames_s": h2_s,
        "goal_source_20k_plus_one_rig_2k_frames_min": (src_s + h1_s) / 60,
        "source_plus_both_rigs_min": (src_s + h1_s + h2_s) / 60,
        "goal_min": 15.0,
        "note": "linear extrapolation from the measured counts above",
    }

    print(f"generator {GENERATOR_VERSION}, {args.workers} workers, {os.cpu_count()} cores")
    print(f"{'set':10s} {'crops':>6s} {'seconds':>8s} {'crops/s':>8s}")
    for name, r in m.items():
        print(f"{name:10s} {r['crops']:6d} {r['seconds']:8.1f} {r['crops_per_s']:8.1f}")
    e = results["extrapolated"]
    print(f"extrapolated: source 20k {src_s / 60:.1f} min, headset1 4x2k {h1_s / 60:.1f} min, "
          f"headset2 4x2k {h2_s / 60:.1f} min")
    print(f"  goal (20k source + 4 x 2k headset frames): "
          f"{e['goal_source_20k_plus_one_rig_2k_frames_min']:.1f} min (target <= 15); "
          f"with both rigs {e['source_plus_both_rigs_min']:.1f} min")
    for rig_name, occ in results["occlusion"].items():
        print(f"\n{rig_name}: joints per camera ({occ['frames']} frames)")
        print(f"  {'camera':14s} {'occluded':>9s} {'out_crop':>9s} {'not_vis':>9s}")
        for cam, r in occ["cameras"].items():
            print(f"  {cam:14s} {100 * r['occluded']:8.1f}% {100 * r['out_of_crop']:8.1f}% "
                  f"{100 * r['not_visible']:8.1f}%")
        print(f"  {'pair':28s} {'R deg':>6s} {'vis both':>9s} {'either':>7s}")
        for pair, r in occ["pairs"].items():
            print(f"  {pair:28s} {r['rotation_deg']:6.1f} {100 * r['visible_in_both']:8.1f}% "
                  f"{100 * r['visible_in_either']:6.1f}%")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
