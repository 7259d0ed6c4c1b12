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

from bench.common import machine, write_json  # noqa: E402

PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
SHIPPED = {"real": "models/pretrained/detnet_light_real.pt", "cross": "models/pretrained/detnet_light.pt",
           "indomain": "models/pretrained/detnet_light_indomain.pt"}
DATA_DIR = ROOT / "data" / "real_pairs"  # the exported folders of pairs (git-ignored)
RUNS_DIR = ROOT / "runs" / "real"  # adaptation runs (git-ignored)
DOC = ROOT / "docs" / "results" / "real_pairs.md"
CAVEAT = ("Reference: MediaPipe's own 2D landmarks triangulated over the 4 calibrated cameras; it "
          "flatters MediaPipe (its 2D errors are built into the reference). Scale set by a median "
          "0->9 bone of 80 mm (not observable); same 100 frames for adaptation and evaluation "
          "(transductive, no label read).")
DISTILL_CAVEAT = ("The distilled models learnt from MediaPipe's 2D (heatmaps) and 3D, and the reference "
                  "is MediaPipe's 2D triangulated: they are flattered by it as MediaPipe is, most on "
                  "the frames they were trained on; the held-out frames never entered training "
                  "(neither images nor labels), STB below has independent labels.")
# Hand-written findings below this line of the doc are kept when the tables are regenerated.
NOTES_MARKER = "<!-- notes: kept by bench_real -->"
TRAIN_FRAMES = (0, 60)  # the distillation's default block; the rest of frames 0-99 is held out
SYNTH_TEST = ROOT / "data"  # headset test splits h1, h2 (or source/test), when generated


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


def run_dir(model: str, a: int, b: int, loss_readout: float = 0.0) -> Path:
    """runs/real/MODEL_A_B; with a read-out loss weight W, MODEL_readoutW_A_B (not picked up by
    the tables, which show the adapt command's defaults)."""
    tag = f"_readout{loss_readout:g}" if loss_readout else ""
    return RUNS_DIR / f"{model}{tag}_{a}_{b}"


def distilled_models() -> dict[str, Path]:
    """Finished distillations under runs/real: folder name (distill_*) -> its checkpoint."""
    return {d.name: d / "detnet_light.pt" for d in sorted(RUNS_DIR.glob("distill*"))
            if (d / "detnet_light.pt").is_file() and (d / "distill.json").is_file()}


def source_models() -> dict[str, Path]:
    """Every model S2DHand may start from here: the shipped ones and the distilled ones."""
    return {**{k: ROOT / v for k, v in SHIPPED.items()}, **distilled_models()}


def method_name(model: str) -> str:
    return f"shipped {model}" if model in SHIPPED else f"distilled {model.removeprefix('distill_')}"


def adapted_name(model: str) -> str:
    return f"adapted {model}" if model in SHIPPED else f"{method_name(model)} + adapted"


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
    pairs: Mono-M and Dual-M (the paper's initial R) in mm, on the held-out frames (outside
    the distillation's `train_frames`) and on all frames; `runs` maps each read-out loss
    weight to its pairs' adapted.pt. Prints the table; writes bench/results/real_adapt.json."""
    from adapter.data.real_pairs import images_dir, load_capture, triangulated_reference

    from bench.common import print_table

    t0 = time.perf_counter()
    machine_start = machine()
    capture = load_capture()
    ref = triangulated_reference(capture)
    cams_frames, crops = capture_crops(capture, ref, images_dir())
    pairs = sorted({ab for per in runs.values() for ab in per})
    start = model_predictions(source_models()[model], capture, cams_frames, crops)
    rows = []
    for weight, per in [(None, {ab: source_models()[model] for ab in pairs})] + sorted(runs.items()):
        for (a, b), path in sorted(per.items()):
            pred = start if weight is None else model_predictions(
                path, capture, {a: cams_frames[a], b: cams_frames[b]}, crops)
            common = np.intersect1d(cams_frames[a], cams_frames[b])
            row = {"model": model if weight is None else f"adapted, loss_readout {weight:g}",
                   "loss_readout": weight, "pair": f"{a}-{b}"}
            if weight is not None:
                log = json.loads((path.parent / "log.json").read_text())
                row.update(epochs=log["config"]["epochs"], batch_size=log["config"]["batch_size"],
                           adapt_pairs=log["pairs"], minutes=log["adapt_seconds"] / 60.0)
            for sub in ("held_out", "all"):
                frames = _frames_subsets(train_frames, common)[sub]
                r = _pair_row(_select(pred["cams"][a], frames), _select(pred["cams"][b], frames),
                              ref.joints[a, frames], ref.joints[b, frames], capture.pair_rotation(a, b),
                              capture.K[a], capture.K[b], None)
                row[f"{sub}_mono_m"], row[f"{sub}_dual_m"] = r["mono_m"], r["dual_m_paper_r"]
            rows.append(row)
    keys = ("held_out_mono_m", "held_out_dual_m", "all_mono_m", "all_dual_m")
    means = []
    for name in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == name]
        better = sum(r["held_out_mono_m"] < s["held_out_mono_m"] for r in mine
                     for s in rows if s["loss_readout"] is None and s["pair"] == r["pair"])
        means.append({"model": name, "pairs": len(mine), "better_pairs": better,
                      **{k: float(np.mean([r[k] for r in mine])) for k in keys}})
    print(f"\nS2DHand from {model} ({source_models()[model].relative_to(ROOT)}), mean over pairs "
          f"{' '.join(f'{a}-{b}' for a, b in pairs)}; mm; held out: the frames outside the distillation's "
          f"{train_frames[0]}-{train_frames[1] - 1}; better: pairs whose held-out Mono-M the adaptation lowered")
    print_table(means, [("model", f"{'model':<28}", "<28"), ("pairs", "pairs", "d"), ("better_pairs", "better", "d"),
                        ("held_out_mono_m", "held-out Mono-M", ".2f"), ("held_out_dual_m", "held-out Dual-M", ".2f"),
                        ("all_mono_m", "all Mono-M", ".2f"), ("all_dual_m", "all Dual-M", ".2f")])
    report = {"machine": machine_start, "command": command, "caveat": CAVEAT, "source_model": model,
              "checkpoint": str(source_models()[model].relative_to(ROOT)), "train_frames": list(train_frames),
              "mean": means, "pairs": rows, "machine_end": machine(), "seconds": time.perf_counter() - t0}
    write_json("real_adapt.json", report)
    return report


# --------------------------------------------------------------------- evaluation


def model_predictions(path: str | Path, capture, cams_frames: dict[int, np.ndarray], crops: dict) -> dict:
    """One checkpoint on every camera's crops: {cam: dict(frames, joints (N, 21, 3) mm
    wrist-aligned, conf (N, 21), uv (N, 21, 2) full-image px)}, plus its learned R if any.
    Cached in runs/real/predictions/ by the checkpoint's and the crops' SHA-256."""
    import hashlib

    import torch

    from adapter.checkpoint import file_sha256, load_checkpoint
    from adapter.predict import predict_crops
    from handpose.crop import crop_to_full

    path = ROOT / path if not Path(path).is_absolute() else Path(path)
    h = hashlib.sha256(file_sha256(path).encode())
    for c in sorted(cams_frames):
        h.update(crops[c][0].tobytes())
    cache = RUNS_DIR / "predictions" / f"{h.hexdigest()[:20]}.npz"
    model, payload = load_checkpoint(path)
    r = payload.get("rotation")
    rotation = None if r is None else np.asarray(r, dtype=np.float64)
    if cache.is_file():
        with np.load(cache) as z:
            return {"cams": {c: {k: z[f"{c}_{k}"] for k in ("frames", "joints", "conf", "uv")} for c in cams_frames},
                    "rotation": rotation}
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    bone = float(payload.get("reference_bone_mm", 80.0))
    out = {}
    for c, frames in cams_frames.items():
        im, aff = crops[c]
        preds = [predict_crops(model, im[i:i + 64], bone_mm=bone) for i in range(0, len(im), 64)]
        joints = np.concatenate([q.joints for q in preds])
        conf = np.concatenate([q.confidence for q in preds])
        uv = crop_to_full(np.concatenate([q.uv for q in preds]), aff)
        out[c] = {"frames": frames, "joints": joints, "conf": conf, "uv": uv}
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **{f"{c}_{k}": v for c, d in out.items() for k, v in d.items()})
    return {"cams": out, "rotation": rotation}


def mediapipe_predictions(capture, cams_frames: dict[int, np.ndarray]) -> dict:
    """MediaPipe Hands' world landmarks (its 3D) and 2D landmarks on the same frames."""
    from adapter.data.real_pairs import mediapipe_world

    out = {}
    for c, frames in cams_frames.items():
        mf, world = mediapipe_world(capture.path, c)
        idx = np.searchsorted(mf, frames)
        if not np.array_equal(mf[np.minimum(idx, len(mf) - 1)], frames):
            raise ValueError(f"MediaPipe has no world landmarks for some frames of camera {c}")
        out[c] = {"frames": frames, "joints": world[idx], "conf": None, "uv": capture.uv[c, frames]}
    return {"cams": out, "rotation": None}


def _camera_row(pred: dict, gt: np.ndarray, k: np.ndarray) -> dict:
    """Mono of one camera, and the 2D error: the method's 2D joints (full-image px) against
    the reference projected into that camera (for MediaPipe, its reprojection error)."""
    from handpose.metrics import joint_errors, pck_auc

    err = joint_errors(pred["joints"], gt)
    proj = gt @ k.T
    err_2d = np.linalg.norm(pred["uv"] - proj[..., :2] / proj[..., 2:], axis=-1)
    return {"frames": int(len(gt)), "mono": float(err.mean()), "auc_20_50": pck_auc(err),
            "px_2d_median": float(np.median(err_2d)), "px_2d_mean": float(err_2d.mean())}


def _pair_row(p1: dict, p2: dict, g1: np.ndarray, g2: np.ndarray, r_calib: np.ndarray,
              k1: np.ndarray, k2: np.ndarray, r_learned: np.ndarray | None) -> dict:
    """Mono-M and Dual-M of one pair (common frames), with the paper's 3D-only initial R,
    with handpose.rotation.estimate_rotation (2D + intrinsics), with the calibration, and
    with the adapted model's learned R when it has one; R errors against the calibration."""
    from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
    from handpose.metrics import dual_m, joint_errors, mono_m
    from handpose.rotation import estimate_rotation

    j1, j2 = p1["joints"], p2["joints"]
    r_paper = mean_rotation(kabsch(wrist_align(j1), wrist_align(j2)))  # S2DHand's initialisation
    r_est, rep = estimate_rotation(j1, j2, p1["conf"], p2["conf"], p1["uv"], p2["uv"], k1, k2)
    row = {"frames": int(len(j1)), "mono_m": mono_m(j1, j2, g1, g2),
           "mono_view1": float(joint_errors(j1, g1).mean()), "mono_view2": float(joint_errors(j2, g2).mean()),
           "dual_m_paper_r": dual_m(j1, j2, g1, g2, r_paper),
           "dual_m_estimated_r": dual_m(j1, j2, g1, g2, r_est),
           "dual_m_calibrated_r": dual_m(j1, j2, g1, g2, r_calib),
           "r_paper_error_deg": float(rotation_angle(r_paper, r_calib)),
           "r_estimated_error_deg": float(rotation_angle(r_est, r_calib)),
           "r_estimate_method": rep.method, "r_estimate_ok": bool(rep.ok),
           "pair_angle_deg": float(rotation_angle(r_calib))}
    if r_learned is not None:
        row["dual_m_learned_r"] = dual_m(j1, j2, g1, g2, r_learned)
        row["r_learned_error_deg"] = float(rotation_angle(r_learned, r_calib))
    return row


def _select(pred: dict, frames: np.ndarray) -> dict:
    idx = np.searchsorted(pred["frames"], frames)
    return {k: (v if v is None or k == "frames" else v[idx]) for k, v in pred.items()} | {"frames": frames}


def adapted_runs() -> dict[tuple[str, int, int], Path]:
    """Finished adaptation runs under runs/real: (source model, a, b) -> adapted.pt."""
    found = {}
    for model in source_models():
        for a, b in PAIRS:
            path = run_dir(model, a, b) / "adapted.pt"
            if path.is_file():
                found[(model, a, b)] = path
    return found


def fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def markdown(report: dict) -> str:
    cams = report["cameras"]
    lines = ["# Real cameras, real images: Mono-M / Dual-M on the real 4-camera capture", "",
             "Generated by `.venv/bin/python -m bench.bench_real` (commands at the end). All errors in mm, wrist-aligned "
             "and scaled to the reference's 0->9 bone (handpose.metrics), the project's metric.", "",
             f"> **Caveat.** {CAVEAT}", "", "## Reference", ""]
    ref = report["reference"]
    lines += [f"- {ref['frames_valid']} of {ref['frames']} frames triangulated (every joint from >= 2 views); "
              f"{ref['mean_views_per_point']:.2f} views per point; reprojection error median "
              f"{ref['reprojection_px_median']:.1f} px, 90th percentile {ref['reprojection_px_p90']:.1f} px.",
              "- Camera centres (not in the capture's files) from MediaPipe's 2D with the calibrated rotations; "
              "worst view dropped while > 15 px.", "- Crops for every network: square boxes of 1.375x the extent "
              "of MediaPipe's 2D (the generator's margin range is 1.15-1.6), no mirroring (right hand). "
              "MediaPipe's boxes are a detector's output, not a label; no network sees a reference.",
              "- MediaPipe (world): MediaPipe Hands 0.10.21's world landmarks from the capture's npz, each camera "
              "and frame on its own; Dual-M fuses its two views like the networks' (plain average after R).",
              "- Adapted: `python -m adapter adapt` (main's CLI defaults: lr 5e-4, alpha 0.7, ABM + RGR, R "
              "momentum 0.999; here fp32, batch 16) of a shipped or distilled model (the row's name says which) on the pair's exported "
              "crops (view1/ view2/ folder, no label), initial R from all of the pair's frames; its learned R "
              "is the bundle's R.", "",
              "## Per camera: Mono (mean joint error of the camera's own prediction)", "",
              f"> {CAVEAT}", "", f"> {DISTILL_CAVEAT}", ""]
    methods = list(report["methods"])
    lines += ["Mono in mm; in brackets the median 2D error in px of the method's 2D joints against the reference "
              "reprojected into the camera (for MediaPipe its own reprojection error, small by construction).", "",
              "| camera | frames | " + " | ".join(methods) + " |", "| --- | --- |" + " --- |" * len(methods)]
    for c, row in cams.items():
        lines.append(f"| {c} | {row['frames']} | " + " | ".join(
            f"{fmt(row[m]['mono'])} ({fmt(row[m]['px_2d_median'])} px)" for m in methods) + " |")
    lines += ["", "## Per pair", "", f"> {CAVEAT}", "", f"> {DISTILL_CAVEAT}", "",
              "Dual-M with R from: the paper's 3D-only initialisation (per-frame Kabsch of the two views' "
              "predictions, chordal mean), `handpose.rotation.estimate_rotation` with the intrinsics (2D + 3D), "
              "the adapted model's learned R, and the calibration (an oracle, not available to a device). "
              "'adapted X' is model X after S2DHand on that pair's unlabeled crops.", "",
              "| pair | angle | frames | method | Mono-M | Dual-M paper R | Dual-M est. R | Dual-M learned R "
              "| Dual-M calib. R | R err paper | R err est. | R err learned |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key, rows in report["pairs"].items():
        for m, r in rows["methods"].items():
            mark = " †" if r.get("carried") else ""
            lines.append(f"| {key} | {rows['angle_deg']:.0f}° | {r['frames']} | {m}{mark} | {fmt(r['mono_m'])} | "
                         f"{fmt(r['dual_m_paper_r'])} | {fmt(r['dual_m_estimated_r'])} | "
                         f"{fmt(r.get('dual_m_learned_r'))} | {fmt(r['dual_m_calibrated_r'])} | "
                         f"{fmt(r['r_paper_error_deg'])}° | {fmt(r['r_estimated_error_deg'])}° | "
                         f"{fmt(r.get('r_learned_error_deg'))}{'°' if 'r_learned_error_deg' in r else ''} |")
    lines += ["", "## Mean over pairs", "", f"> {CAVEAT}", "", f"> {DISTILL_CAVEAT}", "",
              *_mean_table(report["mean"])]
    if any(r.get("carried") for p in report["pairs"].values() for r in p["methods"].values()):
        lines += ["", "† carried from the previous run's bench/results/real.json (its adapted.pt is no longer under "
                  "runs/real): all-frames figures only."]
    lines += _distill_markdown(report)
    if report["adaptation"]:
        lines += ["", "## What S2DHand's adaptation gains (starting model -> adapted, same pair, same frames)",
                  "", f"> {CAVEAT}", "", f"> {DISTILL_CAVEAT}", "",
                  "Minutes: the run's wall time on 2 cores shared with other work, fp32. Held-out: the frames outside "
                  "the distillation's training block (the adaptation itself saw every frame's images, unlabeled, "
                  "as S2DHand does). † carried from the previous run.", "",
                  "| pair (start) | epochs x steps (batch) | minutes | Mono-M | Dual-M paper R | Dual-M learned R "
                  "| R err initial -> learned | held-out Mono-M | held-out Dual-M paper R |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for key, g in report["adaptation"].items():
            held = (f"{g['held_out_mono_m_before']:.1f} -> {g['held_out_mono_m_after']:.1f} | "
                    f"{g['held_out_dual_m_before']:.1f} -> {g['held_out_dual_m_after']:.1f}"
                    if "held_out_mono_m_before" in g else "- | -")
            lines.append(f"| {key}{' †' if g.get('carried') else ''} | {g['epochs']} x {g['steps_per_epoch']} "
                         f"({g['batch_size']}) | "
                         f"{g['minutes']:.1f} | {g['mono_m_before']:.1f} -> {g['mono_m_after']:.1f} | "
                         f"{g['dual_m_before']:.1f} -> {g['dual_m_paper_r_after']:.1f} | "
                         f"{g['dual_m_before']:.1f} -> {fmt(g['dual_m_learned_r_after'])} | "
                         f"{g['r_error_before_deg']:.1f}° -> {fmt(g['r_error_learned_deg'])}° | {held} |")
    lines += ["", "## Commands", "", "```", *report["commands"], "```", "",
              f"Machine: {report['machine']['cpu']}, {report['machine']['cores']} cores shared with other work "
              f"(load {report['machine']['load_1min']} at the start, {report['machine_end']['load_1min']} at the end; "
              f"{report['machine']['date']}).", ""]
    return "\n".join(lines)


def _mean_table(means: dict) -> list[str]:
    lines = ["| method | pairs | Mono-M | Dual-M paper R | Dual-M est. R | Dual-M calib. R | R err paper | R err est. |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m, r in means.items():
        lines.append(f"| {m} | {r['pairs']} | {fmt(r['mono_m'])} | {fmt(r['dual_m_paper_r'])} | "
                     f"{fmt(r['dual_m_estimated_r'])} | {fmt(r['dual_m_calibrated_r'])} | "
                     f"{fmt(r['r_paper_error_deg'])}° | {fmt(r['r_estimated_error_deg'])}° |")
    return lines


def _distill_markdown(report: dict) -> list[str]:
    """The distillation section: labels per loss term, the runs, held-out / trained frames,
    STB, synthetic."""
    first, end = report["train_frames"]
    n = report["frames_in_subsets"]
    lines = ["", "## Distillation: MediaPipe Hands as a teacher on the unlabeled real crops (issue 20, 3(c))", "",
             f"> {CAVEAT}", "", f"> **{DISTILL_CAVEAT}**", "",
             "`python -m adapter distill` (adapter/distill.py) fine-tunes a model on the real crops of frames "
             f"{first}-{end - 1} ({n['trained']} frames with images; held out: the other {n['held_out']} "
             "with images, never opened by it), with adapter.pretrain's loop and loss, fp32. Which label feeds "
             "which term of the DetNet loss:", "",
             "- heatmap term (weight 100): Gaussians at MediaPipe's 2D image landmarks in the crop;",
             "- delta (bone directions, 1) and location (root-relative / 0->9 bone, 10) terms: the 3D label, "
             "'world' = MediaPipe's world landmarks of that camera alone, or 'fused' = S2DHand's merging "
             "without calibration: the other cameras' world landmarks rotated into this camera by R from "
             "`handpose.rotation.estimate_rotation` on MediaPipe's own 2D + 3D of the training frames "
             "(intrinsics, no extrinsics), scaled to this view's 0->9 bone and averaged per joint (a plain mean: "
             "MediaPipe gives no per-joint confidence to attend on). The row 'MediaPipe (fused 4 views)' is "
             "that label itself, scored as a prediction.", "",
             "The crops are cut around MediaPipe's 2D (the detector boxes every method here gets); no "
             "calibration and no reference make a label.", ""]
    recs = report["distillations"]
    if recs:
        lines += ["| model | 3D label | R | cameras | crops | epochs x steps (batch) | lr | aug extras | minutes "
                  "| loss epoch 1 -> last |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for k, r in recs.items():
            c, h = r["config"], r["history"]
            extras = [f"{a}={v}" for a, v in c["augmentation"].items() if a in _COLOUR_AUG and v != _COLOUR_AUG[a]]
            lines.append(f"| {k} | {c['labels_3d']} | {c['rotation'] if c['labels_3d'] == 'fused' else '-'} | "
                         f"{' '.join(map(str, c['cams']))} | {r['crops']}"
                         f"{' + %d synthetic' % r['rehearsal_crops'] if r.get('rehearsal_crops') else ''} | {c['epochs']} x "
                         f"{(r['crops'] + r.get('rehearsal_crops', 0)) // c['batch_size']} ({c['batch_size']}) | {c['lr']:g} | "
                         f"{', '.join(extras) or 'none'} | {r['train_seconds'] / 60:.1f} | "
                         f"{h[0]['loss']:.2f} -> {h[-1]['loss']:.2f} |")
    lines += ["", f"### Mean over pairs, held-out frames ({n['held_out']} frames outside {first}-{end - 1})", "",
              f"> {CAVEAT}", "", f"> **{DISTILL_CAVEAT}**", "", *_mean_table(report["mean_held_out"]),
              "", f"### Mean over pairs, the distillation's training frames {first}-{end - 1} (transductive)", "",
              f"> {CAVEAT}", "", f"> **{DISTILL_CAVEAT}**", "", *_mean_table(report["mean_trained"])]
    lines += ["", "### The real STB pair (assets/stb frame 0, independent labels: STB's own 3D)", "",
              "One stereo pair (a left hand, mirrored for the network), boxes from STB's labels, the demo's crops; "
              "mean joint error per view and fused with R = I (rectified pair), mm. Two crops only: differences of "
              "a few mm are noise.", "", "| model | left | right | fused |", "| --- | --- | --- | --- |"]
    for m, r in report["stb"].items():
        lines.append(f"| {m} | {r['left']:.1f} | {r['right']:.1f} | {r['fused']:.1f} |")
    if report["synthetic"]:
        lines += ["", "### Synthetic test split (does real-image distillation cost synthetic accuracy?)", "",
                  f"Mono (mean joint error, mm, scale-aligned) on the first {report['synthetic_limit']} crops of each "
                  "split, every camera pooled (source/test: the colour source domain the shipped model was "
                  "pre-trained on, used when the headset sets h1/h2 are not generated; a rehearsal distillation "
                  "trains on source/train, never on test).", "", "| model | " + " | ".join(report["synthetic"]) + " |",
                  "| --- |" + " --- |" * len(report["synthetic"])]
        for m in next(iter(report["synthetic"].values())):
            lines.append(f"| {m} | " + " | ".join(f"{t[m]['mono']:.1f}" for t in report["synthetic"].values()) + " |")
    else:
        lines += ["", "### Synthetic test split", "", "No synthetic test split was generated when this ran "
                  "(data/h1, data/h2, data/source/test): not measured."]
    return lines


_COLOUR_AUG = {"white_balance": 0.0, "gamma": [1.0, 1.0], "jpeg_p": 0.0}


def _mean(rows: list[dict]) -> dict:
    keys = ("mono_m", "dual_m_paper_r", "dual_m_estimated_r", "dual_m_calibrated_r",
            "r_paper_error_deg", "r_estimated_error_deg")
    return {"pairs": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in keys}}


def mediapipe_fused_predictions(capture, cams_frames: dict[int, np.ndarray], train_frames: tuple[int, int]) -> dict:
    """The distillation's 'fused' 3D labels as a prediction (adapter.distill): each camera's
    MediaPipe world landmarks averaged with the other cameras' rotated by R estimated from
    MediaPipe's predictions on the training frames (no calibration), on every frame."""
    from adapter.data.real_pairs import mediapipe_world
    from adapter.distill import fuse_views, rotate_into, teacher_rotations

    cams = tuple(sorted(cams_frames))
    world = {c: mediapipe_world(capture.path, c) for c in cams}
    rot = teacher_rotations({c: (w[0][(w[0] >= train_frames[0]) & (w[0] < train_frames[1])],
                                 w[1][(w[0] >= train_frames[0]) & (w[0] < train_frames[1])]) for c, w in world.items()},
                            capture.uv, capture.K, cams, np.arange(*train_frames), "estimated")
    out = {}
    for c, frames in cams_frames.items():
        joints = []
        for f in frames:
            own = world[c][1][np.searchsorted(world[c][0], f)]
            others = [rotate_into(world[o][1][np.searchsorted(world[o][0], f)], rot, o, c)
                      for o in cams if o != c and f in world[o][0]]
            joints.append(fuse_views(own, others))
        out[c] = {"frames": frames, "joints": np.stack(joints), "conf": None, "uv": capture.uv[c, frames]}
    return {"cams": out, "rotation": None}


def stb_row(path: str | Path) -> dict:
    """One checkpoint on the real STB pair (assets/stb, frame 0, STB's own labels; adapter.demo's
    crops and scoring): mean joint error of the left view, the right view and their fusion, mm."""
    from adapter.checkpoint import load_checkpoint
    from adapter.demo import predict_stb, stb_crops
    from adapter.paths import STB_DIR
    from handpose.metrics import joint_errors
    from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM

    model, payload = load_checkpoint(path)
    crops, truth = stb_crops(STB_DIR)
    pred, fused = predict_stb(model, crops, float(payload.get("reference_bone_mm", DEFAULT_REFERENCE_BONE_MM)))
    return {k: float(joint_errors(j, truth).mean()) for k, j in
            (("left", pred.joints[0]), ("right", pred.joints[1]), ("fused", fused))}


def synthetic_splits(limit: int) -> list[tuple[str, str]]:
    """The synthetic test splits there are: (root, split) of the headsets h1, h2, else the
    source domain's test split."""
    from adapter.data.datasets import DataError, load_annotations

    def ready(root: Path) -> bool:
        try:
            return len(load_annotations(root, "test")["image"]) > 0
        except (DataError, OSError, KeyError):
            return False

    found = [(str(SYNTH_TEST / h), "test") for h in ("h1", "h2") if ready(SYNTH_TEST / h)]
    if not found and ready(SYNTH_TEST / "source"):
        found = [(str(SYNTH_TEST / "source"), "test")]
    return found if limit else []


def synthetic_row(path: str | Path, root: str, split: str, limit: int) -> dict:
    """One checkpoint's Mono (mean joint error, mm, scale-aligned) on the first `limit` crops
    of a synthetic test split (every camera pooled; left hands mirrored, as in pre-training)."""
    from adapter.checkpoint import load_checkpoint
    from adapter.data.datasets import SingleViewDataset
    from adapter.predict import predict_crops
    from handpose.metrics import joint_errors

    import hashlib

    from adapter.checkpoint import file_sha256

    ds = SingleViewDataset(root, split, mirror_left=True)
    n = min(limit, len(ds))
    key = hashlib.sha256(f"{file_sha256(path)} {Path(root).resolve()} {split} {n} {len(ds)}".encode()).hexdigest()[:20]
    cache = RUNS_DIR / "predictions" / f"synthetic_{key}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    items = [ds[i] for i in range(n)]
    crops = np.stack([np.round((np.asarray(it["image"]).transpose(1, 2, 0) + 0.5) * 255.0).astype(np.uint8)
                      for it in items])
    gt = np.stack([np.asarray(it["joints"], dtype=np.float64) for it in items])
    model, payload = load_checkpoint(path)
    bone = float(payload.get("reference_bone_mm", 80.0))
    joints = np.concatenate([predict_crops(model, crops[i:i + 64], bone_mm=bone).joints for i in range(0, n, 64)])
    row = {"crops": int(n), "mono": float(joint_errors(joints, gt).mean())}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(row))
    return row


def _frames_subsets(train_frames: tuple[int, int], frames: np.ndarray) -> dict[str, np.ndarray]:
    inside = (frames >= train_frames[0]) & (frames < train_frames[1])
    return {"all": frames, "held_out": frames[~inside], "trained": frames[inside]}


def _carried(previous: dict, done: set[tuple[str, str]]) -> tuple[dict, dict]:
    """From the previous report: the adapted shipped models' all-frames pair rows and their
    adaptation records whose runs are gone from runs/real, marked carried."""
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


def capture_crops(capture, ref, root: Path) -> tuple[dict[int, np.ndarray], dict[int, tuple[np.ndarray, np.ndarray]]]:
    """The frames of each camera c with a detector box, an image and a valid reference
    ({c: (F_c,)}), and their crops with the crops' affines ({c: ((F_c, 128, 128, 3) uint8,
    (F_c, 2, 3) full-image px -> crop px)}), cut as every method here gets them."""
    from adapter.data.real_pairs import available_frames, crop_frame

    cams_frames = {c: np.array([f for f in available_frames(capture, root, c) if ref.valid[f]])
                   for c in range(len(capture.cams))}
    crops = {}
    for c, frames in cams_frames.items():
        cut = [crop_frame(capture, root, c, int(f)) for f in frames]
        crops[c] = (np.stack([x[0] for x in cut]), np.stack([x[1] for x in cut]))
    return cams_frames, crops


def evaluate_all(train_frames: tuple[int, int] = TRAIN_FRAMES, synth_limit: int = 400) -> int:
    from adapter.data.real_pairs import images_dir, load_capture, triangulated_reference
    from adapter.checkpoint import legacy_precision

    t0 = time.perf_counter()
    machine_start = machine()
    capture = load_capture()
    ref = triangulated_reference(capture)
    root = images_dir()
    n = len(capture.cams)
    cams_frames, crops = capture_crops(capture, ref, root)
    print(f"reference: {ref.summary()['frames_valid']} frames, reprojection median "
          f"{ref.summary()['reprojection_px_median']:.1f} px; crops cut ({time.perf_counter() - t0:.0f} s)", flush=True)
    distilled = distilled_models()
    distill_records = {k: json.loads((p.parent / "distill.json").read_text()) for k, p in distilled.items()}
    for k, rec in distill_records.items():
        if tuple(rec["config"]["train_frames"]) != tuple(train_frames):
            raise SystemExit(f"{k} was distilled on frames {rec['config']['train_frames']}, the held-out "
                             f"tables are for --train-frames {train_frames}: move it away or pass its frames")
    methods = {"MediaPipe (world)": mediapipe_predictions(capture, cams_frames),
               "MediaPipe (fused 4 views)": mediapipe_fused_predictions(capture, cams_frames, train_frames)}
    for name, path in source_models().items():
        methods[method_name(name)] = model_predictions(path, capture, cams_frames, crops)
        print(f"predicted {name} ({time.perf_counter() - t0:.0f} s)", flush=True)
    gts = {c: ref.joints[c, cams_frames[c]] for c in range(n)}
    cameras = {capture.cams[c]: {"index": c, "frames": int(len(cams_frames[c])),
                                 **{m: _camera_row(p["cams"][c], gts[c], capture.K[c]) for m, p in methods.items()}}
               for c in range(n)}
    adapted = adapted_runs()
    previous_path = ROOT / "bench" / "results" / "real.json"
    previous = json.loads(previous_path.read_text()) if previous_path.is_file() else {}
    carried_rows, carried_gains = _carried(previous, {(src, f"{a}-{b}") for src, a, b in adapted})
    pairs, adaptation = {}, dict(carried_gains)
    for a, b in PAIRS:
        common = np.intersect1d(cams_frames[a], cams_frames[b])
        r_calib = capture.pair_rotation(a, b)
        pair_methods = dict(methods)
        for (src, pa, pb), path in adapted.items():
            if (pa, pb) == (a, b):
                pair_methods[adapted_name(src)] = model_predictions(
                    path, capture, {a: cams_frames[a], b: cams_frames[b]}, crops)
        key = f"{a}-{b}"
        subsets = {}
        for sub, frames in _frames_subsets(train_frames, common).items():
            ga, gb = ref.joints[a, frames], ref.joints[b, frames]
            subsets[sub] = {m: _pair_row(_select(p["cams"][a], frames), _select(p["cams"][b], frames), ga, gb,
                                         r_calib, capture.K[a], capture.K[b], p["rotation"])
                            for m, p in pair_methods.items()}
        rows = {**subsets["all"], **carried_rows.get(key, {})}
        pairs[key] = {"cams": [capture.cams[a], capture.cams[b]], "angle_deg": rows["shipped cross"]["pair_angle_deg"],
                      "methods": rows, "held_out": subsets["held_out"], "trained": subsets["trained"]}
        for src in source_models():
            if adapted_name(src) in subsets["all"]:
                log = json.loads((adapted[(src, a, b)].parent / "log.json").read_text())
                before, after = rows[method_name(src)], rows[adapted_name(src)]
                cfg = log["config"]
                adaptation[f"{key} ({src})"] = {
                    "epochs": cfg["epochs"], "batch_size": cfg["batch_size"],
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
                    "held_out_mono_m_before": subsets["held_out"][method_name(src)]["mono_m"],
                    "held_out_mono_m_after": subsets["held_out"][adapted_name(src)]["mono_m"],
                    "held_out_dual_m_before": subsets["held_out"][method_name(src)]["dual_m_paper_r"],
                    "held_out_dual_m_after": subsets["held_out"][adapted_name(src)]["dual_m_paper_r"],
                    "history": log["history"]}
        print(f"pair {key}: " + ", ".join(f"{m} {r['mono_m']:.1f}/{r['dual_m_paper_r']:.1f}" for m, r in rows.items()),
              flush=True)

    def order(m: str) -> tuple:
        return (m.startswith("adapted") or m.endswith("+ adapted"), m.startswith("distilled"), m)

    def means(part: str) -> dict:
        names = sorted({m for p in pairs.values() for m in p[part]}, key=order)
        out = {m: _mean([p[part][m] for p in pairs.values() if m in p[part]]) for m in names}
        # The starting models again on the adapted pairs only, so before/after compare like with like.
        for src in source_models():
            done = [k for k, p in pairs.items() if adapted_name(src) in p[part]]
            if done and len(done) < len(pairs):
                out[f"{method_name(src)} (adapted pairs only)"] = _mean([pairs[k][part][method_name(src)] for k in done])
        return out

    mean, mean_held_out, mean_trained = means("methods"), means("held_out"), means("trained")
    with_images = np.unique(np.concatenate(list(cams_frames.values())))
    frames_count = {sub: int(len(v)) for sub, v in _frames_subsets(train_frames, with_images).items()}
    print(f"STB and synthetic ({time.perf_counter() - t0:.0f} s)", flush=True)
    scored = {method_name(k): p for k, p in source_models().items()}
    scored.update({adapted_name(src) + f" ({a}-{b})": p for (src, a, b), p in adapted.items() if src not in SHIPPED})
    stb = {m: stb_row(p) for m, p in scored.items()}
    synthetic = {f"{Path(r).name}/{sp}": {m: synthetic_row(p, r, sp, synth_limit) for m, p in scored.items()}
                 for r, sp in synthetic_splits(synth_limit)}
    by_length: dict[tuple[str, int, int], list[str]] = {}
    for key, g in adaptation.items():
        src = key.split("(")[-1].rstrip(")")
        by_length.setdefault((src, g["epochs"], g["batch_size"]), []).append(key.split(" ")[0])
    commands = [_distill_command(rec) for rec in distill_records.values()]
    commands += [f".venv/bin/python -m bench.bench_real adapt --model {src} --pairs {' '.join(keys)} --epochs {e} --batch-size {bs}"
                 for (src, e, bs), keys in sorted(by_length.items())]
    commands += [".venv/bin/python -m bench.bench_real" + (f" --train-frames {train_frames[0]} {train_frames[1]}"
                                                 if tuple(train_frames) != TRAIN_FRAMES else "")
                 + (f" --synthetic-limit {synth_limit}" if synth_limit != 400 else "")]
    report = {"machine": machine_start, "caveat": CAVEAT, "distill_caveat": DISTILL_CAVEAT, "reference": ref.summary(),
              "capture": str(capture.path), "images": str(root), "box_margin": 1.375,
              "methods": {m: ("MediaPipe Hands 0.10.21 world landmarks (from the capture's npz)" if m.startswith("MediaPipe")
                              else str(Path(p).relative_to(ROOT))) for m, p in
                          [("MediaPipe (world)", None), ("MediaPipe (fused 4 views)", None)] +
                          [(method_name(k), v) for k, v in source_models().items()]},
              "train_frames": list(train_frames), "frames_in_subsets": frames_count,
              "cameras": cameras, "pairs": pairs, "mean": mean, "mean_held_out": mean_held_out,
              "mean_trained": mean_trained, "adaptation": adaptation, "distillations": distill_records,
              "stb": stb, "synthetic": synthetic, "synthetic_limit": synth_limit, "commands": commands,
              "machine_end": machine(), "seconds": time.perf_counter() - t0}
    print(markdown(report))
    write_json("real.json", report)
    DOC.parent.mkdir(parents=True, exist_ok=True)
    old = DOC.read_text() if DOC.is_file() else ""
    notes = old[old.index(NOTES_MARKER):] if NOTES_MARKER in old else ""
    DOC.write_text(markdown(report) + ("\n" + notes if notes else ""))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


def _distill_command(rec: dict) -> str:
    """The `python -m adapter distill` line of a distillation record (its non-default settings)."""
    from dataclasses import asdict

    from adapter.distill import DistillConfig

    default = json.loads(json.dumps(asdict(DistillConfig())))
    parts = [".venv/bin/python -m adapter distill"]
    for k, v in rec["config"].items():
        if k == "augmentation":
            for ak, av in v.items():
                if av != default["augmentation"][ak]:
                    parts.append(f"--aug-{ak.replace('_', '-')} " + " ".join(map(str, av if isinstance(av, list) else [av])))
        elif v != default[k]:
            if isinstance(v, bool):
                parts.append(f"--{'' if v else 'no-'}{k.replace('_', '-')}")
            else:
                parts.append(f"--{k.replace('_', '-')} " + " ".join(map(str, v if isinstance(v, list) else [v])))
    return " ".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd")
    ad = sub.add_parser("adapt", help="S2DHand on the real unlabeled pairs, resumable")
    ad.add_argument("--pairs", nargs="+", type=parse_pair, default=list(PAIRS))
    ad.add_argument("--model", default="cross", help="real (the shipped model, what a job adapts), cross, indomain or a distillation under runs/real "
                    "(distill_*)")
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
