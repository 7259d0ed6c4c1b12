"""The label-free check a re-adapted model must pass before it goes live (issue 16).

    python -m adapter check --new runs/job/adapt/adapted.pt --base models/bundles/ID/source.pt \
        --data data/pairs_rig2 [--intrinsics layout.json] [--out check.json]

On pairs of the new layout held out from the adaptation, the new model (its network and its
learned R) is compared with the fair baseline: the active network with its R re-initialised
on the new pairs (the adaptation's own R0: the active bundle's R belongs to the old layout and
would lose almost always; its figures are reported as ``active_as_is`` for the record). The
measures need no labels:

- agreement_mm: mean joint distance between view 1's joints mapped with R and view 2's
  (J1 @ R.T vs J2, wrist-aligned, mm), the cross-view consensus the fused output rests on;
- disagreement_deg: median angle between each pair's Kabsch rotation and R;
- epipolar_px: median Sampson error of the 2D peaks under R (translation direction fitted
  on the held-out pairs), where the layout's intrinsics and the crops' transforms are known;
- confidence: mean heatmap maximum over joints, views and pairs.

The rule (CheckRule): better than the baseline on at least one measure by more than its
tolerance, worse on none by more than its tolerance. A model that agrees by collapsing to a
fixed hand is caught by the confidence measure and, where intrinsics exist, the epipolar one.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapter.checkpoint import load_checkpoint
from adapter.detnet import DetNet
from adapter.predict import ViewPrediction, predict_crops
from handpose.crop import crop_to_full
from handpose.epipolar import epipolar_errors, translation_given_rotation
from handpose.geometry import kabsch, rotation_angle

CROPS_FILE = "crops.json"  # optional in a folder of pairs: {NAME: {"view1": 2x3, "view2": 2x3}} full -> crop px


@dataclass(frozen=True)
class CheckRule:
    """Per measure, the difference below which new and baseline count as equal: agreement_mm
    (mm), disagreement_deg (degrees), epipolar (relative), confidence (absolute). The new
    model is accepted when it is better than the baseline on at least one measure by more than
    its tolerance and worse on none by more than its tolerance (with a few held-out pairs every
    measure is noisy; no single one decides)."""

    agreement_mm: float = 0.5
    disagreement_deg: float = 1.0
    epipolar: float = 0.05
    confidence: float = 0.01


def split_holdout(n: int, every: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Indices (adapt, held out) of n pairs: every `every`-th pair (4, 9, 14, ...) held out,
    interleaved so both halves span the recording. Deterministic: a resumed job splits alike."""
    idx = np.arange(n)
    held = (idx % every) == every - 1
    return idx[~held], idx[held]


@torch.no_grad()
def predict_views(model: DetNet, images1: torch.Tensor, images2: torch.Tensor, bone_mm: float,
                  batch: int = 32) -> tuple[ViewPrediction, ViewPrediction]:
    """Both views of uint8 crops (N, 3, S, S) -> per view: joints (N, 21, 3) mm wrist-aligned,
    confidence (N, 21), uv (N, 21, 2) crop px."""
    out = []
    for images in (images1, images2):
        parts = [predict_crops(model, images[i:i + batch].permute(0, 2, 3, 1).numpy(), bone_mm=bone_mm)
                 for i in range(0, len(images), batch)]
        out.append(ViewPrediction(*(np.concatenate([getattr(p, k) for p in parts])
                                    for k in ("joints", "confidence", "uv"))))
    return out[0], out[1]


def label_free_figures(v1: ViewPrediction, v2: ViewPrediction, r: np.ndarray,
                       uv_full: tuple[np.ndarray, np.ndarray] | None = None,
                       intrinsics: tuple[np.ndarray, np.ndarray] | None = None,
                       min_joint_confidence: float = 0.0) -> dict[str, Any]:
    """The check's measures for one model on N pairs: predictions v1, v2, its R (3, 3) with
    x2 = R @ x1; uv_full (N, 21, 2) px per view and intrinsics (K1, K2) for the epipolar one."""
    r = np.asarray(r, dtype=np.float64)
    agreement = float(np.linalg.norm(v1.joints @ r.T - v2.joints, axis=-1).mean())
    rots = kabsch(v1.joints, v2.joints, v1.confidence * v2.confidence)
    dis = rotation_angle(r[None], rots)
    figures = {"pairs": int(len(v1.joints)), "agreement_mm": agreement,
               "disagreement_deg": float(np.median(dis)), "disagreement_mean_deg": float(dis.mean()),
               "confidence": float((v1.confidence.mean() + v2.confidence.mean()) / 2.0), "epipolar_px": None}
    if uv_full is not None and intrinsics is not None:
        ok = (v1.confidence > min_joint_confidence) & (v2.confidence > min_joint_confidence)
        if ok.sum() >= 8:
            k1, k2 = intrinsics
            t = translation_given_rotation(uv_full[0][ok], uv_full[1][ok], k1, k2, r)
            per_pair = [float(np.median(epipolar_errors(uv_full[0][i][ok[i]], uv_full[1][i][ok[i]], k1, k2, r, t)))
                        for i in range(len(ok)) if ok[i].sum() >= 3]
            figures["epipolar_px"] = float(np.median(per_pair)) if per_pair else None
    return figures


def decide(new: dict, base: dict, rule: CheckRule = CheckRule()) -> tuple[bool, list[str]]:
    """Accept `new` over `base` (figures of label_free_figures)? Returns (accepted, reasons):
    the measures it lost on, or "no measure better" when it won none."""
    # (name, new - base in "worse" direction, tolerance); lower is better except confidence.
    diffs = [("agreement_mm", new["agreement_mm"] - base["agreement_mm"], rule.agreement_mm),
             ("disagreement_deg", new["disagreement_deg"] - base["disagreement_deg"], rule.disagreement_deg),
             ("confidence", base["confidence"] - new["confidence"], rule.confidence)]
    if new.get("epipolar_px") is not None and base.get("epipolar_px") is not None:
        diffs.append(("epipolar_px", (new["epipolar_px"] - base["epipolar_px"]) / max(base["epipolar_px"], 1e-9),
                      rule.epipolar))
    worse = [f"{k} worse: {new[k]:.3f} vs the baseline's {base[k]:.3f}" for k, d, tol in diffs if d > tol]
    better = [k for k, d, tol in diffs if d < -tol]
    if not better:
        worse.append("no measure better than the baseline beyond its tolerance")
    return not worse, worse


def read_crop_affines(root: str | Path, names: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """The folder's crops.json as (N, 2, 3) full -> crop affines per view, in `names` order;
    None when the folder has none or it misses a name."""
    path = Path(root) / CROPS_FILE
    if not path.is_file():
        return None
    try:
        crops = json.loads(path.read_text())
        a1 = np.array([crops[n]["view1"] for n in names], dtype=np.float64)
        a2 = np.array([crops[n]["view2"] for n in names], dtype=np.float64)
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: needs {{NAME: {{'view1': 2x3, 'view2': 2x3}}}} for every pair ({exc})") from exc
    if a1.shape != (len(names), 2, 3) or a2.shape != a1.shape:
        raise ValueError(f"{path}: each crop transform must be 2x3")
    return a1, a2


def parse_intrinsics(spec: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """{"K1": 3x3, "K2": 3x3[, "image_size1": [w, h], ...]} (the bundle manifest's and the
    layout registration's form) -> (K1, K2); None for None."""
    if not spec:
        return None
    try:
        k = tuple(np.asarray(spec[key], dtype=np.float64).reshape(3, 3) for key in ("K1", "K2"))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"intrinsics need K1 and K2 as 3x3 lists ({exc})") from exc
    return k  # type: ignore[return-value]


def run_check(new_checkpoint: str | Path, base_checkpoint: str | Path, images1: torch.Tensor,
              images2: torch.Tensor, affines: tuple[np.ndarray, np.ndarray] | None = None,
              intrinsics: tuple[np.ndarray, np.ndarray] | None = None,
              base_rotation: np.ndarray | None = None, active_rotation: np.ndarray | None = None,
              rule: CheckRule = CheckRule()) -> dict[str, Any]:
    """The check on held-out uint8 crops (N, 3, S, S) per view. The baseline's R is
    `base_rotation`, else the new checkpoint's rotation0 (R re-initialised on the new pairs
    from the active network: the adaptation's starting point). active_rotation: the active
    bundle's own R (for the record; default the base checkpoint's, else identity).
    affines (N, 2, 3) per view.
    Returns the figures: new, baseline, active_as_is, accepted, reasons, rule."""
    new_model, new_payload = load_checkpoint(new_checkpoint)
    base_model, base_payload = load_checkpoint(base_checkpoint)
    r_new = np.asarray(new_payload["rotation"], dtype=np.float64)
    r_base = np.asarray(base_rotation if base_rotation is not None else new_payload["rotation0"], dtype=np.float64)
    if active_rotation is None:
        active_rotation = base_payload.get("rotation", np.eye(3))
    r_active = np.asarray(active_rotation, dtype=np.float64)

    def figures(model, payload, rs):
        v1, v2 = predict_views(model, images1, images2, float(payload.get("reference_bone_mm", 80.0)))
        uv = None if affines is None else (crop_to_full(v1.uv, affines[0]), crop_to_full(v2.uv, affines[1]))
        return [label_free_figures(v1, v2, r, uv, intrinsics) for r in rs]

    (new,) = figures(new_model, new_payload, [r_new])
    base, active = figures(base_model, base_payload, [r_base, r_active])
    accepted, reasons = decide(new, base, rule)
    return {"new": new, "baseline": base, "active_as_is": active, "accepted": accepted, "reasons": reasons,
            "rule": asdict(rule), "rotation_new_vs_baseline_deg": float(rotation_angle(r_new, r_base))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m adapter check", description=__doc__.splitlines()[0])
    p.add_argument("--new", required=True, help="the adapted checkpoint (adapt's adapted.pt)")
    p.add_argument("--base", required=True, help="the active bundle's source checkpoint")
    p.add_argument("--data", required=True, help="folder of pairs of the new layout (view1/, view2/[, crops.json])")
    p.add_argument("--holdout-every", type=int, default=5,
                   help="check on every N-th pair (the ones the worker held out of adaptation); 1: all pairs")
    p.add_argument("--intrinsics", help="JSON file {K1, K2} (3x3 each) for the epipolar measure")
    p.add_argument("--out", help="write the figures here as JSON")
    a = p.parse_args(argv)
    from adapter.adapt import load_pairs
    from adapter.data.datasets import FolderPairDataset

    pairs = load_pairs(a.data, "adapt", ("view1", "view2"))
    held = split_holdout(len(pairs), a.holdout_every)[1] if a.holdout_every > 1 else np.arange(len(pairs))
    names = FolderPairDataset(a.data).names
    affines = read_crop_affines(a.data, [names[int(pairs.frames[i])] for i in held])
    intr = parse_intrinsics(json.loads(Path(a.intrinsics).read_text())) if a.intrinsics else None
    idx = torch.from_numpy(held)
    result = run_check(a.new, a.base, pairs.images1[idx], pairs.images2[idx], affines, intr)
    text = json.dumps(result, indent=2)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)
    return 0 if result["accepted"] else 3


if __name__ == "__main__":
    sys.exit(main())


def write_pair_folder(root: str | Path, split: str, cams: tuple[str, str], out: str | Path,
                      limit: int = 0) -> dict[str, Any]:
    """A generated headset split's pairs as a plain folder of pairs (the upload format):
    out/view1/NAME.png, out/view2/NAME.png, out/crops.json (full -> crop affines), and the
    cameras' intrinsics {K1, K2, image_size1, image_size2} returned (what a device registers
    with PUT /v1/layout). Nothing else of the labels is written."""
    import shutil

    from adapter.data.datasets import PairDataset, read_meta

    ds = PairDataset(root, split, cams[0], cams[1], labels=False)
    out = Path(out)
    (out / "view1").mkdir(parents=True, exist_ok=True)
    (out / "view2").mkdir(parents=True, exist_ok=True)
    ann, crops = ds.ann, {}
    n = len(ds) if not limit else min(limit, len(ds))
    for i in range(n):
        name = f"{ds.frames[i]:06d}"
        entry = {}
        for v, r in (("view1", ds.pairs[i][0]), ("view2", ds.pairs[i][1])):
            shutil.copyfile(Path(root) / str(ann["image"][r]), out / v / f"{name}.png")
            entry[v] = np.asarray(ann["crop_affine"][r], dtype=float).tolist()
        crops[name] = entry
    (out / CROPS_FILE).write_text(json.dumps(crops))
    meta = read_meta(root)
    cams_spec = {c["name"]: c for c in meta["rig"]["cameras"]}
    r1, r2 = ds.pairs[0]
    return {"K1": np.asarray(ann["K"][r1], dtype=float).tolist(), "K2": np.asarray(ann["K"][r2], dtype=float).tolist(),
            "image_size1": cams_spec[cams[0]]["image_size"], "image_size2": cams_spec[cams[1]]["image_size"]}
