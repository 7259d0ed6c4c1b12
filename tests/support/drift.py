"""How far a recomputed fixture is from its recording: the measures the reproducibility tests
compare against their tolerances, and that `bench/bench_isa_drift.py` reports for each
instruction-set setting.

A fixture recorded on one CPU is recomputed on another with other SIMD kernels (numpy's exp
and sin, OpenBLAS's and MKL's GEMM, oneDNN's convolutions, OpenCV's resampling): the same
algebra in another order of floating-point operations. So floats are compared to a
tolerance set from measured drift, never bit for bit; integers, booleans and strings stay
exact unless a measurement says otherwise.

- a float array's drift is max |got - want| / max |want| (relative to the array's scale, so
  an entry near 0 of a rotation matrix does not blow up);
- an 8-bit image's drift is (largest difference in grey levels, number of values that
  differ);
- anything else is the number of elements that differ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImageDrift:
    max_levels: int      # largest |got - want| over the image's values, grey levels
    values: int          # how many of its values (pixels x channels) differ at all

    def within(self, max_levels: int, values: int) -> bool:
        return self.max_levels <= max_levels and self.values <= values


def float_drift(got: np.ndarray, want: np.ndarray) -> float:
    """max |got - want| / max |want| over an array (0 when both are all zero; inf on a shape
    change or where one is finite and the other not)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        return float("inf")
    if not np.array_equal(np.isfinite(got), np.isfinite(want)) or \
            not np.array_equal(got[~np.isfinite(got)], want[~np.isfinite(want)]):
        return float("inf")
    fin = np.isfinite(want)
    if not fin.any():
        return 0.0
    scale = float(np.abs(want[fin]).max())
    err = float(np.abs(got[fin] - want[fin]).max())
    return err / scale if scale > 0 else (0.0 if err == 0 else float("inf"))


def image_drift(got: np.ndarray, want: np.ndarray) -> ImageDrift:
    """Grey-level drift of two uint8 images of one shape (a shape change: 255 levels, every
    value)."""
    if got.shape != want.shape:
        return ImageDrift(255, max(got.size, want.size))
    diff = np.abs(got.astype(np.int16) - want.astype(np.int16))
    return ImageDrift(int(diff.max(initial=0)), int((diff > 0).sum()))


def exact_drift(got: np.ndarray, want: np.ndarray) -> int:
    """Elements that differ (the larger size where shapes differ)."""
    got, want = np.asarray(got), np.asarray(want)
    if got.shape != want.shape:
        return max(got.size, want.size)
    return int((got != want).sum())


def json_float_drifts(got, want, where: str = "") -> dict[str, float]:
    """Drift of every float in a JSON-like value, grouped by path with the indices below the
    first list removed (`steps[2].loss`, `rotation[0][]`): each group is one array for
    `float_drift`, and a log's records stay apart (drift grows step by step as training
    amplifies it). Non-float leaves that differ, and missing keys, count as inf. Keys only in
    `got` (settings added since) are ignored."""
    pairs: dict[str, tuple[list[float], list[float]]] = {}
    bad: dict[str, float] = {}

    def walk(g, w, path: str) -> None:
        if isinstance(w, dict):
            if not isinstance(g, dict):
                bad[path] = float("inf")
                return
            for k, v in w.items():
                if k not in g:
                    bad[f"{path}.{k}"] = float("inf")
                else:
                    walk(g[k], v, f"{path}.{k}")
        elif isinstance(w, list):
            if not isinstance(g, list) or len(g) != len(w):
                bad[path] = float("inf")
                return
            nested = "[" in path
            for i, (gi, wi) in enumerate(zip(g, w)):
                walk(gi, wi, f"{path}[]" if nested else f"{path}[{i}]")
        elif isinstance(w, float) and isinstance(g, (int, float)) and not isinstance(g, bool):
            a, b = pairs.setdefault(path, ([], []))
            a.append(float(g))
            b.append(w)
        elif g != w:
            bad[path] = float("inf")

    walk(got, want, where)
    out = {path: float_drift(np.array(g), np.array(w)) for path, (g, w) in pairs.items()}
    out.update(bad)
    return out
