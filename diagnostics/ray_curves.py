"""Learning curves of the ray-frame fine-tunings (issue 18): Mono-M, Dual-M, the paper's
initial R error and the median orientation error on the headset test splits, against the
fine-tuning samples, read from the rows crop_ray.py wrote (docs/results/crop_ray.json;
no model is run here).

    .venv/bin/python -m diagnostics.ray_curves \
        --curve in "in:0" "in, ray-trained:6400" "in, ray-trained + 300 steps:16000" \
                   "in, ray-trained + 500 steps:22400" \
        --curve "in, camera targets (control)" "in:0" "in, camera-trained (control):6400" \
        --curve cross "cross:0" "cross, ray-trained:6400" "cross, ray-trained + 400 steps:19200"

Each point is `row name:samples` (steps x 32). Writes docs/results/ray_curves.md, .json, .png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from adapter.paths import REPO_ROOT as ROOT

METRICS = (("mono_m", "Mono-M (mm)"), ("dual_m", "Dual-M (mm)"), ("r_error_deg", "initial R error (°)"),
           ("orientation_median_deg", "orientation median (°)"))


def curves(results: dict, specs: dict[str, list[str]]) -> dict:
    """{curve: [{"row", "samples", "<headset>": {metric: value}}]} from crop_ray.json's results,
    every figure read in the ray frame."""
    out = {}
    for curve, points in specs.items():
        rows = []
        for point in points:
            name, samples = point.rsplit(":", 1)
            if name not in results:
                raise SystemExit(f"error: no row {name!r} in crop_ray.json (rows: {', '.join(results)})")
            entry = {"row": name, "samples": int(samples)}
            for headset, r in results[name].items():
                if "ray" in r and headset != "real":
                    entry[headset] = {m: float(r["ray"][m]) for m, _ in METRICS}
            rows.append(entry)
        out[curve] = rows
    return out


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--curve", nargs="+", action="append", required=True, metavar="NAME POINT",
                   help="a curve's name, then its points 'row name:samples'")
    p.add_argument("--results", type=Path, default=ROOT / "docs/results/crop_ray.json")
    p.add_argument("--out", type=Path, default=ROOT / "docs/results/ray_curves")
    a = p.parse_args()
    data = curves(json.loads(a.results.read_text())["results"], {c[0]: c[1:] for c in a.curve})

    lines = ["# Ray-frame fine-tuning: learning curves", "",
             "Written by `python -m diagnostics.ray_curves` from the rows of [crop_ray.md](crop_ray.md) "
             "(every figure read in the ray frame; headset test splits, h1 / h2).", "",
             "| curve | model | fine-tuning samples | " + " | ".join(t for _, t in METRICS) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in METRICS) + " |"]
    for curve, rows in data.items():
        for r in rows:
            hs = [h for h in ("h1", "h2") if h in r]
            lines.append(f"| {curve} | {r['row']} | {r['samples']} | " +
                         " | ".join(" / ".join(f"{r[h][m]:.1f}" for h in hs) for m, _ in METRICS) + " |")
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n\n![curves](ray_curves.png)\n")
    a.out.with_suffix(".json").write_text(json.dumps(data, indent=1) + "\n")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.4))
    for ax, (m, title) in zip(axes, METRICS):
        for curve, rows in data.items():
            for h, style in (("h1", "-o"), ("h2", "--s")):
                pts = [(r["samples"], r[h][m]) for r in rows if h in r]
                if pts:
                    ax.plot(*zip(*pts), style, label=f"{curve} {h}", markersize=4)
        ax.set_title(title)
        ax.set_xlabel("fine-tuning samples")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out.with_suffix(".png"), dpi=110)
    print("\n".join(lines))
    print(f"wrote {a.out.with_suffix('.md')}, .json, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
