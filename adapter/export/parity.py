"""Parity: ONNX Runtime's outputs of a bundle graph against torch's (the network per view and
adapter.s2dhand.attention_merge), with argmax flips allowed only at near-ties. A bundle that
fails is refused (adapter.export.write)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapter.detnet import DetNet
from adapter.export.crops import ParityCrops
from handpose.bundle import OUTPUTS
from handpose.crop import HEATMAP_SIZE, INPUT_SIZE
from handpose.pose import effective_rotation

PARITY_TOL = 1e-3      # bone units (about 0.08 mm at an 80 mm bone)
NEAR_TIE = 1e-4        # heatmap top-1 minus top-2 below this: the argmax may flip (counted, not hidden)


def cpu_session(path: Path):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def run_session(session, crops: ParityCrops, batch: int = 16) -> dict[str, np.ndarray]:
    """All outputs of a bundle graph on `crops`, in batches."""
    parts: dict[str, list[np.ndarray]] = {name: [] for name in OUTPUTS}
    for s in range(0, len(crops), batch):
        feeds = {"view1": crops.view1[s:s + batch], "view2": crops.view2[s:s + batch],
                 "mirrored": crops.mirrored[s:s + batch]}
        for name, value in zip(OUTPUTS, session.run(list(OUTPUTS), feeds)):
            parts[name].append(value)
    return {k: np.concatenate(v) for k, v in parts.items()}


@torch.no_grad()
def torch_reference(model: DetNet, rotation: np.ndarray, crops: ParityCrops, batch: int = 16) -> dict[str, np.ndarray]:
    """The same outputs from torch: the network per view and adapter.s2dhand.attention_merge
    (beta=inf, scale="rms") with R, or M R M for mirrored pairs; plus each view's heatmap
    top-1 minus top-2 gap (near-ties), as `gap1`, `gap2`."""
    from adapter.s2dhand import attention_merge

    model.eval()
    out: dict[str, list[np.ndarray]] = {}

    def add(name: str, value: torch.Tensor | np.ndarray) -> None:
        out.setdefault(name, []).append(np.asarray(value, dtype=np.float64))

    for s in range(0, len(crops), batch):
        js, cs = [], []
        for k, views in (("1", crops.view1), ("2", crops.view2)):
            o = model(torch.from_numpy(np.ascontiguousarray(views[s:s + batch])))
            j = (o.joints - o.joints[:, :1]).double()
            top2 = o.heatmaps.flatten(2).topk(2, dim=-1).values
            add("joints" + k, j)
            add("confidence" + k, o.confidence)
            add("peaks" + k, (o.peaks.double() + 0.5) * (INPUT_SIZE / HEATMAP_SIZE) - 0.5)
            add("gap" + k, (top2[..., 0] - top2[..., 1]).double())
            js.append(j)
            cs.append(o.confidence.double())
        r = torch.from_numpy(effective_rotation(rotation, crops.mirrored[s:s + batch] > 0.5))
        f1, f2 = attention_merge(js[0], js[1], cs[0], cs[1], r, beta=float("inf"), scale="rms")
        add("fused1", f1)
        add("fused2", f2)
    return {k: np.concatenate(v) for k, v in out.items()}


def parity_report(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], tol: float = PARITY_TOL,
                  near_tie: float = NEAR_TIE) -> dict[str, Any]:
    """Compare a graph's outputs with torch's. A joint whose 2D peak differs is an argmax flip;
    flips are allowed only at near-ties (heatmap top-1 - top-2 < near_tie) and are counted.
    Joints and peaks are compared where the argmax agrees, fused joints on pairs without any
    flip (one joint's flip moves the pair's scale) and without a confidence near-tie between
    the views (which view the merge picks); confidences everywhere. ok: all within tol."""
    report: dict[str, Any] = {"tolerance_bone_units": tol, "near_tie": near_tie, "pairs": int(len(ref["joints1"]))}
    flips_all = np.zeros(ref["joints1"].shape[:2], bool)
    unexplained = 0
    for k in ("1", "2"):
        flip = np.any(ref["peaks" + k] != got["peaks" + k], axis=-1)
        near = ref["gap" + k] < near_tie
        flips_all |= flip
        unexplained += int((flip & ~near).sum())
        same = ~flip
        report[f"view{k}"] = {
            "argmax_flips": int(flip.sum()), "near_ties": int(near.sum()),
            "joints_max_abs": float(np.abs(ref["joints" + k] - got["joints" + k])[same].max(initial=0.0)),
            "confidence_max_abs": float(np.abs(ref["confidence" + k] - got["confidence" + k]).max())}
    pair_ok = ~flips_all.any(-1)
    view_tie = np.abs(ref["confidence1"] - ref["confidence2"]) < 1e-5
    use = pair_ok[:, None] & ~view_tie.any(-1, keepdims=True)
    use = np.broadcast_to(use, view_tie.shape)
    fused = max(float(np.abs(ref[f] - got[f]).max(-1)[use].max(initial=0.0)) for f in ("fused1", "fused2"))
    report.update({"fused_max_abs": fused, "fused_pairs_compared": int(use.any(-1).sum()),
                   "pairs_with_flips": int((~pair_ok).sum()), "unexplained_flips": unexplained})
    worst = max(report["view1"]["joints_max_abs"], report["view2"]["joints_max_abs"],
                report["view1"]["confidence_max_abs"], report["view2"]["confidence_max_abs"], fused)
    report["max_abs"] = worst
    report["ok"] = bool(worst <= tol and unexplained == 0 and report["fused_pairs_compared"] > 0)
    return report
