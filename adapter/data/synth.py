"""Generate the synthetic data sets on disk (format: docs/data.md).

    python -m adapter.data synth --domain headset --rig rigs/headset1.json --frames 2000 --out data/h1
    python -m adapter.data synth --domain source --count 20000 --out data/source

Deterministic by seed: sample i (a source crop, or a headset frame with all its cameras)
draws everything from generators seeded by (seed, domain, i[, camera]), so the number of
worker processes changes nothing, and the same seed writes the same bytes (PNGs, the
annotation archives with fixed time stamps, meta.json without times).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from adapter.errors import PlacementError

from .render import View, render_view
from .rig import Rig, load_rig, parse_rig
from .scenes import sample_headset_scene, sample_source_scene

GENERATOR_VERSION = "1.0.0"
DOMAINS = ("source", "headset")
HEADSET_SPLITS = ("adapt", "test", "train")
SOURCE_SPLITS = ("train", "test")
_DOMAIN_CODE = {"source": 0, "headset": 1}
# Per-crop arrays in annotations.npz: name -> (dtype, shape after N).
ANNOTATION_FIELDS = {
    "image": ("U", ()), "frame": (np.int64, ()), "camera": ("U", ()), "side": ("U", ()),
    "joints_cam": (np.float32, (21, 3)), "uv": (np.float32, (21, 2)),
    "uv_full": (np.float32, (21, 2)), "box": (np.float32, (4,)),
    "crop_affine": (np.float32, (2, 3)), "K": (np.float32, (3, 3)),
    "extrinsic": (np.float32, (3, 4)), "visible": (bool, (21,)),
    "occluded": (bool, (21,)), "pose_source": ("U", ()), "view_kind": ("U", ()),
}


@dataclass
class Config:
    domain: str
    out: Path
    seed: int = 0
    rig: dict | None = None          # rig JSON (headset)
    splits: dict = field(default_factory=dict)  # split -> count (frames or crops)
    left_fraction: float = 0.0       # share of left hands (CLI: 0 headset, 0.5 source)
    stb_fraction: float = 0.5
    object_prob: float | None = None
    workers: int = 1
    png_compression: int = 3
    gray: bool | None = None         # None: the domain's default (headset gray, source RGB)

    @property
    def is_gray(self) -> bool:
        return self.domain == "headset" if self.gray is None else self.gray


def split_sizes(total: int, test_frac: float, train_frac: float | None, domain: str
                ) -> dict[str, int]:
    """Split counts: headset -> adapt / test / train frames; source -> train / test crops."""
    if total < 1:
        raise ValueError("the count must be at least 1")
    if domain == "headset":
        n_test = int(round(total * test_frac))
        n_train = int(round(total * (train_frac or 0.0)))
        n_adapt = total - n_test - n_train
        if n_adapt < 0 or min(test_frac, train_frac or 0.0) < 0:
            raise ValueError("--test-frac + --train-frac must be within [0, 1]")
        return {"adapt": n_adapt, "test": n_test, "train": n_train}
    n_test = int(round(total * test_frac))
    if not 0 <= n_test <= total:
        raise ValueError("--test-frac must be within [0, 1]")
    return {"train": total - n_test, "test": n_test}


_ATTEMPTS = 5  # a sample whose placement fails (rare) is redrawn from a derived seed


def sample_rng(seed: int, domain: str, index: int, camera: int | None = None,
               retry: int = 0) -> np.random.Generator:
    """The generator of sample `index` (and of one of its cameras): independent of order.
    retry > 0: the derived generator of a redraw after a failed placement."""
    key = [int(seed), _DOMAIN_CODE[domain], int(index)]
    if camera is not None:
        key.append(int(camera) + 1)
    elif retry:
        key += [0, int(retry)]
    return np.random.default_rng(np.random.SeedSequence(key))


def _record(view: View, image: str, frame: int, camera: str, side: str, pose: str,
            view_kind: str) -> dict:
    return {"image": image, "frame": frame, "camera": camera, "side": side,
            "joints_cam": view.joints_cam, "uv": view.uv, "uv_full": view.uv_full,
            "box": view.box, "crop_affine": view.crop_affine, "K": view.K,
            "extrinsic": view.extrinsic, "visible": view.visible, "occluded": view.occluded,
            "pose_source": pose, "view_kind": view_kind}


def _write_png(path: Path, image: np.ndarray, compression: int) -> None:
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, compression]):
        raise OSError(f"cannot write {path}")


_RIG_CACHE: dict[str, Rig] = {}


def _rig(spec: dict) -> Rig:
    key = json.dumps(spec, sort_keys=True)
    if key not in _RIG_CACHE:
        _RIG_CACHE[key] = parse_rig(spec)
    return _RIG_CACHE[key]


def render_headset_frame(cfg: Config, split: str, frame: int) -> list[dict]:
    """Render one synchronised frame for every camera of the rig; write its PNGs."""
    rig = _rig(cfg.rig)
    kw = {} if cfg.object_prob is None else {"object_prob": cfg.object_prob}
    for attempt in range(_ATTEMPTS):
        rng = sample_rng(cfg.seed, "headset", frame, retry=attempt)
        side = "left" if rng.uniform() < cfg.left_fraction else "right"
        try:
            scene, pose = sample_headset_scene(rng, rig, side, cfg.stb_fraction,
                                               gray=cfg.is_gray, **kw)
            break
        except PlacementError:
            if attempt == _ATTEMPTS - 1:
                raise
    records = []
    for ci, cam in enumerate(rig.cameras):
        view = render_view(scene, cam.R, cam.t, cam.K, (cam.width, cam.height), "headset",
                           sample_rng(cfg.seed, "headset", frame, ci))
        rel = f"{split}/images/{frame:06d}_{cam.name}.png"
        _write_png(cfg.out / rel, view.image, cfg.png_compression)
        records.append(_record(view, rel, frame, cam.name, side, pose, "headset"))
    return records


def render_source_sample(cfg: Config, split: str, index: int) -> list[dict]:
    """Render one labelled single-view crop of the source domain; write its PNG."""
    kw = {} if cfg.object_prob is None else {"object_prob": cfg.object_prob}
    for attempt in range(_ATTEMPTS):
        rng = sample_rng(cfg.seed, "source", index, retry=attempt)
        side = "left" if rng.uniform() < cfg.left_fraction else "right"
        try:
            scene, K, pose, kind = sample_source_scene(rng, side, cfg.stb_fraction,
                                                       gray=cfg.is_gray, **kw)
            break
        except PlacementError:
            if attempt == _ATTEMPTS - 1:
                raise
    view = render_view(scene, np.eye(3), np.zeros(3), K, (640, 480), "source",
                       sample_rng(cfg.seed, "source", index, 0))
    rel = f"{split}/images/{index:06d}_cam.png"
    _write_png(cfg.out / rel, view.image, cfg.png_compression)
    return [_record(view, rel, index, "cam", side, pose, kind)]


def _task(args) -> list[dict]:
    cfg, split, index = args
    fn = render_headset_frame if cfg.domain == "headset" else render_source_sample
    return fn(cfg, split, index)


def _plan(cfg: Config) -> list[tuple[str, int]]:
    """(split, index) of every sample; indices are global, in split order."""
    order = HEADSET_SPLITS if cfg.domain == "headset" else SOURCE_SPLITS
    tasks, start = [], 0
    for split in order:
        n = cfg.splits.get(split, 0)
        tasks += [(split, start + i) for i in range(n)]
        start += n
    return tasks


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez_compressed, but with fixed zip time stamps so equal data -> equal bytes."""
    tmp = path.with_suffix(".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    os.replace(tmp, path)


def stack_records(records: list[dict]) -> dict[str, np.ndarray]:
    out = {}
    for name, (dtype, shape) in ANNOTATION_FIELDS.items():
        values = [r[name] for r in records]
        if dtype == "U":
            out[name] = np.array(values, dtype=str) if values else np.zeros(0, dtype="<U1")
        else:
            out[name] = np.array(values, dtype=dtype).reshape((len(values),) + shape)
    return out


def _init_worker() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    cv2.setNumThreads(1)


def generate(cfg: Config, progress: bool = True) -> dict:
    """Render every split of `cfg` into cfg.out; returns the meta dict (also meta.json)."""
    if cfg.domain not in DOMAINS:
        raise ValueError(f"unknown domain {cfg.domain!r}; expected one of {DOMAINS}")
    if cfg.domain == "headset" and cfg.rig is None:
        raise ValueError("the headset domain needs a rig (--rig)")
    out = Path(cfg.out)
    cfg.out = out
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out} already holds a data set (meta.json); use --force "
                              "to replace it")
    tasks = _plan(cfg)
    for split in {s for s, _ in tasks}:
        (out / split / "images").mkdir(parents=True, exist_ok=True)
    crops_per_task = len(_rig(cfg.rig).cameras) if cfg.domain == "headset" else 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks) * crops_per_task, unit="crop", file=sys.stderr,
                   desc=f"{cfg.domain} -> {out}")
    t0 = time.perf_counter()
    by_split: dict[str, list[dict]] = {s: [] for s, _ in tasks}
    args = [(cfg, s, i) for s, i in tasks]
    if cfg.workers > 1 and len(tasks) > 1:
        # Spawned workers import numpy afresh with BLAS/OpenMP limited to one thread each.
        saved = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                "MKL_NUM_THREADS")}
        for v in saved:
            os.environ[v] = "1"
        try:
            ctx = mp.get_context("spawn")
            with ctx.Pool(cfg.workers, initializer=_init_worker) as pool:
                chunk = max(1, min(8, len(tasks) // (cfg.workers * 8)))
                for (split, _), recs in zip(tasks, pool.imap(_task, args, chunksize=chunk)):
                    by_split[split] += recs
                    if bar:
                        bar.update(len(recs))
        finally:
            for v, val in saved.items():
                if val is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = val
    else:
        for (split, _), a in zip(tasks, args):
            recs = _task(a)
            by_split[split] += recs
            if bar:
                bar.update(len(recs))
    if bar:
        bar.close()
    elapsed = time.perf_counter() - t0
    counts = {}
    for split, recs in by_split.items():
        save_npz(out / split / "annotations.npz", stack_records(recs))
        counts[split] = {"frames" if cfg.domain == "headset" else "samples":
                         len({r["frame"] for r in recs}), "crops": len(recs)}
    meta = {
        "format": "s2dhand-synth",
        "generator_version": GENERATOR_VERSION,
        "domain": cfg.domain,
        "seed": cfg.seed,
        "splits": counts,
        "crop_size": 128,
        "channels": 1 if cfg.is_gray else 3,
        "cameras": _rig(cfg.rig).names if cfg.domain == "headset" else ["cam"],
        "rig": cfg.rig,
        "options": {"left_fraction": cfg.left_fraction, "stb_fraction": cfg.stb_fraction,
                    "object_prob": cfg.object_prob, "gray": cfg.is_gray},
        "labels_note": ("adapt: labels are stored for evaluation only; PairDataset never "
                        "yields them" if cfg.domain == "headset" else "all splits labelled"),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    meta["_elapsed_s"] = elapsed
    return meta


def synth_config(args: argparse.Namespace) -> Config:
    """The generator's Config from `python -m adapter.data synth`'s options (adapter/data/__main__.py):
    the split sizes from --frames / --count and the fractions, the per-domain defaults, the rig read."""
    total = args.frames if args.domain == "headset" else args.count
    if total is None:
        raise SystemExit(f"--{'frames' if args.domain == 'headset' else 'count'} is required "
                         f"for the {args.domain} domain")
    test_frac = args.test_frac if args.test_frac is not None else (
        0.2 if args.domain == "headset" else 0.05)
    train_frac = args.train_frac if args.train_frac is not None else 0.2
    rig = None
    if args.domain == "headset":
        if not args.rig:
            raise SystemExit("--rig is required for the headset domain")
        rig = load_rig(args.rig).spec
    return Config(domain=args.domain, out=Path(args.out), seed=args.seed, rig=rig,
                  splits=split_sizes(total, test_frac, train_frac, args.domain),
                  left_fraction=args.left_frac if args.left_frac is not None else (
                      0.0 if args.domain == "headset" else 0.5),
                  stb_fraction=args.stb_frac, object_prob=args.object_prob,
                  workers=args.workers or (os.cpu_count() or 1),
                  gray=None if args.color is None else args.color == "gray")


def main_synth(args) -> int:
    cfg = synth_config(args)
    if args.force and Path(cfg.out).exists():
        out = Path(cfg.out)
        # Only ever delete a generated set (or an empty folder), never an arbitrary folder.
        if not (out / "meta.json").exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} is not a generated data set (no meta.json); "
                                  "refusing to delete it with --force")
        shutil.rmtree(out)
    meta = generate(cfg, progress=not args.quiet)
    crops = sum(s["crops"] for s in meta["splits"].values())
    el = meta["_elapsed_s"]
    vis = []
    for split in meta["splits"]:
        with np.load(cfg.out / split / "annotations.npz") as z:
            if len(z["visible"]):
                vis.append(z["visible"])
    vis_frac = float(np.concatenate(vis).mean()) if vis else float("nan")
    print(f"wrote {crops} crops to {cfg.out} in {el:.1f} s "
          f"({crops / max(el, 1e-9):.1f} crops/s, {cfg.workers} workers)")
    for split, c in meta["splits"].items():
        print(f"  {split:6s} {c}")
    print(f"  visible joints: {100 * vis_frac:.1f} %  (domain {cfg.domain}, seed {cfg.seed})")
    return 0
