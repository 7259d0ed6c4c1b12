"""How far the recorded fixtures drift when SIMD features are taken away (a smaller CPU).

    .venv/bin/python -m bench.bench_isa_drift            # every setting, about 4 minutes on 2 cores
    .venv/bin/python -m bench.bench_isa_drift --only native aten-default
    .venv/bin/python -m bench.bench_isa_drift --record     # every setting; rewrites the drift files

The reproducibility tests (tests/adapter/test_render_reference.py, tests/adapter/test_adapt_log.py) compare a
recomputation to outputs recorded on one machine. Another CPU runs other kernels: numpy's
SIMD exp and sin, OpenBLAS's and MKL's GEMM and LAPACK, oneDNN's convolutions, ATen's
vectorised loops, OpenCV's resampling. Each library can be told to use fewer instruction-set
features than the CPU has, which is what a smaller CPU does, so each setting below recomputes
both fixtures in a fresh process with one library held back (and one with all of them), and
reports the largest drift from the recording. `--record` writes the largest drift over all
settings beside each fixture (tests/fixtures/*.drift.json); the tests' tolerances are 10x
those figures.
A setting the CPU or a library does not support is reported as such (the features it would
take away are not there to take). Writes bench/results/isa_drift.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import machine, print_table, write_json

ROOT = Path(__file__).resolve().parents[1]

# One library held back per setting; names as each library documents them.
_OPENCV_ALL = "AVX2,FMA3,FP16,AVX,POPCNT,SSE4.2,SSE4.1"  # OpenCV's names; SSE3 is its baseline
SETTINGS: dict[str, dict[str, str]] = {
    "native": {},
    "aten-default": {"ATEN_CPU_CAPABILITY": "default"},        # torch's vectorised loops, no AVX
    "aten-avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "onednn-avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},              # convolutions
    "onednn-avx": {"ONEDNN_MAX_CPU_ISA": "AVX"},
    "onednn-sse41": {"ONEDNN_MAX_CPU_ISA": "SSE41"},
    "mkl-avx": {"MKL_ENABLE_INSTRUCTIONS": "AVX"},              # torch's BLAS and LAPACK
    "mkl-sse42": {"MKL_ENABLE_INSTRUCTIONS": "SSE4_2"},
    "numpy-no-x86v3": {"NPY_DISABLE_CPU_FEATURES": "X86_V3"},   # numpy's AVX2 / FMA loops
    "openblas-sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},  # numpy's BLAS / LAPACK, AVX
    "openblas-nehalem": {"OPENBLAS_CORETYPE": "Nehalem"},          # SSE4.2
    "opencv-sse3": {"OPENCV_CPU_DISABLE": _OPENCV_ALL},
}
SETTINGS["all-smallest"] = {**SETTINGS["aten-default"], **SETTINGS["onednn-sse41"], **SETTINGS["mkl-sse42"],
                            **SETTINGS["numpy-no-x86v3"], **SETTINGS["openblas-nehalem"],
                            **SETTINGS["opencv-sse3"]}


def emit(out: Path) -> None:
    """In this process (whatever its environment): both fixtures' recomputations, written to
    out/render.npz and out/adapt_log.json."""
    import torch

    from tests.adapter.test_adapt_log import run_tiny
    from tests.adapter.test_render_reference import render_outputs

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        np.savez_compressed(out / "render.npz", **render_outputs(Path(d) / "render"))
        log = run_tiny(Path(d) / "adapt")
    (out / "adapt_log.json").write_text(json.dumps(log))
    (out / "capability.json").write_text(json.dumps(kernels(torch)))


def kernels(torch) -> dict[str, str]:
    """Which kernels this process's libraries picked: what a setting actually changed."""
    import ctypes

    import cv2
    from numpy._core._multiarray_umath import __cpu_features__

    libs = sorted((Path(np.__file__).parent.parent / "numpy.libs").glob("libscipy_openblas*"))
    corename = "?"
    if libs:
        get = getattr(ctypes.CDLL(str(libs[0])), "scipy_openblas_get_corename64_", None)
        if get is not None:
            get.restype = ctypes.c_char_p
            corename = get().decode()
    return {"aten": torch.backends.cpu.get_cpu_capability(), "openblas": corename,
            "numpy_x86_v3": str(__cpu_features__.get("X86_V3")),
            "opencv": " ".join(f for f in cv2.getCPUFeaturesLine().split() if not f.endswith("?"))}


def measure(name: str, env: dict[str, str], work: Path) -> dict:
    """One setting: recompute in a fresh process, compare to the recorded fixtures."""
    from tests.adapter.test_adapt_log import FIXTURE as LOG_FIXTURE
    from tests.adapter.test_adapt_log import comparable_fixture
    from tests.adapter.test_render_reference import drifts, load_fixture
    from tests.support.drift import ImageDrift, json_float_drifts

    out = work / name
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "bench.bench_isa_drift", "--emit", str(out)], cwd=ROOT,
                          env={**os.environ, **env, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode:
        return {"setting": name, "env": env, "error": proc.stderr.strip().splitlines()[-1:]}
    want = load_fixture()
    want.pop("versions")
    with np.load(out / "render.npz", allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    render = drifts(got, want)
    images = {k: d for k, d in render.items() if isinstance(d, ImageDrift)}
    floats = {k: d for k, d in render.items() if isinstance(d, float)}
    exact = {k: d for k, d in render.items() if not isinstance(d, (ImageDrift, float))}
    log = json_float_drifts(json.loads((out / "adapt_log.json").read_text()), comparable_fixture(LOG_FIXTURE))
    worst = max(log, key=log.get)
    worst_image = max(images, key=lambda k: (images[k].max_levels, images[k].values))
    return {"setting": name, "env": env, "seconds": round(seconds, 1),
            **{f"kernel_{k}": v for k, v in json.loads((out / "capability.json").read_text()).items()},
            "image_max_levels": max(d.max_levels for d in images.values()),
            "image_max_values": max(d.values for d in images.values()),
            "images_changed": sum(d.max_levels > 0 for d in images.values()),
            "worst_image": worst_image,
            "render_float_drift": max(floats.values()), "worst_render_float": max(floats, key=floats.get),
            "render_exact_differences": sum(exact.values()),
            "exact_changed": sorted(k for k, d in exact.items() if d),
            "log_float_drift": log[worst], "worst_log_float": worst, "log_drifts": log}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(SETTINGS), help="these settings only")
    ap.add_argument("--record", action="store_true",
                    help="write the largest drift beside each fixture (tests/fixtures/*.drift.json)")
    ap.add_argument("--emit", type=Path, help=argparse.SUPPRESS)  # the child process's side
    args = ap.parse_args(argv)
    if args.emit:
        emit(args.emit)
        return 0
    names = args.only or list(SETTINGS)
    rows = []
    with tempfile.TemporaryDirectory(prefix="isa-drift-") as work:
        for i, name in enumerate(names, 1):
            print(f"[{i}/{len(names)}] {name} {SETTINGS[name] or '(as the CPU is)'}", flush=True)
            rows.append(measure(name, SETTINGS[name], Path(work)))
            if "error" in rows[-1]:
                print(f"  failed: {rows[-1]['error']}")
    ok = [r for r in rows if "error" not in r]
    print_table(ok, [("setting", "setting", ""), ("kernel_aten", "aten", ""), ("kernel_openblas", "openblas", ""),
                     ("image_max_levels", "img levels", "d"), ("image_max_values", "img values", "d"),
                     ("images_changed", "imgs changed", "d"), ("render_float_drift", "render float", ".1e"),
                     ("render_exact_differences", "exact diffs", "d"), ("log_float_drift", "log float", ".1e"),
                     ("seconds", "s", ".0f")])
    if ok:
        print(f"largest drift: images {max(r['image_max_levels'] for r in ok)} levels on "
              f"{max(r['image_max_values'] for r in ok)} values of one image, render floats "
              f"{max(r['render_float_drift'] for r in ok):.1e}, adaptation log "
              f"{max(r['log_float_drift'] for r in ok):.1e}, exact labels "
              f"{max(r['render_exact_differences'] for r in ok)} differences")
    write_json("isa_drift.json", {"machine": machine(), "rows": rows})
    if args.record:
        if len(ok) != len(rows) or args.only:
            print("not recorded: --record needs every setting, each run without error")
            return 1
        record(ok)
    return 0 if len(ok) == len(rows) else 1


def record(rows: list[dict]) -> None:
    """The largest drift over the settings, beside each fixture, for its test's tolerances."""
    from tests.adapter.test_adapt_log import DRIFT as LOG_DRIFT_FILE
    from tests.adapter.test_render_reference import DRIFT as RENDER_DRIFT_FILE

    made = {"command": "python -m bench.bench_isa_drift --record", "machine": machine(),
            "settings": {r["setting"]: r["env"] for r in rows}}
    groups = sorted({k for r in rows for k in r["log_drifts"]})
    log = {k: max(r["log_drifts"].get(k, 0.0) for r in rows) for k in groups}
    LOG_DRIFT_FILE.write_text(json.dumps({**made, "drift": log}, indent=1) + "\n")
    render = {"image_max_levels": max(r["image_max_levels"] for r in rows),
              "image_max_values": max(r["image_max_values"] for r in rows),
              "float": max(r["render_float_drift"] for r in rows),
              "exact_differences": max(r["render_exact_differences"] for r in rows)}
    RENDER_DRIFT_FILE.write_text(json.dumps({**made, "drift": render}, indent=1) + "\n")
    for path in (LOG_DRIFT_FILE, RENDER_DRIFT_FILE):
        print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    sys.exit(main())
