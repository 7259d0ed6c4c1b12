"""Real cameras, real images: Mono-M / Dual-M per camera and per pair of the capture in
../shared/data/real_pairs (+ multiview_real), against 3D joints triangulated from
MediaPipe's 2D over the four calibrated cameras (adapter.data.real_pairs).

    # 1. S2DHand on the real unlabeled pairs (resumable; each pair one `python -m adapter adapt`)
    python -m bench.bench_real adapt --pairs 0-2 1-3 2-3 --epochs 3 --batch-size 16
    # 2. the tables: shipped models, MediaPipe, and every adapted model found in runs/real
    python -m bench.bench_real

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
               "--epochs", str(epochs), "--batch-size", str(batch_size), "--precision", "fp32", "--resume"]
        print("+", " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}).returncode
        if rc:
            raise SystemExit(f"adaptation of pair {a}-{b} ended with {rc}; rerun to resume from {out}/last.pt")
        print(f"pair {a}-{b}: adapted in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)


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
    for model in SHIPPED:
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
             "Generated by `python -m bench.bench_real` (commands at the end). All errors in mm, wrist-aligned "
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
              "momentum 0.999; here fp32, batch 16) of the shipped cross-domain model on the pair's exported "
              "crops (view1/ view2/ folder, no label), initial R from all of the pair's frames; its learned R "
              "is the bundle's R.", "",
              "## Per camera: Mono (mean joint error of the camera's own prediction)", "",
              f"> {CAVEAT}", ""]
    methods = list(report["methods"])
    lines += ["Mono in mm; in brackets the median 2D error in px of the method's 2D joints against the reference "
              "reprojected into the camera (for MediaPipe its own reprojection error, small by construction).", "",
              "| camera | frames | " + " | ".join(methods) + " |", "| --- | --- |" + " --- |" * len(methods)]
    for c, row in cams.items():
        lines.append(f"| {c} | {row['frames']} | " + " | ".join(
            f"{fmt(row[m]['mono'])} ({fmt(row[m]['px_2d_median'])} px)" for m in methods) + " |")
    lines += ["", "## Per pair", "", f"> {CAVEAT}", "",
              "Dual-M with R from: the paper's 3D-only initialisation (per-frame Kabsch of the two views' "
              "predictions, chordal mean), `handpose.rotation.estimate_rotation` with the intrinsics (2D + 3D), "
              "the adapted model's learned R, and the calibration (an oracle, not available to a device). "
              "'adapted' is the shipped cross-domain model after S2DHand on that pair's unlabeled crops.", "",
              "| pair | angle | frames | method | Mono-M | Dual-M paper R | Dual-M est. R | Dual-M learned R "
              "| Dual-M calib. R | R err paper | R err est. | R err learned |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key, rows in report["pairs"].items():
        for m, r in rows["methods"].items():
            lines.append(f"| {key} | {rows['angle_deg']:.0f}° | {r['frames']} | {m} | {fmt(r['mono_m'])} | "
                         f"{fmt(r['dual_m_paper_r'])} | {fmt(r['dual_m_estimated_r'])} | "
                         f"{fmt(r.get('dual_m_learned_r'))} | {fmt(r['dual_m_calibrated_r'])} | "
                         f"{fmt(r['r_paper_error_deg'])}° | {fmt(r['r_estimated_error_deg'])}° | "
                         f"{fmt(r.get('r_learned_error_deg'))}{'°' if 'r_learned_error_deg' in r else ''} |")
    lines += ["", "## Mean over pairs", "", f"> {CAVEAT}", "",
              "| method | pairs | Mono-M | Dual-M paper R | Dual-M est. R | Dual-M calib. R | R err paper | R err est. |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m, r in report["mean"].items():
        lines.append(f"| {m} | {r['pairs']} | {fmt(r['mono_m'])} | {fmt(r['dual_m_paper_r'])} | "
                     f"{fmt(r['dual_m_estimated_r'])} | {fmt(r['dual_m_calibrated_r'])} | "
                     f"{fmt(r['r_paper_error_deg'])}° | {fmt(r['r_estimated_error_deg'])}° |")
    if report["adaptation"]:
        lines += ["", "## What S2DHand's adaptation gains (shipped cross-domain -> adapted, same pair, same frames)",
                  "", f"> {CAVEAT}", "",
                  "Minutes: the run's wall time on 2 cores shared with other work (load about 15), fp32.", "",
                  "| pair | epochs x steps (batch) | minutes | Mono-M | Dual-M paper R | Dual-M learned R "
                  "| R err initial -> learned |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for key, g in report["adaptation"].items():
            lines.append(f"| {key} | {g['epochs']} x {g['steps_per_epoch']} ({g['batch_size']}) | "
                         f"{g['minutes']:.1f} | {g['mono_m_before']:.1f} -> {g['mono_m_after']:.1f} | "
                         f"{g['dual_m_before']:.1f} -> {g['dual_m_paper_r_after']:.1f} | "
                         f"{g['dual_m_before']:.1f} -> {fmt(g['dual_m_learned_r_after'])} | "
                         f"{g['r_error_before_deg']:.1f}° -> {fmt(g['r_error_learned_deg'])}° |")
    lines += ["", "## Commands", "", "```", *report["commands"], "```", "",
              f"Machine: {report['machine']['cpu']}, {report['machine']['cores']} cores shared with other work "
              f"(load {report['machine']['load_1min']} at the start).", ""]
    return "\n".join(lines)


def _mean(rows: list[dict]) -> dict:
    keys = ("mono_m", "dual_m_paper_r", "dual_m_estimated_r", "dual_m_calibrated_r",
            "r_paper_error_deg", "r_estimated_error_deg")
    return {"pairs": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in keys}}


def evaluate_all() -> int:
    from adapter.data.real_pairs import available_frames, crop_frame, images_dir, load_capture, \
        triangulated_reference
    from adapter.runtime import legacy_precision

    t0 = time.perf_counter()
    capture = load_capture()
    ref = triangulated_reference(capture)
    root = images_dir()
    n = len(capture.cams)
    cams_frames = {c: np.array([f for f in available_frames(capture, root, c) if ref.valid[f]]) for c in range(n)}
    crops = {}
    for c, frames in cams_frames.items():
        cut = [crop_frame(capture, root, c, int(f)) for f in frames]
        crops[c] = (np.stack([x[0] for x in cut]), np.stack([x[1] for x in cut]))
    print(f"reference: {ref.summary()['frames_valid']} frames, reprojection median "
          f"{ref.summary()['reprojection_px_median']:.1f} px; crops cut ({time.perf_counter() - t0:.0f} s)", flush=True)
    methods = {"MediaPipe (world)": mediapipe_predictions(capture, cams_frames)}
    for name, path in SHIPPED.items():
        methods[f"shipped {name}"] = model_predictions(path, capture, cams_frames, crops)
        print(f"predicted {name} ({time.perf_counter() - t0:.0f} s)", flush=True)
    gts = {c: ref.joints[c, cams_frames[c]] for c in range(n)}
    cameras = {capture.cams[c]: {"index": c, "frames": int(len(cams_frames[c])),
                                 **{m: _camera_row(p["cams"][c], gts[c], capture.K[c]) for m, p in methods.items()}}
               for c in range(n)}
    adapted = adapted_runs()
    pairs, adaptation = {}, {}
    for a, b in PAIRS:
        common = np.intersect1d(cams_frames[a], cams_frames[b])
        ga, gb = ref.joints[a, common], ref.joints[b, common]
        r_calib = capture.pair_rotation(a, b)
        rows = {}
        pair_methods = dict(methods)
        for (src, pa, pb), path in adapted.items():
            if (pa, pb) == (a, b):
                pair_methods[f"adapted {src}"] = model_predictions(
                    path, capture, {a: cams_frames[a], b: cams_frames[b]}, crops)
        for m, p in pair_methods.items():
            rows[m] = _pair_row(_select(p["cams"][a], common), _select(p["cams"][b], common), ga, gb,
                                r_calib, capture.K[a], capture.K[b], p["rotation"])
        key = f"{a}-{b}"
        pairs[key] = {"cams": [capture.cams[a], capture.cams[b]], "angle_deg": rows["shipped cross"]["pair_angle_deg"],
                      "methods": rows}
        for src in SHIPPED:
            if f"adapted {src}" in rows:
                log = json.loads((adapted[(src, a, b)].parent / "log.json").read_text())
                before, after = rows[f"shipped {src}"], rows[f"adapted {src}"]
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
                    "history": log["history"]}
        print(f"pair {key}: " + ", ".join(f"{m} {r['mono_m']:.1f}/{r['dual_m_paper_r']:.1f}" for m, r in rows.items()),
              flush=True)
    all_methods = sorted({m for p in pairs.values() for m in p["methods"]}, key=lambda m: (m.startswith("adapted"), m))
    mean = {m: _mean([p["methods"][m] for p in pairs.values() if m in p["methods"]]) for m in all_methods}
    # The shipped models again on the adapted pairs only, so before/after compare like with like.
    for src in SHIPPED:
        done = [k for k, p in pairs.items() if f"adapted {src}" in p["methods"]]
        if done and len(done) < len(pairs):
            mean[f"shipped {src} (adapted pairs only)"] = _mean([pairs[k]["methods"][f"shipped {src}"] for k in done])
    by_length: dict[tuple[int, int], list[str]] = {}
    for key, g in adaptation.items():
        by_length.setdefault((g["epochs"], g["batch_size"]), []).append(key.split(" ")[0])
    commands = [f"python -m bench.bench_real adapt --pairs {' '.join(keys)} --epochs {e} --batch-size {bs}"
                for (e, bs), keys in sorted(by_length.items())] + ["python -m bench.bench_real"]
    report = {"machine": machine(), "caveat": CAVEAT, "reference": ref.summary(),
              "capture": str(capture.path), "images": str(root), "box_margin": 1.375,
              "methods": {m: ("MediaPipe Hands 0.10.21 world landmarks (from the capture's npz)" if m.startswith("MediaPipe")
                              else SHIPPED[m.split()[1]]) for m in methods},
              "cameras": cameras, "pairs": pairs, "mean": mean, "adaptation": adaptation, "commands": commands,
              "seconds": time.perf_counter() - t0}
    print(markdown(report))
    write_json("real.json", report)
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(markdown(report))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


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
