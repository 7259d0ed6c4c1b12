"""MediaPipe Hands on a set's crops, from the project's side: the side environment
(.venv-mediapipe, scripts/mediapipe-env) runs adapter/real_eval/mediapipe_runner.py in a
subprocess on the very crops the networks get; its answers are cached like
predict.model_predictions' (by the crops' and the runner's SHA-256). MediaPipe is never
imported here, and never a dependency of service/, the bundle or the default install.
"""

from __future__ import annotations

import hashlib
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from adapter.paths import REPO_ROOT
from adapter.real_eval.models import PREDICTIONS_DIR
from adapter.real_eval.sets import RealSet

SIDE_ENV = REPO_ROOT / ".venv-mediapipe"
RUNNER = Path(__file__).with_name("mediapipe_runner.py")
VERSION = "0.10.21"
_KEYS = ("world", "uv", "handedness", "handedness_score", "found", "attempt")


class SideEnvMissing(RuntimeError):
    """The side environment MediaPipe runs in is not there (make it with scripts/mediapipe-env)."""


def side_python(env: Path = SIDE_ENV) -> Path:
    """The side environment's interpreter; SideEnvMissing naming scripts/mediapipe-env if absent."""
    py = Path(env) / "bin" / "python"
    if not py.is_file():
        raise SideEnvMissing(f"MediaPipe's side environment is missing: {py} not found; make it with "
                             f"scripts/mediapipe-env (python3 -m venv .venv-mediapipe && .venv-mediapipe/bin/pip "
                             f"install mediapipe=={VERSION} numpy opencv-python-headless)")
    return py


def run_mediapipe(crops: np.ndarray, cache_dir: Path = PREDICTIONS_DIR, env: Path = SIDE_ENV,
                  timeout_s: float = 3600.0) -> dict[str, np.ndarray]:
    """MediaPipe Hands on crops (N, S, S, 3) uint8 RGB: world (N, 21, 3) mm, uv (N, 21, 2) crop
    px, handedness (N,) str (MediaPipe's mirrored-image label), handedness_score (N,), found
    (N,) bool, attempt (N,) int (mediapipe_runner's module doc); NaN where not found. Cached
    in `cache_dir` by the crops' and the runner's SHA-256."""
    crops = np.ascontiguousarray(crops, dtype=np.uint8)
    h = hashlib.sha256(RUNNER.read_bytes())
    h.update(str(crops.shape).encode() + crops.tobytes())
    cache = Path(cache_dir) / f"mediapipe_{h.hexdigest()[:20]}.npz"
    if not cache.is_file():
        py = side_python(env)
        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "crops.npz", Path(tmp) / "out.npz"
            np.savez(src, crops=crops)
            done = subprocess.run([str(py), str(RUNNER), str(src), str(dst)], capture_output=True, text=True,
                                  timeout=timeout_s)
            if done.returncode or not dst.is_file():
                raise RuntimeError(f"{RUNNER.name} in {env} ended with {done.returncode}: {done.stderr[-2000:]}")
            with np.load(dst, allow_pickle=False) as z:
                out = {k: z[k] for k in (*_KEYS, "version")}
        if str(out["version"]) != VERSION:
            raise RuntimeError(f"{env} holds mediapipe {out['version']}, the scorer is for {VERSION}: "
                               f"rerun scripts/mediapipe-env")
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **out)
    with np.load(cache, allow_pickle=False) as z:
        return {k: z[k] for k in _KEYS}


def mediapipe_set_predictions(s: RealSet, cache_dir: Path = PREDICTIONS_DIR, env: Path = SIDE_ENV) -> dict:
    """MediaPipe on every view's crops of a set, in predict.model_predictions' form
    ({"cams": {c: {frames, joints (F_c, 21, 3) mm wrist-aligned, conf None, uv (F_c, 21, 2)
    full-image px}}, "rotation": None}) plus per view `found` (F_c,) bool and `attempt`; the
    joints and uv of a crop where it found no hand are NaN. One subprocess for all views."""
    from handpose.crop import crop_to_full
    from handpose.geometry import wrist_align

    views = sorted(s.frames)
    res = run_mediapipe(np.concatenate([s.crops[c][0] for c in views]), cache_dir, env)
    out, start = {}, 0
    for c in views:
        n = len(s.frames[c])
        part = {k: v[start:start + n] for k, v in res.items()}
        start += n
        out[c] = {"frames": s.frames[c], "joints": wrist_align(part["world"]), "conf": None,
                  "uv": crop_to_full(part["uv"], s.crops[c][1]), "found": part["found"].astype(bool),
                  "attempt": part["attempt"], "handedness": part["handedness"]}
    return {"cams": out, "rotation": None}
