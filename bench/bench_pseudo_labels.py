"""S2DHand pseudo-labels (adapter.s2dhand): speed of the batched RGR, and label quality.

    .venv/bin/python -m bench.bench_pseudo_labels [--pairs 1000] [--batch 64] [--repeats 7]

On simulated teacher predictions (an articulated hand in two views related by a known R,
each view's non-root joints with 5-15 mm of error, a per-view scale error of ~3 % as from a
bone-normalised network output, and heatmap-like confidences that track the error):

1. Speed at batch 64, both variants in the same run, medians after a warm-up:
   (a) the batched ABM + RGR of `adapter.s2dhand.pseudo_labels` (RGR: batched L-BFGS with
       autograd gradients, 20 iterations), and RGR alone;
   (b) the reference's approach written here as the baseline: per pair
       scipy.optimize.minimize(method="BFGS", finite-difference gradients, maxiter=20) on
       the same objective (||R - rot(J1, J2)||_F with `handpose.geometry.kabsch`, the same
       variables: non-root joints in RMS-radius units, the same start).
   With each, the final objective (mean, median) as `rgr_objective` evaluates it. The
   baseline's per-call cost is `handpose.geometry.kabsch` (weights, centring, guards), a few
   times the reference's bare SVD, so the ratio to the reference's own 132 ms per pair is
   printed as well.
2. Pseudo-label error (mean per-joint error vs the simulated truth, mm, both views) of
   the teacher, ABM only (beta = inf, 1, e; RMS-radius vs least-squares vs bone-ratio scale), RGR only,
   and both (alpha = 0.7), with R from `initial_rotation` on the same pairs; and the same
   for worse teachers (evidence for the paper's Fig. 7 and Table 3).
Prints tables and writes bench/results/pseudo_labels.json. CPU load is recorded.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # per-core figures, and polite on a shared machine

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from adapter.s2dhand import attention_merge, initial_rotation, pseudo_labels, rgr_objective, rotation_refine  # noqa: E402
from bench.common import machine, print_table, write_json  # noqa: E402
from handpose.geometry import axis_angle_to_matrix, kabsch, rotation_angle  # noqa: E402

# A right hand, mm, wrist at the origin, palm in the x-y plane (fingers along +y); per
# finger: base joint, azimuth of its direction (degrees from +y), three segment lengths.
_BASES = np.array([[-20.0, 20.0, -8.0], [-22.0, 78.0, 0.0], [-2.0, 80.0, 0.0], [17.0, 75.0, 0.0],
                   [33.0, 66.0, 0.0]])
_AZIMUTH = np.array([-50.0, -8.0, 0.0, 8.0, 16.0])
_SEGMENTS = np.array([[32.0, 30.0, 25.0], [40.0, 24.0, 20.0], [45.0, 28.0, 22.0], [42.0, 27.0, 22.0],
                      [33.0, 20.0, 19.0]])
REFERENCE_RGR_MS_PER_PAIR = 132.0  # the reference code's RGR, as measured for the issue
R_TRUE = axis_angle_to_matrix(np.array([0.2, 1.0, 0.1]), 60.0)  # view 1 -> view 2


def simulate_hands(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 21, 3) mm in view 1: random flexion/abduction, hand size and orientation."""
    joints = np.zeros((n, 21, 3))
    for f in range(5):
        az = np.radians(_AZIMUTH[f] + rng.uniform(-12, 12, n))
        u = np.stack([np.sin(az), np.cos(az), np.zeros(n)], -1)
        z = np.array([0.0, 0.0, 1.0])
        lims = (50, 60, 45) if f == 0 else (80, 100, 70)
        theta = np.zeros(n)
        p = np.broadcast_to(_BASES[f], (n, 3)).copy()
        joints[:, 1 + 4 * f] = p
        for k in range(3):
            theta = theta + np.radians(rng.uniform(-10 if k == 0 else 0, lims[k], n))
            d = u * np.cos(theta)[:, None] + z * np.sin(theta)[:, None]
            p = p + _SEGMENTS[f, k] * d
            joints[:, 2 + 4 * f + k] = p
    joints *= rng.uniform(0.85, 1.15, (n, 1, 1))
    orient = axis_angle_to_matrix(rng.normal(size=(n, 3)), rng.uniform(0, 180, n))
    return joints @ np.swapaxes(orient, -1, -2)


def simulate_teacher(rng: np.random.Generator, truth: np.ndarray, err_mm: tuple[float, float] = (5.0, 15.0),
                     scale_sd: float = 0.03, occluded: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Root-relative teacher prediction and heatmap-like confidence (n, 21) of true joints.

    Each non-root joint gets an isotropic Gaussian error whose mean size is uniform in
    err_mm (the wrist is the origin of a root-relative output, hence exact), the view a
    global scale error (sd scale_sd), and a confidence that falls with the error size plus
    noise, clipped to [0, 1]. A fraction `occluded` of the joints instead gets 30-60 mm of
    error and a confidence in [0, 0.3] (a joint hidden in that view)."""
    n = len(truth)
    lo, hi = err_mm
    size = rng.uniform(lo, hi, (n, 21))
    conf = 0.9 - 0.6 * (size - lo) / max(hi - lo, 1e-9) + rng.normal(scale=0.08, size=size.shape)
    hidden = rng.random((n, 21)) < occluded
    size = np.where(hidden, rng.uniform(30.0, 60.0, (n, 21)), size)
    conf = np.clip(np.where(hidden, rng.uniform(0.0, 0.3, (n, 21)), conf), 0.0, 1.0)
    size[:, 0] = 0.0
    sigma = size / math.sqrt(8.0 / math.pi)  # mean norm of a 3D Gaussian = sigma * sqrt(8 / pi)
    pred = truth + rng.normal(size=truth.shape) * sigma[..., None]
    pred = pred * (1.0 + scale_sd * rng.normal(size=(n, 1, 1)))
    return pred, conf


def simulate(rng: np.random.Generator, n: int, err_mm: tuple[float, float] = (5.0, 15.0),
             occluded: float = 0.0) -> dict:
    g1 = simulate_hands(rng, n)
    g2 = g1 @ R_TRUE.T
    p1, c1 = simulate_teacher(rng, g1, err_mm, occluded=occluded)
    p2, c2 = simulate_teacher(rng, g2, err_mm, occluded=occluded)
    return dict(g1=g1, g2=g2, p1=p1, p2=p2, c1=c1, c2=c2)


def mpjpe(y1, y2, g1: np.ndarray, g2: np.ndarray) -> float:
    y1, y2 = np.asarray(y1, dtype=np.float64), np.asarray(y2, dtype=np.float64)
    return float((np.linalg.norm(y1 - g1, axis=-1).mean() + np.linalg.norm(y2 - g2, axis=-1).mean()) / 2)


# --------------------------------------------------------------------------- the baseline

def scipy_bfgs_refine(j1: np.ndarray, j2: np.ndarray, r: np.ndarray, maxiter: int = 20
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The reference's RGR: one scipy BFGS per pair, finite-difference gradients, on the
    same objective and variables as `rotation_refine` (non-root joints in RMS-radius units)."""
    out1, out2 = j1.copy(), j2.copy()
    for i in range(len(j1)):
        r1 = np.sqrt((j1[i] ** 2).sum(-1).mean())
        r2 = np.sqrt((j2[i] ** 2).sum(-1).mean())
        x0 = np.concatenate([j1[i, 1:] / r1, j2[i, 1:] / r2]).ravel()

        def objective(x: np.ndarray) -> float:
            p = x.reshape(40, 3)
            a = np.concatenate([np.zeros((1, 3)), p[:20]])
            b = np.concatenate([np.zeros((1, 3)), p[20:]])
            return float(np.linalg.norm(r - kabsch(a, b), "fro"))

        x = minimize(objective, x0, method="BFGS", options={"maxiter": maxiter}).x.reshape(40, 3)
        out1[i, 1:], out2[i, 1:] = x[:20] * r1, x[20:] * r2
    return out1, out2


def time_interleaved(fns: list, repeats: int, warmup: int = 2) -> list[dict]:
    """Like bench.common.time_call for several functions at once, their calls alternating,
    so a change of machine load during the run hits them all alike. Medians in ms."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1000.0)
    return [{"median_ms": statistics.median(ts), "min_ms": min(ts), "max_ms": max(ts), "repeats": repeats}
            for ts in times]


def _stats(f: torch.Tensor) -> dict:
    f = np.asarray(f, dtype=np.float64)
    return {"mean": float(f.mean()), "median": float(np.median(f)), "max": float(f.max())}


# --------------------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=1000, help="simulated pairs for label quality")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=15, help="timed runs of the batched variant")
    ap.add_argument("--baseline-repeats", type=int, default=3, help="timed runs of the scipy baseline")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # the comparison is per core; the baseline is single-threaded
    rng = np.random.default_rng(args.seed)
    info = machine()

    sim = simulate(rng, args.pairs)
    p1, p2, c1, c2, g1, g2 = (torch.as_tensor(sim[k]) for k in ("p1", "p2", "c1", "c2", "g1", "g2"))
    r0 = initial_rotation(p1, p2)
    r0_err = float(rotation_angle(r0.numpy(), R_TRUE))

    # 1. speed at batch B, both variants in the same run
    b = args.batch
    j1, j2, k1, k2 = p1[:b], p2[:b], c1[:b], c2[:b]
    t_both, t_rgr = time_interleaved([lambda: pseudo_labels(j1, j2, k1, k2, r0),
                                      lambda: rotation_refine(j1, j2, r0, iters=20)], args.repeats)
    r0n = r0.numpy()
    scipy_bfgs_refine(j1.numpy()[:2], j2.numpy()[:2], r0n)  # warm-up
    times = []
    for _ in range(args.baseline_repeats):
        t0 = time.perf_counter()
        b1, b2 = scipy_bfgs_refine(j1.numpy(), j2.numpy(), r0n)
        times.append((time.perf_counter() - t0) * 1000.0)
    t_scipy = {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times),
               "repeats": args.baseline_repeats}
    y1, y2 = rotation_refine(j1, j2, r0, iters=20)
    f_start, f_ours, f_scipy = rgr_objective(j1, j2, r0), rgr_objective(y1, y2, r0), rgr_objective(b1, b2, r0)
    speed_rows = []
    for name, t, f in [("(a) batched ABM + RGR", t_both, f_ours), ("    batched RGR only", t_rgr, f_ours),
                       ("(b) scipy BFGS per pair", t_scipy, f_scipy), ("    start (teacher)", None, f_start)]:
        row = {"variant": name, "ms_per_batch": t["median_ms"] if t else float("nan"),
               "pairs_per_s": b / t["median_ms"] * 1000.0 if t else float("nan"),
               "obj_mean": float(f.mean()), "obj_median": float(f.median())}
        speed_rows.append(row)
    speedup = t_scipy["median_ms"] / t_both["median_ms"]
    load_end = os.getloadavg()[:2]
    print(f"\nRGR speed, batch {b}, torch threads 1 (load at start {info['load_1min']}, "
          f"at end {load_end[0]:.2f}); objective ||R - rot(J1, J2)||_F")
    print_table(speed_rows, [("variant", "variant (one batch)     ", "<24"), ("ms_per_batch", "ms/batch", ".1f"),
                             ("pairs_per_s", "pairs/s", ".1f"), ("obj_mean", "obj mean", ".2e"),
                             ("obj_median", "obj median", ".2e")])
    per_pair_ms = t_both["median_ms"] / b
    ref = REFERENCE_RGR_MS_PER_PAIR
    print(f"speed-up of (a) over (b): {speedup:.0f}x; (a) takes {per_pair_ms:.2f} ms per pair "
          f"({ref / per_pair_ms:.0f}x under the reference's own {ref:.0f} ms per pair for its RGR, "
          f"measured on other hardware)")
    disp = float((np.linalg.norm(y1.numpy() - j1.numpy(), axis=-1).mean()
                  + np.linalg.norm(y2.numpy() - j2.numpy(), axis=-1).mean()) / 2)
    disp_scipy = float((np.linalg.norm(b1 - j1.numpy(), axis=-1).mean()
                        + np.linalg.norm(b2 - j2.numpy(), axis=-1).mean()) / 2)

    # 2. label quality on all pairs
    def quality(s: dict, r: torch.Tensor) -> list[dict]:
        q1, q2, d1, d2, t1, t2 = (torch.as_tensor(s[k]) for k in ("p1", "p2", "c1", "c2", "g1", "g2"))
        rows = [("teacher prediction", (q1, q2))]
        rows.append(("ABM beta=inf, rms scale", attention_merge(q1, q2, d1, d2, r)))
        rows.append(("ABM beta=inf, lsq scale", attention_merge(q1, q2, d1, d2, r, scale="lsq")))
        rows.append(("ABM beta=inf, bone ratio", attention_merge(q1, q2, d1, d2, r, scale="bone")))
        rows.append(("ABM beta=e, rms scale", attention_merge(q1, q2, d1, d2, r, beta=math.e)))
        rows.append(("ABM beta=1, rms scale", attention_merge(q1, q2, d1, d2, r, beta=1.0)))
        rows.append(("RGR only", rotation_refine(q1, q2, r)))
        rows.append(("ABM+RGR a=0.7, rms", pseudo_labels(q1, q2, d1, d2, r)))
        rows.append(("ABM+RGR a=0.7, lsq", pseudo_labels(q1, q2, d1, d2, r, scale="lsq")))
        rows.append(("ABM+RGR a=0.7, bone", pseudo_labels(q1, q2, d1, d2, r, scale="bone")))
        return [{"label": name, "mpjpe_mm": mpjpe(y[0], y[1], t1.numpy(), t2.numpy())} for name, y in rows]

    quality_main = quality(sim, r0)
    quality_true_r = quality(sim, torch.as_tensor(R_TRUE))
    print(f"\nPseudo-label error, {args.pairs} simulated pairs, teacher error 5-15 mm per joint; "
          f"R0 from initial_rotation ({r0_err:.2f} deg from the truth) and the true R")
    rows = [{"label": q["label"], "r0": q["mpjpe_mm"], "rtrue": t["mpjpe_mm"]}
            for q, t in zip(quality_main, quality_true_r)]
    print_table(rows, [("label", "pseudo-label (Table 3 row)", "<26"), ("r0", "mm (R0)", ".2f"),
                       ("rtrue", "mm (true R)", ".2f")])

    sweep = []
    for lo, hi, occ in [(5.0, 15.0, 0.0), (15.0, 30.0, 0.0), (30.0, 60.0, 0.0), (5.0, 15.0, 0.15)]:
        s = simulate(np.random.default_rng(args.seed + int(lo) + int(100 * occ)), max(args.pairs // 2, 64),
                     (lo, hi), occluded=occ)
        r = initial_rotation(torch.as_tensor(s["p1"]), torch.as_tensor(s["p2"]))
        q = {row["label"]: row["mpjpe_mm"] for row in quality(s, r)}
        sweep.append({"teacher_err_mm": f"{lo:.0f}-{hi:.0f}" + (f" +{occ:.0%} occl" if occ else ""),
                      "r0_err_deg": float(rotation_angle(r.numpy(), R_TRUE)),
                      "teacher": q["teacher prediction"], "abm": q["ABM beta=inf, rms scale"],
                      "abm_lsq": q["ABM beta=inf, lsq scale"], "abm_b1": q["ABM beta=1, rms scale"],
                      "rgr": q["RGR only"], "both": q["ABM+RGR a=0.7, rms"],
                      "abm_bone": q["ABM beta=inf, bone ratio"]})
    print("\nBy teacher quality (Fig. 7 analogue), mm; occl: joints hidden in one view (30-60 mm, low confidence)")
    print_table(sweep, [("teacher_err_mm", "teacher error (mm)", "<18"), ("r0_err_deg", "R0 deg", ".2f"),
                        ("teacher", "teacher", ".2f"), ("abm", "ABM", ".2f"), ("abm_lsq", "ABM lsq", ".2f"),
                        ("abm_b1", "ABM b=1", ".2f"),
                        ("rgr", "RGR", ".2f"), ("both", "ABM+RGR", ".2f"), ("abm_bone", "ABM bone", ".2f")])

    write_json("pseudo_labels.json", {
        "command": "python -m bench.bench_pseudo_labels " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": info, "load_at_end": [round(v, 2) for v in load_end], "torch_threads": 1,
        "simulation": {"pairs": args.pairs, "teacher_err_mm": [5, 15], "view_scale_sd": 0.03,
                       "R_true_deg": float(rotation_angle(R_TRUE)), "R0_err_deg": r0_err, "seed": args.seed},
        "speed": {"batch": b, "iters": 20, "rows": speed_rows, "speedup_a_over_b": speedup,
                  "batched_ms_per_pair": per_pair_ms, "reference_rgr_ms_per_pair": REFERENCE_RGR_MS_PER_PAIR,
                  "batched_abm_rgr": t_both, "batched_rgr": t_rgr, "scipy_bfgs": t_scipy,
                  "objective_start": _stats(f_start), "objective_batched": _stats(f_ours),
                  "objective_scipy": _stats(f_scipy),
                  "mean_joint_displacement_mm": {"batched": disp, "scipy": disp_scipy}},
        "quality_mm": {"R0": quality_main, "R_true": quality_true_r, "by_teacher_error": sweep},
    })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
