"""Does the label-free check (adapter/check.py) agree with the labelled Mono-M / Dual-M?

    .venv/bin/python -m bench.bench_check [--data data/h2_tiny] [--cams top_left top_right]

On a synthetic headset set's test split (labels read only for the metrics), every candidate
(a network and its R) is compared with the fair baseline (the pre-trained network, R
re-initialised on the adapt split's pairs): the check's decision, and whether the candidate
is truly better (lower Dual-M). Candidates: models adapted on the cell's own pairs (the
Table 2 cells' checkpoints under runs/ where they exist, else tiny adaptations made here and
kept under --work), the in-domain fine-tuned network with its own R0, and known-worse ones:
a model adapted on the wrong camera pair (its R belongs to another layout), an adapted
network with its R turned by 30°, the pre-trained network with R = identity (the shipped
bundle's R). Prints the table and the confusion (accepted worse / rejected better), writes
bench/results/check.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import machine, print_table, write_json

ROOT = Path(__file__).resolve().parent.parent

PRETRAINED = ROOT / "models" / "pretrained" / "detnet_light.pt"
INDOMAIN = ROOT / "models" / "pretrained" / "detnet_light_indomain.pt"


def tiny_adapt(data: str, cams: tuple[str, str], out: Path, limit: int, batch: int) -> Path:
    """A tiny fp32 adaptation of the pre-trained model (kept: rerunning reuses it)."""
    from adapter.adapt import AdaptConfig, adapt

    if not (out / "adapted.pt").exists():
        adapt(AdaptConfig(checkpoint=str(PRETRAINED), data=data, cams=cams, out=str(out), epochs=1,
                          batch_size=batch, limit=limit, n_init=limit, precision="fp32"), resume=True)
    return out / "adapted.pt"


def main(argv: list[str] | None = None) -> int:
    import torch

    from adapter.adapt import load_pairs
    from adapter.check import CheckRule, decide, label_free_figures, predict_views
    from adapter.checkpoint import load_checkpoint
    from adapter.data.datasets import PairDataset, camera_pairs
    from adapter.teacher import initial_rotation_from
    from handpose.crop import crop_to_full
    from handpose.geometry import axis_angle_to_matrix
    from handpose.metrics import dual_m, mono_m

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "data" / "h2_tiny"))
    ap.add_argument("--cams", nargs=2, default=["top_left", "top_right"])
    ap.add_argument("--work", type=Path, default=ROOT / "data" / "bench_check")
    ap.add_argument("--limit", type=int, default=16, help="pairs of each tiny adaptation")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--adapted", type=Path, nargs="*", default=[], help="more checkpoints adapted on the cell")
    a = ap.parse_args(argv)
    info, t0 = machine(), time.perf_counter()
    cams = tuple(a.cams)
    wrong = next(p for p in camera_pairs(a.data) if set(p).isdisjoint(cams))
    # Candidates: (name, checkpoint, R source, truly worse by construction?)
    runs = sorted((ROOT / "runs").glob(f"*{cams[0]}*{cams[1]}*/adapted.pt")) if (ROOT / "runs").is_dir() else []
    own = list(a.adapted) + runs or [tiny_adapt(a.data, cams, a.work / "own", a.limit, a.batch)]
    wrong_ckpt = tiny_adapt(a.data, wrong, a.work / "wrong_pair", a.limit, a.batch)

    ds = PairDataset(a.data, "test", *cams, labels=True)
    items = [ds[i] for i in range(len(ds))]
    im = {k: torch.stack([torch.round((it["image" + k] + 0.5) * 255).to(torch.uint8) for it in items]) for k in "12"}
    gt1 = np.stack([it["joints1"].numpy() for it in items]).astype(np.float64)
    gt2 = np.stack([it["joints2"].numpy() for it in items]).astype(np.float64)
    aff = [np.stack([it[f"crop_affine{k}"].numpy() for it in items]).astype(np.float64) for k in "12"]
    intr = (items[0]["K1"].numpy().astype(np.float64), items[0]["K2"].numpy().astype(np.float64))
    adapt_pairs = load_pairs(a.data, "adapt", cams)

    def r0_of(ckpt: Path) -> np.ndarray:
        model, _ = load_checkpoint(ckpt)
        return initial_rotation_from(model, adapt_pairs, len(adapt_pairs), "fp32").double().numpy()

    def evaluate(ckpt: Path, r: np.ndarray) -> dict:
        model, payload = load_checkpoint(ckpt)
        v1, v2 = predict_views(model, im["1"], im["2"], float(payload.get("reference_bone_mm", 80.0)))
        figs = label_free_figures(v1, v2, r, (crop_to_full(v1.uv, aff[0]), crop_to_full(v2.uv, aff[1])), intr)
        figs["mono_m"] = mono_m(v1.joints, v2.joints, gt1, gt2)
        figs["dual_m"] = dual_m(v1.joints, v2.joints, gt1, gt2, r, v1.confidence, v2.confidence)
        return figs

    base_r = r0_of(PRETRAINED)
    baseline = evaluate(PRETRAINED, base_r)
    cands = []
    for ck in own:
        p = load_checkpoint(ck)[1]
        cands.append((f"adapted {ck.parent.name}", ck, np.asarray(p["rotation"], float), "adapted on the cell"))
    cands.append(("in-domain net, own R0", INDOMAIN, r0_of(INDOMAIN), "labelled fine-tune"))
    pw = load_checkpoint(wrong_ckpt)[1]
    cands.append((f"adapted on {wrong[0]}-{wrong[1]}", wrong_ckpt, np.asarray(pw["rotation"], float), "known worse"))
    p0 = load_checkpoint(own[0])[1]
    turned = axis_angle_to_matrix(np.array([1.0, 1.0, 0.0]) / np.sqrt(2), 30.0) @ np.asarray(p0["rotation"], float)
    cands.append(("adapted, R turned 30°", own[0], turned, "known worse"))
    cands.append(("pre-trained, R = identity", PRETRAINED, np.eye(3), "known worse"))
    rows, confusion = [], {"accepted_better": 0, "accepted_worse": 0, "rejected_better": 0, "rejected_worse": 0}
    for name, ck, r, kind in cands:
        f = evaluate(ck, r)
        accepted, reasons = decide(f, baseline, CheckRule())
        better = f["dual_m"] < baseline["dual_m"]
        confusion[f"{'accepted' if accepted else 'rejected'}_{'better' if better else 'worse'}"] += 1
        rows.append({"candidate": name, "kind": kind, "dual_m": f["dual_m"], "mono_m": f["mono_m"],
                     "dual_gain": baseline["dual_m"] - f["dual_m"], "agreement_mm": f["agreement_mm"],
                     "disagreement_deg": f["disagreement_deg"], "epipolar_px": f["epipolar_px"] or float("nan"),
                     "confidence": f["confidence"], "accepted": accepted, "truly_better": better,
                     "reasons": reasons})
    print(f"label-free check vs labels on {a.data} test split ({len(items)} pairs, {cams[0]}-{cams[1]}); "
          f"baseline (pre-trained, R0 on {len(adapt_pairs)} adapt pairs): Dual-M {baseline['dual_m']:.1f} mm, "
          f"Mono-M {baseline['mono_m']:.1f} mm, agreement {baseline['agreement_mm']:.1f} mm, "
          f"disagreement {baseline['disagreement_deg']:.1f}°, epipolar {baseline['epipolar_px']:.1f} px")
    print_table(rows, [("candidate", "candidate", ""), ("dual_m", "Dual-M", ".1f"), ("dual_gain", "gain mm", "+.2f"),
                       ("agreement_mm", "agree mm", ".1f"), ("disagreement_deg", "disagr deg", ".1f"),
                       ("epipolar_px", "epi px", ".1f"), ("confidence", "conf", ".3f"), ("accepted", "accepted", ""),
                       ("truly_better", "better", "")])
    print(f"confusion: {confusion}  (accepted worse and rejected better are the check's mistakes)")
    print("(other work shared the machine; tiny adaptations: see the note in bench/results/check.json)")
    write_json("check.json", {"machine": info, "seconds": time.perf_counter() - t0, "data": a.data, "cams": list(cams),
                              "pairs": len(items), "baseline": baseline, "candidates": rows, "confusion": confusion,
                              "note": "candidates adapted here are tiny (fp32, one epoch on --limit pairs); "
                                      "runs/ Table 2 checkpoints are used where present"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
