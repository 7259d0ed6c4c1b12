"""Inference speed of a bundle's dual-view graph: torch eager, ORT fp32 and ORT int8, both
trunks, beside the fp32 floor of this CPU; the engine's pre- and post-processing; ORT
session options; int8's accuracy change on a headset test split.

    .venv/bin/python -m bench.bench_inference --data data/h1 [--trunks light faithful]

Each engine runs in its own process (beside torch in one process, ORT's batch-1 pair time
rose from 35.5 to 60 ms), one after the other, after a warm-up; figures are medians (p50)
and 99th percentiles of per-call times. Per pair = both views and the fusion. The fp32
floor is the graph's MACs (2 views) x 2 FLOP / a measured fp32 GEMM rate (numpy matmul,
1024^3, all cores). Bundles for the benchmark are exported into runs/bench_inference/
(the light fp32 one is the shipped bundle; the faithful trunk is randomly initialised, as
its speed does not depend on its weights). Writes bench/results/inference.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import machine, print_table, write_json

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "runs" / "bench_inference"


def _percentiles(times_ms: list[float]) -> dict:
    return {"p50_ms": float(np.percentile(times_ms, 50)), "p99_ms": float(np.percentile(times_ms, 99)),
            "calls": len(times_ms)}


def _time(fn, seconds: float, min_calls: int, max_calls: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    times: list[float] = []
    t_end = time.perf_counter() + seconds
    while len(times) < min_calls or (time.perf_counter() < t_end and len(times) < max_calls):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return times


# --------------------------------------------------------------------------- workers (own process each)

def worker(kind: str, bundle: str, batches: list[int], seconds: float, options: dict) -> dict:
    """Time one engine on one bundle; returns {batch: timing}. kind: torch | ort | engine | gemm."""
    rng = np.random.default_rng(0)
    if kind == "gemm":
        a = rng.standard_normal((1024, 1024), dtype=np.float32)
        b = rng.standard_normal((1024, 1024), dtype=np.float32)
        t = _time(lambda: a @ b, 3.0, 10, 200)
        return {"gflops": 2 * 1024 ** 3 / (statistics.median(t) / 1000) / 1e9, **_percentiles(t)}
    out = {}
    if kind == "torch":
        import torch

        from adapter.checkpoint import load_checkpoint
        from adapter.export.graph import DualViewGraph
        from handpose.bundle import read_manifest

        model, _ = load_checkpoint(Path(bundle) / "checkpoint.pt")
        graph = DualViewGraph(model, read_manifest(bundle).rotation).eval()
        out["threads"] = torch.get_num_threads()
        for n in batches:
            v1 = torch.from_numpy((rng.uniform(size=(n, 3, 128, 128)) - 0.5).astype(np.float32))
            v2 = torch.from_numpy((rng.uniform(size=(n, 3, 128, 128)) - 0.5).astype(np.float32))
            m = torch.zeros(n)
            with torch.inference_mode():
                t = _time(lambda: graph(v1, v2, m), seconds, 3, 400)
            out[str(n)] = _percentiles(t)
        return out
    from service.engine import Engine, EngineOptions, PairInput, decode_image

    engine = Engine.load(bundle, EngineOptions(**options))
    engine.warmup()
    if kind == "ort":
        for n in batches:
            v1 = (rng.uniform(size=(n, 3, 128, 128)) - 0.5).astype(np.float32)
            v2 = (rng.uniform(size=(n, 3, 128, 128)) - 0.5).astype(np.float32)
            m = np.zeros(n, np.float32)
            out[str(n)] = _percentiles(_time(lambda: engine.run(v1, v2, m), seconds, 3, 400))
        return out
    # engine: predict() on the STB pair's full 640x480 images with boxes, against run() alone
    from adapter.paths import STB_DIR  # a path constant only: adapter.paths imports no torch

    boxes = (np.array([380.0, 260.0, 560.0, 440.0]), np.array([320.0, 260.0, 500.0, 440.0]))
    images = [decode_image((STB_DIR / f).read_bytes()) for f in ("BB_left_0.png", "BB_right_0.png")]
    for n in batches:
        pairs = [PairInput(images[0], images[1], boxes[0], boxes[1], left=True)] * n
        prepped = [engine.preprocess(p) for p in pairs]
        x1 = np.stack([p[0] for p in prepped])
        x2 = np.stack([p[1] for p in prepped])
        left = np.ones(n, bool)
        raw = engine.run(x1, x2, left.astype(np.float32))
        t_pre = _time(lambda: [engine.preprocess(p) for p in pairs], seconds / 3, 3, 200)
        t_run = _time(lambda: engine.run(x1, x2, left.astype(np.float32)), seconds / 3, 3, 200)
        t_post = _time(lambda: engine.postprocess(raw, left, np.full(n, 80.0), [p[2:] for p in prepped]),
                       seconds / 3, 3, 200)
        t_all = _time(lambda: engine.predict(pairs), seconds / 3, 3, 200)
        out[str(n)] = {"pre_ms": statistics.median(t_pre), "run_ms": statistics.median(t_run),
                       "post_ms": statistics.median(t_post), "predict_ms": statistics.median(t_all)}
    return out


def spawn(kind: str, bundle: str | None, batches: list[int], seconds: float, options: dict | None = None) -> dict:
    """Run `worker` in a fresh interpreter and return its JSON."""
    cmd = [sys.executable, "-m", "bench.bench_inference", "--worker", kind, "--bundle", str(bundle or ""),
           "--batches", *map(str, batches), "--seconds", str(seconds), "--options", json.dumps(options or {})]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"worker {kind} {bundle} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- bundles and accuracy

def bench_bundles(trunks: list[str], data: Path, calibration_pairs: int = 32) -> dict[tuple[str, str], Path]:
    """(trunk, precision) -> bundle folder, exported here unless already there."""
    import torch

    from adapter.detnet import FAITHFUL, DetNet
    from adapter.export.crops import data_parity_crops
    from adapter.export.int8 import calibration_crops
    from adapter.export.sources import project_source, published_source
    from adapter.export.write import write_bundle
    from adapter.paths import BUNDLES_DIR, DEFAULT_CHECKPOINT

    WORK.mkdir(parents=True, exist_ok=True)
    calib = calibration_crops(data, "adapt", calibration_pairs)
    parity = data_parity_crops(data, "adapt", ("top_left", "top_right"), 4)
    out: dict[tuple[str, str], Path] = {}
    for trunk in trunks:
        if trunk == "light":
            src = project_source(DEFAULT_CHECKPOINT, "stb", "identity")
            out[(trunk, "fp32")] = BUNDLES_DIR / (BUNDLES_DIR / "DEFAULT").read_text().strip()
        else:
            path = WORK / "faithful_random.pth"
            if not path.exists():
                torch.manual_seed(0)
                torch.save(DetNet(FAITHFUL).state_dict(), path)
            src = published_source(path, "bench", "identity", 0, None, 80.0)
        for precision in ("fp32", "int8"):
            if (trunk, precision) in out:
                continue
            bid = f"bench-{trunk}-{precision}"
            if not (WORK / bid / "manifest.json").exists():
                print(f"exporting {bid} ...", flush=True)
                write_bundle(src, WORK, precision, parity, calib if precision == "int8" else None, bid, force=True,
                             max_int8_change_mm=1e9)
            out[(trunk, precision)] = WORK / bid
    return out


def accuracy(bundles: dict[str, Path], data: Path) -> dict:
    """Mono-M / Dual-M of each bundle's engine on `data`'s test split (the stored crops, box =
    the crop itself), each pair of cameras; and `adapter evaluate`'s torch Mono-M on the same
    crops for the first bundle's checkpoint."""
    import cv2

    from adapter.checkpoint import load_checkpoint
    from adapter.data.datasets import SingleViewDataset, camera_pairs
    from adapter.evaluate import CameraPredictions, evaluate_pair, predict_split
    from service.engine import Engine, PairInput

    ds = SingleViewDataset(data, "test", mirror_left=False)
    items: dict[str, list] = {}
    for i in range(len(ds)):
        r = int(ds.rows[i])
        img = cv2.cvtColor(cv2.imread(str(Path(data) / str(ds.ann["image"][r])), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        items.setdefault(str(ds.ann["camera"][r]), []).append(
            (int(ds.ann["frame"][r]), img, str(ds.ann["side"][r]) == "left",
             ds.ann["joints_cam"][r].astype(np.float64)))
    box = np.array([-0.5, -0.5, 127.5, 127.5])
    res: dict = {"data": str(data), "split": "test", "crops": len(ds)}
    for name, path in bundles.items():
        engine = Engine.load(path)
        cams = {}
        for cam, rows in items.items():
            rows = sorted(rows, key=lambda t: t[0])
            outs = []
            for s in range(0, len(rows), 32):
                outs += engine.predict([PairInput(t[1], t[1], box, box, left=t[2]) for t in rows[s:s + 32]])
            cams[cam] = CameraPredictions(np.array([t[0] for t in rows]), np.stack([o.view1.joints_mm for o in outs]),
                                          np.stack([o.view1.confidence for o in outs]), np.stack([t[3] for t in rows]),
                                          np.ones((len(rows), 21), bool))
        pairs = {f"{a}-{b}": evaluate_pair(cams[a], cams[b]) for a, b in camera_pairs(data)}
        res[name] = {"mono_m": float(np.mean([p["mono_m"] for p in pairs.values()])),
                     "dual_m": float(np.mean([p["dual_m"] for p in pairs.values()])),
                     "pairs": {k: {"mono_m": v["mono_m"], "dual_m": v["dual_m"]} for k, v in pairs.items()}}
    first = next(iter(bundles.values()))
    model, _ = load_checkpoint(first / "checkpoint.pt")
    ref = predict_split(model, data, "test")
    pairs = [evaluate_pair(ref[a], ref[b]) for a, b in camera_pairs(data)]
    res["adapter_evaluate_torch"] = {"mono_m": float(np.mean([p["mono_m"] for p in pairs])),
                                     "dual_m": float(np.mean([p["dual_m"] for p in pairs]))}
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=ROOT / "data" / "h1", help="headset set: adapt (calibration), test")
    p.add_argument("--trunks", nargs="+", default=["light", "faithful"])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 16, 32])
    p.add_argument("--faithful-batches", type=int, nargs="+", default=[1, 8])
    p.add_argument("--seconds", type=float, default=6.0, help="timing budget per batch size (light)")
    p.add_argument("--skip-options", action="store_true")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--out", default="inference.json", help="file name under bench/results/")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--bundle", help=argparse.SUPPRESS)
    p.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.worker, a.bundle, a.batches, a.seconds, json.loads(a.options))))
        return 0
    info = machine()
    info["cpu_model"] = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                              if ln.startswith("model name")), "?")
    info["note"] = "other work shared the machine (2 cores for several sessions); see load_1min"
    import onnxruntime
    import torch

    from adapter.detnet import DetNet, config_for, count_macs

    info |= {"torch": torch.__version__, "onnxruntime": onnxruntime.__version__}
    bundles = bench_bundles(a.trunks, a.data)
    gemm = spawn("gemm", None, [1], 3.0)
    rows, record = [], {"machine": info, "gemm": gemm, "rows": [], "engine_overhead": {}, "ort_options": []}
    for trunk in a.trunks:
        macs = count_macs(DetNet(config_for(trunk)))
        floor_ms = 2 * 2 * macs / (gemm["gflops"] * 1e9) * 1000.0  # 2 views x 2 FLOP per MAC
        batches = a.batches if trunk == "light" else a.faithful_batches
        seconds = a.seconds if trunk == "light" else a.seconds / 3
        for engine, kind, prec in (("torch eager", "torch", "fp32"), ("ORT fp32", "ort", "fp32"),
                                   ("ORT int8", "ort", "int8")):
            print(f"timing {trunk} {engine} ...", flush=True)
            res = spawn(kind, str(bundles[(trunk, prec)]), batches, seconds)
            for n in batches:
                t = res[str(n)]
                row = {"trunk": trunk, "engine": engine, "batch": n, "ms_per_pair": t["p50_ms"] / n,
                       "p50_ms": t["p50_ms"], "p99_ms": t["p99_ms"], "pairs_per_s": 1000.0 * n / t["p50_ms"],
                       "floor_ms_per_pair": floor_ms, "x_floor": t["p50_ms"] / n / floor_ms,
                       "gmac_per_pair": 2 * macs / 1e9, "calls": t["calls"]}
                rows.append(row)
        print(f"timing {trunk} engine pre/post ...", flush=True)
        record["engine_overhead"][trunk] = spawn("engine", str(bundles[(trunk, "fp32")]), batches, seconds)
    record["rows"] = rows
    if not a.skip_options and "light" in a.trunks:
        for opts in ({}, {"intra_op_threads": 1}, {"intra_op_threads": 2}, {"graph_optimization": "extended"},
                     {"graph_optimization": "basic"}, {"execution_mode": "parallel"}):
            print(f"timing ORT options {opts} ...", flush=True)
            res = spawn("ort", str(bundles[("light", "fp32")]), [1, 8], a.seconds / 2, opts)
            record["ort_options"].append({"options": opts, "b1_p50_ms": res["1"]["p50_ms"],
                                          "b8_ms_per_pair": res["8"]["p50_ms"] / 8})
    print("accuracy on the test split ...", flush=True) if not a.skip_accuracy else None
    acc_bundles = {f"{t} {p}": bundles[(t, p)] for t in a.trunks if t == "light" for p in ("fp32", "int8")}
    if acc_bundles and not a.skip_accuracy:
        record["accuracy"] = accuracy(acc_bundles, a.data)
    record["machine"]["load_1min_end"] = round(os.getloadavg()[0], 2)
    print_table(rows, [("trunk", "trunk", ""), ("engine", "engine", ""), ("batch", "batch", "d"),
                       ("ms_per_pair", "ms/pair", ".1f"), ("p99_ms", "p99 ms", ".1f"),
                       ("pairs_per_s", "pairs/s", ".1f"), ("x_floor", "x floor", ".2f")])
    for trunk, ov in record["engine_overhead"].items():
        for n, t in ov.items():
            print(f"engine {trunk} batch {n}: pre {t['pre_ms'] / int(n):.2f} ms/pair, run {t['run_ms'] / int(n):.1f}, "
                  f"post {t['post_ms'] / int(n):.2f}, predict {t['predict_ms'] / int(n):.1f} ms/pair")
    for o in record["ort_options"]:
        print(f"ORT {o['options'] or 'default'}: batch 1 {o['b1_p50_ms']:.1f} ms, "
              f"batch 8 {o['b8_ms_per_pair']:.1f} ms/pair")
    if "accuracy" in record:
        acc = record["accuracy"]
        for name in acc_bundles:
            print(f"{name}: Mono-M {acc[name]['mono_m']:.2f} mm, Dual-M {acc[name]['dual_m']:.2f} mm")
        print(f"adapter evaluate (torch): Mono-M {acc['adapter_evaluate_torch']['mono_m']:.2f} mm")
    print(f"machine: {info}; GEMM {gemm['gflops']:.1f} GFLOP/s")
    write_json(a.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
