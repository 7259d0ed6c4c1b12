"""How much of DetNet's 3D error is the crop's ray: each crop shows the hand as seen along the
ray through the crop's centre, not along the camera's optical axis, and the crop alone cannot
say how far off axis that ray is. On the wide headset cameras a typical crop's ray is tens of
degrees off axis (measured: the tilt column of docs/results/crop_ray.md). This scores the same
predictions two ways: as they come (taken to be in the camera frame, as DetNet's labels were),
and taken to be in the crop's ray frame and rotated back to the camera with the crop's K and
box (`handpose.crop.crop_ray_rotation`), which a device that knows its intrinsics can do. No
training; models trained with `pretrain --label-frame ray` are scored the same way (their "as
they come" row is then the wrong reading, kept for symmetry).

    .venv/bin/python -m diagnostics.crop_ray \
        --models cross=models/pretrained/detnet_light.pt in=models/pretrained/detnet_light_indomain.pt \
                 real=models/pretrained/detnet_light_real.pt

Synthetic: the headset test splits (data/h1, data/h2; every crop), per crop the ray's tilt,
Mono (mean joint error, root-relative, scale-aligned), the hand's orientation error
(handpose.metrics.orientation_split) and per pair Mono-M, Dual-M and the error of the paper's
3D-only initial R (adapter.evaluate). Real: the capture of ../shared/data/multiview_real
(adapter.real_eval's capture set: its crops, reference and held-out frames 60-99) where it is present.
Writes docs/results/crop_ray.json and crop_ray.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from adapter.paths import REPO_ROOT as ROOT

OUT = ROOT / "docs" / "results" / "crop_ray"
BINS = ((0, 20), (20, 30), (30, 40), (40, 90))


def _tilt(rotation: np.ndarray) -> np.ndarray:
    """The crop ray's angle from the optical axis, degrees: the angle of its ray rotation."""
    from handpose.geometry import rotation_angle

    return rotation_angle(rotation)


def _per_crop(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from handpose.metrics import joint_errors, orientation_split

    return joint_errors(pred, gt).mean(-1), orientation_split(pred, gt)[0]


def _summary(err: np.ndarray, orient: np.ndarray, tilt: np.ndarray) -> dict:
    bins = {}
    for lo, hi in BINS:
        m = (tilt >= lo) & (tilt < hi)
        bins[f"{lo}-{hi}"] = {"crops": int(m.sum()), "mono": float(err[m].mean()) if m.any() else None,
                              "orientation_median_deg": float(np.median(orient[m])) if m.any() else None}
    return {"mono": float(err.mean()), "orientation_median_deg": float(np.median(orient)), "by_tilt": bins}


def synthetic(model, root: Path) -> dict:
    """Both readings of one model on one headset test split."""
    from adapter.data.datasets import SingleViewDataset
    from adapter.evaluate import evaluate_predictions, predict_split
    from handpose.crop import crop_ray_rotation, ray_to_camera

    raw = predict_split(model, root, "test")
    ds = SingleViewDataset(root, "test")
    rot = {(str(ds.ann["camera"][r]), int(ds.ann["frame"][r])): crop_ray_rotation(ds.ann["K"][r], ds.ann["box"][r])
           for r in ds.rows}
    fixed, tilts, per = {}, [], {"camera": [], "ray": []}
    for name, c in raw.items():
        r = np.stack([rot[(name, int(f))] for f in c.frames])
        fixed[name] = dataclasses.replace(c, pred=ray_to_camera(c.pred, r))
        tilts.append(_tilt(r))
        per["camera"].append(_per_crop(c.pred, c.gt))
        per["ray"].append(_per_crop(fixed[name].pred, c.gt))
    tilt = np.concatenate(tilts)
    out = {"crops": int(len(tilt)), "tilt_median_deg": float(np.median(tilt)),
           "tilt_p90_deg": float(np.percentile(tilt, 90))}
    for reading, preds in (("camera", raw), ("ray", fixed)):
        ev = evaluate_predictions(preds)
        err = np.concatenate([p[0] for p in per[reading]])
        orient = np.concatenate([p[1] for p in per[reading]])
        out[reading] = {**_summary(err, orient, tilt),
                        **{k: ev["mean"][k] for k in ("mono_m", "dual_m", "r_error_deg")}}
    return out


def load_real() -> dict | None:
    """The real capture once for every model: its RealSet (adapter.real_eval.capture: crops,
    reference) and each crop's ray rotation ({c: (F_c, 3, 3)}); None where the capture is not here."""
    from adapter.data.real_pairs import images_dir, load_capture, triangulated_reference
    from adapter.real_eval.capture import capture_set
    from handpose.crop import INPUT_SIZE, apply_affine, crop_ray_rotation, invert_affine

    try:
        capture = load_capture()
        root = images_dir()
    except Exception as e:  # noqa: BLE001 - the capture is development data, absent on CI
        print(f"real capture skipped: {e}")
        return None
    ref = triangulated_reference(capture)
    s = capture_set(capture, ref, root)
    crops = s.crops
    corners = np.array([[-0.5, -0.5], [INPUT_SIZE - 0.5, INPUT_SIZE - 0.5]])
    rotations = {}
    for c, (_, affines) in crops.items():
        boxes = np.stack([apply_affine(invert_affine(a), corners).reshape(4) for a in affines])
        rotations[c] = crop_ray_rotation(np.broadcast_to(capture.K[c], (len(boxes), 3, 3)), boxes)
    return {"capture": capture, "ref": ref, "set": s, "rotations": rotations}


def real(path: Path, data: dict) -> dict:
    """Both readings of one checkpoint on the real capture's held-out frames (`load_real`)."""
    from adapter.real_eval.capture import PAIRS, TRAIN_FRAMES
    from adapter.real_eval.predict import model_predictions
    from handpose.crop import ray_to_camera
    from handpose.geometry import kabsch, mean_rotation, rotation_angle, wrist_align
    from handpose.metrics import dual_m, mono_m

    capture, ref, cams_frames = data["capture"], data["ref"], data["set"].frames
    preds = model_predictions(path, data["set"])["cams"]
    views = {}
    for c, frames in cams_frames.items():
        keep = frames >= TRAIN_FRAMES[1]  # held out of the distillation
        r, j = data["rotations"][c], preds[c]["joints"]
        views[c] = {"frames": frames[keep], "tilt": _tilt(r)[keep], "gt": ref.joints[c, frames[keep]],
                    "camera": j[keep], "ray": ray_to_camera(j, r)[keep]}
    tilt = np.concatenate([v["tilt"] for v in views.values()])
    out = {"frames": f"held-out (>= {TRAIN_FRAMES[1]:d})", "crops": int(len(tilt)),
           "tilt_median_deg": float(np.median(tilt)), "tilt_p90_deg": float(np.percentile(tilt, 90))}
    for reading in ("camera", "ray"):
        per = [_per_crop(v[reading], v["gt"]) for v in views.values()]
        rows = []
        for a, b in PAIRS:
            va, vb = views[a], views[b]
            _, ia, ib = np.intersect1d(va["frames"], vb["frames"], return_indices=True)
            j1, j2, g1, g2 = va[reading][ia], vb[reading][ib], va["gt"][ia], vb["gt"][ib]
            r_paper = mean_rotation(kabsch(wrist_align(j1), wrist_align(j2)))
            rows.append((mono_m(j1, j2, g1, g2), dual_m(j1, j2, g1, g2, r_paper),
                         float(rotation_angle(r_paper, capture.pair_rotation(a, b)))))
        out[reading] = {**_summary(np.concatenate([p[0] for p in per]), np.concatenate([p[1] for p in per]), tilt),
                        "mono_m": float(np.mean([x[0] for x in rows])), "dual_m": float(np.mean([x[1] for x in rows])),
                        "r_error_deg": float(np.mean([x[2] for x in rows]))}
    return out


def markdown(record: dict) -> str:
    lines = ["# The crop's ray: scoring the same predictions in the camera frame and in the ray frame", "",
             "Written by `python -m diagnostics.crop_ray` (its docstring: the command and what it does).",
             "Machine: {cpu}, {cores} cores, load {load_1min} at the start, {date}; ".format(**record["machine"])
             + f"{record['seconds']:.0f} s (with other work on the cores).", "",
             "Each model's joints scored as they come (camera) and rotated from the crop's ray frame to "
             "the camera with the crop's K and box (ray). Mono / Mono-M / Dual-M mm (root-relative, "
             "scale-aligned); orientation: median angle of the hand's best rotation onto the truth; "
             "R err: the paper's 3D-only initial R against the true one (synthetic: the rig's; real: the "
             "calibration), mean over the 6 pairs.", "",
             "| model | data | crops | tilt median (p90) ° | Mono camera → ray | Mono-M camera → ray | "
             "Dual-M camera → ray | orientation ° camera → ray | R err ° camera → ray |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for model, sets in record["results"].items():
        for data, r in sets.items():
            c, y = r["camera"], r["ray"]
            lines.append(f"| {model} | {data} | {r['crops']} | {r['tilt_median_deg']:.1f} ({r['tilt_p90_deg']:.1f}) | "
                         f"{c['mono']:.1f} → {y['mono']:.1f} | {c['mono_m']:.1f} → {y['mono_m']:.1f} | "
                         f"{c['dual_m']:.1f} → {y['dual_m']:.1f} | {c['orientation_median_deg']:.1f} → "
                         f"{y['orientation_median_deg']:.1f} | {c['r_error_deg']:.1f} → {y['r_error_deg']:.1f} |")
    lines += ["", "## By the ray's tilt (Mono mm, camera → ray; crops in the bin)", "",
              "| model | data | " + " | ".join(f"{lo}-{hi}°" for lo, hi in BINS) + " |",
              "| --- | --- | " + " --- |" * len(BINS)]
    for model, sets in record["results"].items():
        for data, r in sets.items():
            cells = []
            for lo, hi in BINS:
                bc, by = r["camera"]["by_tilt"][f"{lo}-{hi}"], r["ray"]["by_tilt"][f"{lo}-{hi}"]
                cells.append("-" if not bc["crops"] else f"{bc['mono']:.1f} → {by['mono']:.1f} ({bc['crops']})")
            lines.append(f"| {model} | {data} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from adapter.checkpoint import load_checkpoint
    from bench.common import machine

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", required=True, help="name=checkpoint")
    p.add_argument("--data", nargs="*", default=["data/h1", "data/h2"], help="headset dataset roots")
    p.add_argument("--no-real", action="store_true", help="leave out the real capture")
    p.add_argument("--out", type=Path, default=OUT, help="output path without extension")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    previous = json.loads(a.out.with_suffix(".json").read_text()) if a.out.with_suffix(".json").is_file() else {}
    results = previous.get("results", {})
    real_data = None if a.no_real else load_real()
    for spec in a.models:
        name, path = spec.split("=", 1)
        model, _ = load_checkpoint(ROOT / path)
        results[name] = {}
        for root in a.data:
            results[name][Path(root).name] = synthetic(model, ROOT / root)
            r = results[name][Path(root).name]
            print(f"{name} {Path(root).name}: Mono {r['camera']['mono']:.1f} -> {r['ray']['mono']:.1f} mm, "
                  f"R err {r['camera']['r_error_deg']:.1f} -> {r['ray']['r_error_deg']:.1f} deg", flush=True)
        if real_data is not None:
            r = results[name]["real (held-out)"] = real(ROOT / path, real_data)
            print(f"{name} real: Mono {r['camera']['mono']:.1f} -> {r['ray']['mono']:.1f} mm", flush=True)
    record = {"machine": machine(), "seconds": time.perf_counter() - t0, "results": results}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(record, indent=2, default=str) + "\n")
    a.out.with_suffix(".md").write_text(markdown(record))
    print(markdown(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
