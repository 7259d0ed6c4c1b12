"""What a bundle is made from (`Source`): a checkpoint of this project (pre-trained with R
given, or adapted with its learned R) or a published S2DHand state dict (R from a file or
estimated on unlabeled pairs)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapter.checkpoint import CheckpointError, file_sha256, load_checkpoint, trained_frame
from adapter.detnet import DetNet
from adapter.export.crops import pair_crops
from handpose.bundle import BundleError
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM


@dataclass(frozen=True)
class Source:
    """What a bundle is made from: the model, R (x2 = R @ x1), the checkpoint to ship, provenance."""

    model: DetNet
    rotation: np.ndarray
    bone_mm: float
    checkpoint: Path
    layout: str
    provenance: dict
    parity_data: tuple[str, str, tuple[str, str]] | None  # (root, split, cams) of own pairs


def read_rotation(spec: str) -> np.ndarray:
    """'identity', or a file: .npy (3, 3), or JSON (a 3x3 list or {"rotation": 3x3})."""
    if spec == "identity":
        return np.eye(3)
    path = Path(spec)
    if not path.is_file():
        raise BundleError(f"{path}: rotation file not found (give 'identity', a .npy or a .json 3x3)", path)
    try:
        if path.suffix == ".npy":
            r = np.load(path, allow_pickle=False)
        else:
            data = json.loads(path.read_text())
            r = data["rotation"] if isinstance(data, dict) else data
        r = np.asarray(r, dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BundleError(f"{path}: cannot read a 3x3 rotation ({exc})", path) from None
    if r.shape != (3, 3) or np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(r) - 1) > 1e-4:
        raise BundleError(f"{path}: not a 3x3 rotation matrix (R R^T = I, det 1)", path)
    return r


@torch.no_grad()
def estimate_rotation_on(model: DetNet, root: str, split: str, cams: tuple[str, str], limit: int = 1000
                         ) -> tuple[np.ndarray, dict]:
    """R of a camera pair from the model's own predictions on unlabeled pairs
    (handpose.rotation.estimate_rotation, the robust 3D route; no intrinsics)."""
    from handpose.rotation import estimate_rotation

    v1, v2 = pair_crops(root, split, cams, limit)
    outs = []
    for views in (v1, v2):
        o = [model(torch.from_numpy(views[s:s + 32])) for s in range(0, len(views), 32)]
        outs.append((torch.cat([x.joints for x in o]).double().numpy(),
                     torch.cat([x.confidence for x in o]).double().numpy()))
    r, report = estimate_rotation(outs[0][0], outs[1][0], outs[0][1], outs[1][1])
    return r, {"method": report.method, "ok": bool(report.ok), "pairs": int(len(v1)), "data": str(root),
               "split": split, "cams": list(cams)}


def project_source(path: Path, layout: str | None, rotation: str | None) -> Source:
    """A checkpoint of this project: pre-trained (R given) or adapted (R from its state)."""
    model, payload = load_checkpoint(path)
    if trained_frame(payload) != "camera":
        raise BundleError(f"{path} gives joints in each crop's ray frame (trained or adapted with --frame "
                          "ray); a bundle's graph relates camera-frame joints and serving knows no crop "
                          "intrinsics yet: export a camera-frame model", path)
    bone = float(payload.get("reference_bone_mm", DEFAULT_REFERENCE_BONE_MM))
    prov: dict[str, Any] = {"source_checkpoint": path.name, "source_sha256": file_sha256(path),
                            "trunk_config": model.cfg.to_dict()}
    if "rotation" in payload:  # an adapted checkpoint (adapter.adapt writes adapted.pt)
        if rotation is not None:
            raise BundleError(f"{path} is adapted and carries its learned R; drop --rotation "
                              "(or export its pre-trained source instead)", path)
        r = torch.as_tensor(payload["rotation"]).double().numpy()
        cfg = payload.get("adapt_config") or {}
        cams = tuple(payload.get("cams") or cfg.get("cams") or ())
        prov.update({"kind": "adapted", "rotation_source": "adaptation",
                     "pre_trained_sha256": payload.get("source_sha256"), "adapt_config": cfg,
                     "pairs_fingerprint": payload.get("pairs_fingerprint"), "n_pairs": payload.get("n_pairs"),
                     "epochs": len(payload.get("history", []))})
        if payload.get("n_pairs") and cfg.get("batch_size"):
            prov["steps"] = prov["epochs"] * (int(payload["n_pairs"]) // int(cfg["batch_size"]))
        if "rotation0" in payload:
            prov["rotation0"] = torch.as_tensor(payload["rotation0"]).double().numpy().tolist()
        layout = layout or ("-".join(cams) if cams else None)
        data = (cfg.get("data"), cfg.get("split", "adapt"), cams) if cfg.get("data") and len(cams) == 2 else None
        if layout is None:
            raise BundleError(f"{path}: no camera names recorded; give --layout", path)
        return Source(model, r, bone, path, layout, prov, data)
    if rotation is None:
        raise BundleError(f"{path} is a pre-trained checkpoint without a learned R: give --rotation "
                          "identity|FILE", path)
    if layout is None:
        raise BundleError(f"{path}: give --layout (the camera pair's name, e.g. stb)", path)
    prov.update({"kind": "pretrained", "rotation_source": rotation})
    return Source(model, read_rotation(rotation), bone, path, layout, prov, None)


def published_source(path: Path, layout: str | None, rotation: str | None, root: int,
                     estimate: tuple[str, str, tuple[str, str]] | None, bone_mm: float) -> Source:
    """A published S2DHand state dict (faithful trunk), R from a file or estimated on pairs."""
    from adapter.detnet import load_reference_checkpoint

    if layout is None:
        raise BundleError(f"{path}: give --layout (the camera pair's name)", path)
    try:
        model = load_reference_checkpoint(path, root=root).eval()
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    prov: dict[str, Any] = {"kind": "published", "source_checkpoint": path.name, "source_sha256": file_sha256(path),
                            "root": root, "trunk_config": model.cfg.to_dict()}
    if (rotation is None) == (estimate is None):
        raise BundleError(f"{path}: give exactly one of --rotation and --estimate-rotation", path)
    if rotation is not None:
        r = read_rotation(rotation)
        prov["rotation_source"] = rotation
    else:
        r, info = estimate_rotation_on(model, *estimate)
        prov["rotation_source"] = "estimate_rotation"
        prov["rotation_estimate"] = info
    return Source(model, r, bone_mm, path, layout, prov, estimate)
