"""Relative rotation on real cameras: every estimate of handpose.rotation vs the calibration.

    .venv/bin/python -m bench.bench_rotation [PATH.npz]

PATH defaults to data/multiview_real/mediapipe_4cams.npz under $S2DHAND_SHARED, else under
../shared beside the repo root
(MediaPipe Hands predictions on four calibrated RealSense cameras; see its README). For each
of the six camera pairs, the geodesic error in degrees against the calibrated rotation of:
3D chordal mean (the paper's initialisation), 3D robust mean, 3D one-shot Kabsch, 2D
epipolar (MAGSAC++ essential matrix; classic RANSAC beside it in the JSON), combined (robust
Sampson refinement with a weak 3D prior), and combined with the capture delay fitted too (the
frame numbers as times); beside them the report's predicted error of the combined + delay
estimate (covered: true error <= predicted), its acceptable() at the default threshold, and
the six pairs made cycle consistent by joint rotation averaging over the four cameras
(handpose.rotation.averaging).
Nothing here is fitted on these pairs: the predicted error's constants come from the
synthetic sweep (python -m bench.bench_rotation_sweep --calibrate).
Prints a table and writes bench/results/rotation_real.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from adapter.paths import shared_dir
from bench.common import machine, print_table, write_json
from handpose.bundle import json_safe
from handpose.geometry import rotation_angle
from handpose.rotation import estimate_rotation, uncertainty
from handpose.rotation.averaging import average_rotations

DEFAULT = shared_dir() / "data" / "multiview_real" / "mediapipe_4cams.npz"
ESTIMATES = ("3d_chordal", "3d_robust", "3d_kabsch_all", "2d_epipolar", "combined", "combined_sync")
CLASSIC = ("2d_epipolar_classic_ransac", "combined_sync_classic_ransac")  # ransac="ransac" instead of MAGSAC++


def _pair_inputs(data: np.lib.npyio.NpzFile, a: int, b: int) -> dict:
    """One pair's inputs in handpose conventions: world landmarks (mm, camera axes; the
    estimator wrist-aligns them), full-image pixels, intrinsics, frame numbers."""
    key = f"pair_{a}_{b}"
    frames = data[f"{key}_frames"].astype(np.int64)
    w, h = (float(v) for v in data["image_size_wh"])
    # Image landmarks are x / width, y / height; MediaPipe's order differs from ours only in
    # the thumb's naming, irrelevant for correspondences.
    uv = data["img_landmarks_norm"][..., :2].astype(np.float64) * np.array([w, h])
    return dict(j1=data[f"{key}_world_1"].astype(np.float64), j2=data[f"{key}_world_2"].astype(np.float64),
                uv1=uv[a, frames], uv2=uv[b, frames], K1=data["K"][a], K2=data["K"][b],
                frames=frames, R_true=data[f"{key}_R"])


def _consistency(rows: list[dict], records: list[dict]) -> dict:
    """Checks that need no calibration. Pair delays d_ab should be differences o_b - o_a of
    per-camera clock offsets (least squares, camera 0 fixed); rotations should close on every
    camera triplet: angle of R_ac^T (R_bc R_ab)."""
    pairs = [tuple(r["pair"]) for r in records]
    n_cam = max(max(p) for p in pairs) + 1
    a_mat = np.zeros((len(pairs), n_cam - 1))
    for i, (a, b) in enumerate(pairs):
        if b:
            a_mat[i, b - 1] += 1.0
        if a:
            a_mat[i, a - 1] -= 1.0
    d = np.array([r["offset"] for r in rows])
    ok = np.isfinite(d)
    o = np.linalg.lstsq(a_mat[ok], d[ok], rcond=None)[0] if ok.sum() >= n_cam - 1 else np.full(n_cam - 1, np.nan)
    rms = float(np.sqrt(np.mean((a_mat[ok] @ o - d[ok]) ** 2))) if ok.any() else float("nan")
    closure: dict[str, dict[str, float]] = {}
    for name, key in (("combined", "report"), ("combined_sync", "report_with_time_offset")):
        rot = {tuple(r["pair"]): r[key]["rotations"].get("combined") for r in records}
        closure[name] = {}
        for a in range(n_cam):
            for b in range(a + 1, n_cam):
                for c in range(b + 1, n_cam):
                    rs = [rot.get(p) for p in ((a, b), (b, c), (a, c))]
                    if all(x is not None for x in rs):
                        r_ab, r_bc, r_ac = (np.array(x) for x in rs)
                        closure[name][f"{a}-{b}-{c}"] = round(float(rotation_angle(r_ac, r_bc @ r_ab)), 2)
    return {"camera_delay_frames": [0.0] + [round(float(v), 2) for v in o],
            "delay_fit_rms_frames": rms, "cycle_closure_deg": closure}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", type=Path, default=DEFAULT)
    parser.add_argument("--threshold-px", type=float, default=4.0, help="RANSAC / inlier threshold")
    parser.add_argument("--scale-px", type=float, default=3.0, help="Cauchy scale of the refinement")
    args = parser.parse_args()
    path = args.path if args.path.is_absolute() else (Path.cwd() / args.path)
    data = np.load(path)
    rows, records = [], []
    for a, b in data["pairs"]:
        a, b = int(a), int(b)
        x = _pair_inputs(data, a, b)
        common = dict(uv1=x["uv1"], uv2=x["uv2"], K1=x["K1"], K2=x["K2"],
                      threshold_px=args.threshold_px, scale_px=args.scale_px)
        t0 = time.perf_counter()
        _, rep = estimate_rotation(x["j1"], x["j2"], **common)
        t1 = time.perf_counter()
        r_sync, rep_sync = estimate_rotation(x["j1"], x["j2"], frame_times=x["frames"], **common)
        t2 = time.perf_counter()
        _, rep_classic = estimate_rotation(x["j1"], x["j2"], frame_times=x["frames"], ransac="ransac", **common)
        rots = dict(rep.rotations) | {"combined_sync": rep_sync.rotations.get("combined"),
                                      "2d_epipolar_classic_ransac": rep_classic.rotations.get("2d_epipolar"),
                                      "combined_sync_classic_ransac": rep_classic.rotations.get("combined")}
        err = {k: (float(rotation_angle(rots[k], x["R_true"])) if rots.get(k) is not None else float("nan"))
               for k in ESTIMATES + CLASSIC}
        row = {"pair": f"{a}-{b}", "frames": len(x["frames"]), **err,
               "inlier_ratio": rep.inlier_ratio, "sampson_px": rep.median_sampson_px,
               "angle_2d_3d": rep.angle_2d_3d_deg,
               "offset": rep_sync.time_offset if rep_sync.time_offset is not None else float("nan"),
               "predicted": rep_sync.predicted_error_deg, "accepted": rep_sync.acceptable(),
               "covered": err["combined_sync"] <= rep_sync.predicted_error_deg,
               "predicted_plain": rep.predicted_error_deg,
               "covered_plain": err["combined"] <= rep.predicted_error_deg,
               "calib_angle": float(rotation_angle(x["R_true"]))}
        rows.append(row)
        records.append({"pair": [a, b], "frames": len(x["frames"]), "error_deg": err,
                        "calibrated_angle_deg": row["calib_angle"],
                        "acceptable": rep.acceptable(), "acceptable_with_time_offset": rep_sync.acceptable(),
                        "seconds": {"plain": t1 - t0, "with_time_offset": t2 - t1},
                        "report": rep.to_dict(), "report_with_time_offset": rep_sync.to_dict()})
        print(f"  pair {a}-{b}: combined {err['combined']:.2f} deg, with delay {err['combined_sync']:.2f} deg "
              f"({t1 - t0:.2f} s + {t2 - t1:.2f} s)", flush=True)
    consistency = _consistency(rows, records)
    # Joint rotation averaging over the four cameras (each pair's own frames, its predicted error).
    keys = [tuple(r["pair"]) for r in records]
    avg = average_rotations({k: np.array(r["report_with_time_offset"]["R"]) for k, r in zip(keys, records)},
                            {k: r["report_with_time_offset"]["predicted_error_deg"] or float("inf")
                             for k, r in zip(keys, records)})
    for k, row in zip(keys, rows):
        x = _pair_inputs(data, *k)
        row["averaged"] = float(rotation_angle(avg.pairs[k], x["R_true"]))
        row["avg_pred"] = avg.predicted_error_deg[k]
    medians = {k: float(np.nanmedian([r[k] for r in rows])) for k in ESTIMATES}
    classic = {k: float(np.nanmedian([r[k] for r in rows])) for k in CLASSIC}
    print(f"classic RANSAC instead of MAGSAC++: median 2D epipolar {classic[CLASSIC[0]]:.2f} deg, "
          f"combined + delay {classic[CLASSIC[1]]:.2f} deg")
    failures = {k: int(np.sum([not np.isfinite(r[k]) for r in rows])) for k in ESTIMATES}
    table = rows + [{"pair": "median", "frames": int(np.median([r["frames"] for r in rows])), **medians,
                     **{k: float(np.nanmedian([r[k] for r in rows]))
                        for k in ("inlier_ratio", "sampson_px", "angle_2d_3d", "calib_angle", "predicted",
                                  "averaged", "avg_pred")},
                     # a median of signed delays means nothing
                     "offset": float("nan"), "covered": f"{sum(r['covered'] for r in rows)}/{len(rows)}",
                     "accepted": f"{sum(r['accepted'] for r in rows)}/{len(rows)}"}]
    print("rotation error vs calibration, degrees (x2 = R @ x1):")
    print_table(table, [("pair", "pair", ""), ("frames", "frames", "d"), ("calib_angle", "pair angle", ".1f"),
                        ("3d_chordal", "3D chordal", ".2f"), ("3d_robust", "3D robust", ".2f"),
                        ("3d_kabsch_all", "3D Kabsch1", ".2f"), ("2d_epipolar", "2D epipol", ".2f"),
                        ("combined", "combined", ".2f"), ("combined_sync", "comb+delay", ".2f"),
                        ("inlier_ratio", "inliers", ".2f"), ("sampson_px", "Sampson px", ".2f"),
                        ("angle_2d_3d", "2D vs 3D", ".1f"), ("offset", "delay fr", ".2f"),
                        ("predicted", "predicted", ".2f"), ("covered", "covered", ""),
                        ("accepted", "acceptable", ""), ("averaged", "averaged", ".2f")])
    print(f"delays per camera (frames, camera 0 = 0): {consistency['camera_delay_frames']}, "
          f"pair delays fit to {consistency['delay_fit_rms_frames']:.2f} frames rms")
    print(f"rotation cycle closure, combined: {consistency['cycle_closure_deg']['combined']} deg; "
          f"with delay: {consistency['cycle_closure_deg']['combined_sync']} deg")
    cov_sync = float(np.mean([r["covered"] for r in rows]))
    cov_plain = float(np.mean([r["covered_plain"] for r in rows]))
    print(f"predicted error covers the true one on {cov_sync:.0%} of pairs (combined + delay), "
          f"{cov_plain:.0%} (combined); acceptable() at {uncertainty.DEFAULT_MAX_DEG:g} deg: "
          f"{sum(r['accepted'] for r in rows)} of {len(rows)}; averaged over 4 cameras: median "
          f"{np.median([r['averaged'] for r in rows]):.2f} deg, inconsistent pairs {list(avg.inconsistent)}")
    best = min(medians, key=medians.get)
    print(f"best estimate: {best}, median {medians[best]:.2f} deg over {len(rows)} pairs")
    write_json("rotation_real.json", json_safe({
        "machine": machine(), "data": str(path), "command": "python -m bench.bench_rotation",
        "settings": {"threshold_px": args.threshold_px, "scale_px": args.scale_px},
        "estimates": {
            "3d_chordal": "per-frame Kabsch on wrist-aligned world landmarks, chordal L2 mean",
            "3d_robust": "same per-frame rotations, Weiszfeld geodesic median then Cauchy M-estimate",
            "3d_kabsch_all": "one weighted Kabsch over all frames' centred, normalised joints",
            "2d_epipolar": "USAC MAGSAC++ essential matrix on normalised 2D joints + cheirality (recoverPose)",
            "combined": "Cauchy-robust Sampson (px) refinement of R, t from the better start, weak 3D prior",
            "combined_sync": "combined, also fitting camera 2's capture delay from the hand's image motion"},
        "median_error_deg": medians, "median_error_deg_classic_ransac": classic, "failed_pairs": failures, "best": best,
        "consistency": consistency, "coverage": {"combined_sync": cov_sync, "combined": cov_plain},
        "predicted_error_deg": {r["pair"]: r["predicted"] for r in rows},
        "acceptable": {r["pair"]: r["accepted"] for r in rows},
        "averaged": {"error_deg": {r["pair"]: r["averaged"] for r in rows}, **avg.to_dict()},
        "constants": {k: getattr(uncertainty, k) for k in ("KAPPA", "FLOOR_DEG", "MIN_FRAMES", "DEFAULT_MAX_DEG")},
        "pairs": records}))


if __name__ == "__main__":
    main()
