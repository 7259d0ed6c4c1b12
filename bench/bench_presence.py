"""Which statistic of a model's outputs tells a hand crop from a background crop.

    .venv/bin/python -m bench.bench_presence                         # the shipped bundle, every 2nd capture frame
    .venv/bin/python -m bench.bench_presence --every 1 --heatmaps    # every frame; heatmap mass (torch) too

The crops are the export's (adapter.presence: the real capture where ../shared has it, the
STB pair, synthetic renders and the generator's backgrounds, blank crops), in the export's
two folds. For each candidate statistic the threshold is picked on the calibration fold
(handpose.presence.pick_threshold: the best min(hand found, background rejected)); the rates
are then read on the held-out fold, per source. Candidates read from the bundle's graph
outputs (what the service has): the mean / median / max heatmap maximum, the mean bone
length in bone units, and the served one, both logs combined by a logistic fit
(handpose.presence). With --heatmaps, also the mean heatmap mass (sum of each joint's
sigmoid heatmap), which the graph does not output (torch on the bundle's checkpoint).
Prints a table, writes bench/results/presence.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from adapter.presence import CALIBRATION, REAL_SOURCES, PresenceCrops, default_presence_crops, graph_outputs
from bench.common import machine, print_table, write_json
from handpose.presence import fit_presence, pick_threshold, presence_features, presence_rates


def _rates(q: np.ndarray, crops: PresenceCrops, t: float) -> dict:
    held = crops.fold != CALIBRATION
    real = np.isin(crops.source, REAL_SOURCES)
    out = {"threshold": float(t)}
    for name, sel in (("real", real), ("capture", crops.source == "capture"), ("stb", crops.source == "stb"),
                      ("synthetic", crops.source == "synthetic"), ("blank", crops.source == "blank")):
        r = presence_rates(q[held & sel & crops.hand], q[held & sel & ~crops.hand], t)
        out[f"{name}_hand_found"], out[f"{name}_bg_rejected"] = r["hand_found"], r["background_rejected"]
        out[f"{name}_n"] = (r["hand"], r["background"])
    cal = ~held
    c = presence_rates(q[cal & crops.hand], q[cal & ~crops.hand], t)
    out["calibration_min"] = min(c["hand_found"], c["background_rejected"])
    return out


def _fitted(features: np.ndarray, crops: PresenceCrops) -> np.ndarray:
    cal = crops.fold == CALIBRATION
    w, b = fit_presence(features[cal & crops.hand], features[cal & ~crops.hand])
    return features @ np.asarray(w) + b


def heatmap_mass(checkpoint: Path, crops: PresenceCrops) -> np.ndarray:
    """(N,) mean over joints of each sigmoid heatmap's sum, torch on the bundle's checkpoint."""
    import torch

    from adapter.checkpoint import load_checkpoint
    from handpose.crop import normalise_image

    model, _ = load_checkpoint(checkpoint)
    model.eval()
    x = np.stack([normalise_image(c[:, ::-1] if m else c) for c, m in zip(crops.crops, crops.mirrored)])
    out = []
    with torch.no_grad():
        for s in range(0, len(x), 32):
            out.append(model(torch.from_numpy(x[s:s + 32].astype(np.float32)))
                       .heatmaps.flatten(2).sum(-1).mean(-1).numpy())
    return np.concatenate(out).astype(np.float64)


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    from adapter.paths import BUNDLES_DIR

    p = argparse.ArgumentParser(prog=".venv/bin/python -m bench.bench_presence", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", type=Path, default=None, help="bundle folder (default: models/bundles/DEFAULT's)")
    p.add_argument("--every", type=int, default=2, help="every Nth frame of the real capture")
    p.add_argument("--heatmaps", action="store_true", help="also the heatmap mass (torch on the checkpoint)")
    p.add_argument("--out", default="presence.json")
    a = p.parse_args(argv)
    bundle = a.bundle or BUNDLES_DIR / (BUNDLES_DIR / "DEFAULT").read_text().strip()
    crops = default_presence_crops(capture_every=max(1, a.every))
    session = ort.InferenceSession(str(bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    conf, joints = graph_outputs(session, crops)
    feats = presence_features(conf, joints)
    cands = {"mean confidence": conf.mean(-1), "median confidence": np.median(conf, -1),
             "max confidence": conf.max(-1), "mean bone length": feats[:, 1],
             "served: log conf + log bone (fit)": _fitted(feats, crops)}
    if a.heatmaps:
        mass = np.log(heatmap_mass(bundle / "checkpoint.pt", crops))
        cands["heatmap mass (not a graph output)"] = mass
        cands["log mass + log conf + log bone (fit)"] = _fitted(np.c_[mass, feats], crops)
    rows = []
    for name, q in cands.items():
        cal = crops.fold == CALIBRATION
        t = pick_threshold(q[cal & crops.hand], q[cal & ~crops.hand])
        rows.append({"statistic": name, **_rates(q, crops, t)})
    n = {k: rows[0][k] for k in rows[0] if k.endswith("_n")}
    print(f"{bundle.name}: {len(crops)} crops; held-out (hand, background) crops: "
          + ", ".join(f"{k[:-2]} {v}" for k, v in n.items()))
    print_table(rows, [("statistic", "statistic".ljust(36), "<36"), ("calibration_min", "cal min", ".3f"),
                       ("real_hand_found", "real hand", ".3f"), ("real_bg_rejected", "real bg", ".3f"),
                       ("capture_bg_rejected", "capture bg", ".3f"), ("stb_bg_rejected", "stb bg", ".3f"),
                       ("synthetic_hand_found", "synth hand", ".3f"), ("synthetic_bg_rejected", "synth bg", ".3f"),
                       ("blank_bg_rejected", "blank", ".3f")])
    write_json(a.out, {"machine": machine(), "bundle": bundle.name, "capture_every": a.every,
                       "crops": int(len(crops)), "sources": sorted({str(s) for s in crops.source}),
                       "held_out_counts": {k[:-2]: list(v) for k, v in n.items()},
                       "rows": [{k: v for k, v in r.items() if not k.endswith("_n")} for r in rows]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
