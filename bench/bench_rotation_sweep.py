"""Relative rotation on synthetic camera pairs: error surface, predicted-error coverage, RANSAC variants.

    .venv/bin/python -m bench.bench_rotation_sweep [--pairs 4] [--seed 0] [--calibrate]

Every estimate of `handpose.rotation.estimate_rotation` (frame times given, as on the real
capture) on synthetic pairs from `bench.synthetic_pairs`: realistic predictions (about
7 px 2D error with a per-view bias, 3D hands tilted 15-35 deg per view, outlier frames,
wrong-hand detections, view 2 up to half a frame late), on
- generator-like cameras (640x480, 40-90 deg field of view), sweeping the co-visible frames
  (20 to 500) and the angle between the cameras (10 to 180 deg), `--pairs` pairs per cell;
- every camera pair of the headset rigs in rigs/*.json (20-50 deg apart), at each frame count.
Prints the median error and the predicted error's coverage (true error <= predicted) by
(frames, angle), the refusal and wrong-yes rates of `acceptable()`, a RANSAC-variant
comparison (classic RANSAC, MAGSAC++, USAC accurate) on the 80-frame generator pairs, and
writes bench/results/rotation_sweep.json.

--calibrate draws the pairs from other seeds (seed + 1000) and fits uncertainty.BIAS_PX, KAPPA,
FLOOR_DEG and NARROW_FLOOR_DEG (the smallest predicted errors whose coverage on pairs with >=
MIN_FRAMES frames is >= 90 % with 80 % confidence, wide and narrow pairs each), printing them
for handpose/rotation/uncertainty.py and writing bench/results/rotation_calibration.json. The
reported sweep never sees those pairs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from adapter.data.rig import load_rig
from bench.common import machine, print_table, write_json
from bench.synthetic_pairs import SyntheticPair, generator_cameras, headset_camera, synthetic_pair
from handpose.bundle import json_safe
from handpose.geometry import rotation_angle
from handpose.rotation import estimate_rotation, uncertainty

ROOT = Path(__file__).resolve().parent.parent

FRAMES = (20, 40, 80, 160, 500)
ANGLES = (10, 20, 35, 60, 90, 135, 180)
HEADSET_DEPTH = 350.0  # mm in front of both cameras of a headset pair: where the hands work
VARIANTS = ("ransac", "magsac", "usac_accurate")


def _pairs(seed: int, per_cell: int) -> list[tuple[dict, SyntheticPair]]:
    """Every synthetic pair of the sweep, seeded per pair (one changed cell changes no other)."""
    out = []
    for fi, n in enumerate(FRAMES):
        for ai, ang in enumerate(ANGLES):
            for k in range(per_cell):
                rng = np.random.default_rng([seed, fi, ai, k])
                c1, c2, centre = generator_cameras(rng, ang)
                out.append(({"kind": "generator", "frames": n, "angle_bin": ang},
                            synthetic_pair(rng, c1, c2, centre, n)))
    for ri, path in enumerate(sorted((ROOT / "rigs").glob("*.json"))):
        rig = load_rig(path)
        cams = [headset_camera(c.K, c.R, c.t, c.width, c.height) for c in rig.cameras]
        for fi, n in enumerate(FRAMES):
            for i in range(len(cams)):
                for j in range(i + 1, len(cams)):
                    rng = np.random.default_rng([seed, 100 + ri, fi, i, j])
                    p = synthetic_pair(rng, cams[i], cams[j], _meeting_point(cams[i], cams[j]), n, kind=rig.name)
                    out.append(({"kind": rig.name, "frames": n, "angle_bin": _bin(p.angle_deg)}, p))
    return out


def _meeting_point(a, b) -> np.ndarray:
    """Between the points HEADSET_DEPTH along each camera's optical axis (headset mm)."""
    pts = [-c.R.T @ c.t + HEADSET_DEPTH * c.R[2] for c in (a, b)]
    return 0.5 * (pts[0] + pts[1])


def _bin(angle: float) -> int:
    return min(ANGLES, key=lambda a: abs(a - angle))


def _run(meta: dict, p: SyntheticPair, **kw) -> dict:
    t0 = time.perf_counter()
    r, rep = estimate_rotation(**p.inputs(), **kw)
    sec = time.perf_counter() - t0
    err = {k: (float(rotation_angle(v, p.R_true)) if v is not None else None) for k, v in rep.rotations.items()}
    return {**meta, "angle_deg": round(p.angle_deg, 2), "est_angle_deg": float(rotation_angle(r)),
            "delay": round(p.delay, 3), "method": rep.method,
            "error_deg": float(rotation_angle(r, p.R_true)), "errors_deg": err,
            "predicted_deg": rep.predicted_error_deg, "predicted_2d_deg": rep.predicted_error_2d_deg,
            "ambiguity_deg": rep.ambiguity_deg, "leans_on_3d": rep.leans_on_3d,
            "refused": list(rep.refused), "acceptable": rep.acceptable(), "seconds": sec,
            "baseline_check_deg": rep.baseline_check_deg,
            "cov_statistical": _mat(rep, "statistical"), "cov_bias_per_px2": _mat(rep, "bias_per_px2")}


def _mat(rep, part: str) -> list | None:
    m = (rep.covariance_parts or {}).get(part)
    return None if m is None or not np.isfinite(m).all() else np.asarray(m).tolist()


def _covered(rows: list[dict]) -> float:
    ok = [r["error_deg"] <= r["predicted_deg"] for r in rows]
    return float(np.mean(ok)) if ok else float("nan")


def _quantiles(cov: np.ndarray) -> np.ndarray:
    """Vectorised uncertainty.error_quantile_deg over (N, 3, 3)."""
    lam = np.clip(np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, 1, 2))), 0.0, None)
    s1, s2 = lam.sum(1), np.maximum((lam ** 2).sum(1), 1e-300)
    c, nu = s2 / np.maximum(s1, 1e-300), s1 ** 2 / s2
    nu = np.maximum(nu, 1e-9)
    chi = nu * np.maximum(1 - 2 / (9 * nu) + 1.2816 * np.sqrt(2 / (9 * nu)), 0) ** 3
    return np.degrees(np.sqrt(c * chi))


def _lower_bound(hits: np.ndarray, confidence: float = 0.8) -> float:
    """One-sided Clopper-Pearson lower confidence bound of a coverage from boolean hits."""
    from scipy.stats import beta  # bench only: handpose stays numpy + OpenCV

    k, n = int(np.sum(hits)), len(hits)
    return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))


def _calibrate(rows: list[dict], target: float = 0.90) -> dict:
    """Fit the predicted error's constants on the unrefused combined pairs, from each pair's two
    covariance parts and its estimated angle: the (BIAS_PX, KAPPA, FLOOR_DEG, NARROW_FLOOR_DEG)
    with the smallest median prediction on the wide pairs (>= NARROW_DEG + RAMP_DEG apart) such
    that the coverage is >= target with 80 % confidence (Clopper-Pearson lower bound: a few
    dozen pairs per group, and a minimal fit is optimistic in-sample) on the wide pairs, on
    the narrow ones (<= NARROW_DEG) and on all of them (the ramp between included)."""
    every = [r for r in rows if r["method"] == "combined" and r["cov_statistical"] is not None]
    use = [r for r in every if r["frames"] >= uncertainty.MIN_FRAMES]
    stat = np.array([r["cov_statistical"] for r in use])
    bias = np.array([r["cov_bias_per_px2"] for r in use])
    amb = np.array([r["ambiguity_deg"] for r in use])
    err = np.array([r["error_deg"] for r in use])
    ang = np.array([r.get("est_angle_deg", r["angle_deg"]) for r in use])
    wide, narrow = ang >= uncertainty.NARROW_DEG + uncertainty.RAMP_DEG, ang <= uncertainty.NARROW_DEG
    frac = np.clip((ang - uncertainty.NARROW_DEG) / uncertainty.RAMP_DEG, 0.0, 1.0)  # floor_deg's blend
    best = None
    for b in np.arange(0.0, 6.01, 0.5):
        q = _quantiles(stat + b ** 2 * bias)
        for kappa in np.arange(1.0, 8.01, 0.25):
            for fl in np.arange(0.0, 8.01, 0.5):
                if _lower_bound(err[wide] <= np.hypot(kappa * q[wide], fl) + amb[wide]) < target:
                    continue
                for nfl in np.arange(fl, 60.01, 0.5):  # the smallest narrow floor that covers all
                    pred = np.hypot(kappa * q, nfl + frac * (fl - nfl)) + amb
                    if _lower_bound(err <= pred) >= target and _lower_bound(err[narrow] <= pred[narrow]) >= target:
                        cand = (float(np.median(pred[wide])), float(np.median(pred)), float(b), float(kappa),
                                float(fl), float(nfl))
                        if best is None or cand[:2] < best[:2]:
                            best = cand
                        break
    assert best is not None, "no calibration reaches the target coverage"
    _, _, b, kappa, fl, nfl = best
    fit = {"BIAS_PX": b, "KAPPA": kappa, "FLOOR_DEG": fl, "NARROW_FLOOR_DEG": float(nfl)}
    def predict(sel: list[dict]) -> np.ndarray:
        qs = _quantiles(np.array([r["cov_statistical"] for r in sel])
                        + b ** 2 * np.array([r["cov_bias_per_px2"] for r in sel]))
        floors = np.array([uncertainty.floor_deg(r.get("est_angle_deg", r["angle_deg"]), fl, nfl) for r in sel])
        return np.hypot(kappa * qs, floors) + np.array([r["ambiguity_deg"] for r in sel])

    pred = predict(use)
    below = [r for r in every if r["frames"] < uncertainty.MIN_FRAMES]  # what refusing spares
    by = {"below_min_frames": float(np.mean(np.array([r["error_deg"] for r in below]) <= predict(below)))
          if below else None}
    for key, values in (("frames", FRAMES), ("angle_bin", ANGLES), ("kind", ("generator", "headset1", "headset2"))):
        by[key] = {}
        for v in values:
            s = np.array([r[key] == v for r in use])
            if s.any():
                by[key][v] = round(float(np.mean(err[s] <= pred[s])), 3)
    return {"fit": fit, "coverage": float(np.mean(err <= pred)),
            "coverage_wide": float(np.mean(err[wide] <= pred[wide])),
            "coverage_narrow": float(np.mean(err[narrow] <= pred[narrow])),
            "median_predicted_wide_deg": float(np.median(pred[wide])),
            "median_predicted_narrow_deg": float(np.median(pred[narrow])), "target": target,
            "n_pairs": len(use), "n_wide": int(wide.sum()), "n_narrow": int(narrow.sum()), "coverage_by": by}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4, help="generator pairs per (frames, angle) cell")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--calibrate", action="store_true", help="fit KAPPA, FLOOR_DEG on other seeds")
    args = parser.parse_args()
    seed = args.seed + (1000 if args.calibrate else 0)
    pairs = _pairs(seed, args.pairs)
    print(f"{len(pairs)} synthetic pairs (seed {seed}); other work shared this 2-core machine", flush=True)
    rows = []
    t0 = time.perf_counter()
    for i, (meta, p) in enumerate(pairs):
        rows.append(_run(meta, p))
        if (i + 1) % 25 == 0:
            print(f"  {i + 1}/{len(pairs)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.calibrate:
        cal = _calibrate(rows)
        print(f"fitted on {cal['n_pairs']} pairs ({cal['n_wide']} wide, {cal['n_narrow']} narrow): {cal['fit']} "
              f"(coverage {cal['coverage']:.1%}, median predicted {cal['median_predicted_wide_deg']:.2f} deg wide, "
              f"{cal['median_predicted_narrow_deg']:.2f} deg narrow); "
              f"coverage by frames and angle: {cal['coverage_by']}")
        write_json("rotation_calibration.json", json_safe({"machine": machine(), "seed": seed,
                                                 "command": "python -m bench.bench_rotation_sweep --calibrate",
                                                 "constants_in_use": _constants(), "fit": cal, "pairs": rows}))
        return
    # RANSAC variants on the 80-frame generator pairs (same pairs, same everything else).
    # The default (magsac) rows are the sweep's own.
    variants: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for (meta, p), row in zip(pairs, rows):
        if meta["kind"] == "generator" and meta["frames"] == 80:
            for v in VARIANTS:
                variants[v].append(row if v == "magsac" else _run(meta, p, ransac=v))
    wall = time.perf_counter() - t0
    _report(rows, variants, wall, seed, args.pairs)


def _constants() -> dict:
    return {k: getattr(uncertainty, k) for k in ("COVERAGE", "BIAS_PX", "KAPPA", "FLOOR_DEG", "NARROW_DEG",
                                                 "NARROW_FLOOR_DEG", "THREE_D_BIAS_DEG", "MIN_FRAMES",
                                                 "LEAN_RATIO", "DEFAULT_MAX_DEG")}


def _report(rows: list[dict], variants: dict[str, list[dict]], wall: float, seed: int, per_cell: int) -> None:
    gen = [r for r in rows if r["kind"] == "generator"]
    table = []
    for n in FRAMES:
        row: dict = {"frames": n}
        for a in ANGLES:
            sel = [r for r in gen if r["frames"] == n and r["angle_bin"] == a]
            row[f"e{a}"] = float(np.median([r["error_deg"] for r in sel]))
            row[f"c{a}"] = _covered(sel)
        sel = [r for r in rows if r["frames"] == n and r["kind"] != "generator"]
        row["headset"] = float(np.median([r["error_deg"] for r in sel]))
        row["headset_cov"] = _covered(sel)
        row["coverage"] = _covered([r for r in rows if r["frames"] == n])
        row["accepted"] = float(np.mean([r["acceptable"] for r in rows if r["frames"] == n]))
        table.append(row)
    print("median rotation error (deg) by co-visible frames (rows) and angle between the cameras (columns), "
          "generator cameras; headset rigs' pairs (20-50 deg) apart; coverage = share with error <= predicted:")
    print_table(table, [("frames", "frames", "d")] + [(f"e{a}", f"{a} deg", ".2f") for a in ANGLES]
                + [("headset", "headset", ".2f"), ("coverage", "coverage", ".0%"), ("accepted", "accepted", ".0%")])
    print("coverage by cell:")
    print_table(table, [("frames", "frames", "d")] + [(f"c{a}", f"{a} deg", ".0%") for a in ANGLES]
                + [("headset_cov", "headset", ".0%")])
    limit = uncertainty.DEFAULT_MAX_DEG
    accepted = [r for r in rows if r["acceptable"]]
    wrong_yes = [r for r in accepted if r["error_deg"] > limit]
    unrefused = [r for r in rows if not r["refused"]]
    summary = {
        "pairs": len(rows), "coverage_all": _covered(rows), "coverage_unrefused": _covered(unrefused),
        "coverage_generator": _covered(gen),
        "coverage_headset": _covered([r for r in rows if r["kind"] != "generator"]),
        "median_error_deg": float(np.median([r["error_deg"] for r in rows])),
        "median_predicted_deg": float(np.median([r["predicted_deg"] for r in rows])),
        "accepted_fraction": len(accepted) / len(rows), "wrong_yes": len(wrong_yes),
        "wrong_yes_fraction_of_accepted": len(wrong_yes) / max(len(accepted), 1),
        "worst_accepted_error_deg": max([r["error_deg"] for r in accepted], default=float("nan")),
        "refused_fraction": float(np.mean([bool(r["refused"]) for r in rows])),
        "leans_on_3d_fraction": float(np.mean([r["leans_on_3d"] for r in rows])),
        "median_seconds": float(np.median([r["seconds"] for r in rows])), "wall_seconds": wall}
    print(f"coverage {summary['coverage_all']:.1%} of all {len(rows)} pairs ({summary['coverage_unrefused']:.1%} "
          f"of the unrefused; generator {summary['coverage_generator']:.1%}, "
          f"headset {summary['coverage_headset']:.1%}); "
          f"acceptable() at {limit:g} deg: {summary['accepted_fraction']:.0%} accepted, {len(wrong_yes)} wrong yes "
          f"(worst accepted error {summary['worst_accepted_error_deg']:.2f} deg); refused "
          f"{summary['refused_fraction']:.0%}; leaning on 3D {summary['leans_on_3d_fraction']:.0%}; "
          f"median {summary['median_seconds']:.2f} s per estimate")
    vt = []
    for v, rs in variants.items():
        e2 = [r["errors_deg"].get("2d_epipolar") for r in rs]
        vt.append({"variant": v, "pairs": len(rs),
                   "epi": float(np.median([e if e is not None else np.inf for e in e2])),
                   "epi_failed": sum(e is None for e in e2),
                   "comb": float(np.median([r["error_deg"] for r in rs])),
                   "comb_p90": float(np.percentile([r["error_deg"] for r in rs], 90)),
                   "cov": _covered(rs), "sec": float(np.median([r["seconds"] for r in rs]))})
    print("RANSAC variants, 80-frame generator pairs (median error deg):")
    print_table(vt, [("variant", "variant", ""), ("pairs", "pairs", "d"), ("epi", "2D epipol", ".2f"),
                     ("epi_failed", "2D failed", "d"), ("comb", "combined", ".2f"), ("comb_p90", "comb p90", ".2f"),
                     ("cov", "coverage", ".0%"), ("sec", "s/estimate", ".2f")])
    write_json("rotation_sweep.json", json_safe({
        "machine": machine(), "seed": seed, "pairs_per_cell": per_cell,
        "command": f"python -m bench.bench_rotation_sweep --pairs {per_cell} --seed {seed}",
        "note": "other work shared this 2-core machine; seconds are indicative only",
        "constants": _constants(), "summary": summary, "table": table, "ransac_variants": vt, "pairs": rows}))


if __name__ == "__main__":
    main()
