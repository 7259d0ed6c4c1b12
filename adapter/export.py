"""Export a DetNet and its camera pair's rotation R as a model bundle (handpose/bundle.py).

    python -m adapter export --checkpoint models/pretrained/detnet_light.pt --layout stb \
        --rotation identity --out models/bundles                     # a pre-trained model, R given
    python -m adapter export --checkpoint runs/adapt_h1/adapted.pt --out models/bundles
                                                                     # an adapted one, its learned R
    python -m adapter export --published ckp_detnet_37.pth --layout h1 \
        --estimate-rotation data/h1 --cams top_left top_right       # a published S2DHand checkpoint

The bundle's model.onnx is ONE graph for a batch of pairs: inputs view1, view2 (N, 3, 128,
128) float32 crops in [-0.5, 0.5] and mirrored (N,) float32 (1 where both crops were
mirrored, a left hand); outputs per view, in the frame of the crop the network saw, the
wrist-aligned joints in bone units (N, 21, 3), the heatmap maxima (N, 21) and the peaks in
crop px (N, 21, 2), and the fused joints in view 1's and view 2's frame (N, 21, 3), merged as
adapter.s2dhand.attention_merge(..., beta=inf, scale="rms") merges, with R (x2 = R @ x1) a
graph initializer and M R M (M = diag(-1, 1, 1)) for mirrored pairs. Un-mirroring and mm are
handpose.pose's job, shared with the torch path.

Before anything is written, ONNX Runtime must match torch on crops at hand (`parity`);
a bundle that fails is refused. Then the hand-presence rule behind every answer's
`hand_found` / `quality` is measured on the written graph (adapter/presence.py: hand and
background crops, real where ../shared has them, STB and synthetic always) and stored as
the manifest's `hand_presence`; the command prints its rates. The folder is written under a temporary name and renamed,
so a crash never leaves a half bundle. --precision int8 writes an ONNX Runtime static QDQ
quantisation (per-channel weights) calibrated on unlabeled headset crops; its change
against the fp32 graph is measured and recorded instead of the fp32 parity.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from adapter.checkpoint import CheckpointError, file_sha256, load_checkpoint, save_checkpoint, trained_frame
from adapter.detnet import DetNet
from adapter.presence import PresenceCrops, default_presence_crops, measure_presence
from handpose.bundle import (CHECKPOINT_FILE, INPUTS, MANIFEST, MODEL_FILE, OUTPUTS, SCHEMA_VERSION,
                             BundleError, Manifest, rotation_fields, valid_bundle_id,
                             json_safe, verify_bundle, write_json_atomic)
from handpose.clock import utc_now
from handpose.crop import HEATMAP_SIZE, INPUT_SIZE, NORMALISATION
from handpose.pose import MIRROR, effective_rotation
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM, JOINT_NAMES, REFERENCE_BONE

OPSET = 18
DEFAULT_FILE = "DEFAULT"  # models/bundles/DEFAULT holds the shipped bundle's id
PARITY_TOL = 1e-3      # bone units (about 0.08 mm at an 80 mm bone)
NEAR_TIE = 1e-4        # heatmap top-1 minus top-2 below this: the argmax may flip (counted, not hidden)
_EPS = 1e-12           # the guard of adapter.s2dhand.relative_scale
_FLIP = torch.tensor([[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]])  # sign pattern of M R M


class DualViewGraph(nn.Module):
    """The bundle's graph as a torch module (see the module docstring for I/O)."""

    def __init__(self, model: DetNet, rotation: np.ndarray):
        super().__init__()
        self.model = model.eval()
        # A buffer becomes a graph initializer named "rotation": the learned R is part of the model.
        self.register_buffer("rotation", torch.as_tensor(np.asarray(rotation), dtype=torch.float32).clone())
        self.register_buffer("mirror_sign", _FLIP.clone())
        self.eval()  # the exporter traces the module as it is: BatchNorm must use its running statistics

    def forward(self, view1: torch.Tensor, view2: torch.Tensor, mirrored: torch.Tensor
                ) -> tuple[torch.Tensor, ...]:
        n = view1.shape[0]
        out = self.model(torch.cat([view1, view2]))  # one pass for both views: better batching
        joints = out.joints - out.joints[:, :1]      # wrist-aligned (a checkpoint may use root 9)
        peaks = (out.peaks.to(joints.dtype) + 0.5) * (INPUT_SIZE / HEATMAP_SIZE) - 0.5  # crop px
        j1, j2, c1, c2 = joints[:n], joints[n:], out.confidence[:n], out.confidence[n:]
        # M R M = R * sign for mirrored pairs, R otherwise, selected per pair.
        m = mirrored.to(joints.dtype).reshape(-1, 1, 1)
        sign = 1.0 + m * (self.mirror_sign - 1.0)
        r = self.rotation * sign                         # (N, 3, 3)
        # attention_merge(beta=inf, scale="rms"): the more confident view per joint (ties 0.5/0.5),
        # view 2 brought to view 1's RMS size, fused in view 1, mapped to view 2 and scaled back.
        top1 = (c1 >= c2).to(joints.dtype)
        top2 = (c2 >= c1).to(joints.dtype)
        w1 = (top1 / (top1 + top2)).unsqueeze(-1)
        w2 = (top2 / (top1 + top2)).unsqueeze(-1)
        na2 = (j1 * j1).sum((-2, -1))
        nb2 = (j2 * j2).sum((-2, -1))
        ok = (na2 > _EPS) & (nb2 > _EPS)
        s = torch.where(ok, torch.sqrt(na2 / nb2.clamp_min(_EPS)), torch.ones_like(na2)).reshape(-1, 1, 1)
        fused1 = w1 * j1 + w2 * torch.matmul(s * j2, r)
        fused2 = torch.matmul(fused1, r.transpose(-1, -2)) / s
        return j1, c1, peaks[:n], j2, c2, peaks[n:], fused1, fused2


def export_onnx(graph: DualViewGraph, path: Path) -> None:
    """torch.onnx dynamo export with a dynamic batch, checked by onnx.checker."""
    import onnx

    # Two DISTINCT example tensors: given the same object twice, (x, x), the exporter produced a
    # graph whose outputs no longer matched torch (confidences off by 0.17); distinct ones match.
    g = torch.Generator().manual_seed(0)
    ex1 = torch.rand(2, 3, INPUT_SIZE, INPUT_SIZE, generator=g) - 0.5
    ex2 = torch.rand(2, 3, INPUT_SIZE, INPUT_SIZE, generator=g) - 0.5
    exm = torch.tensor([0.0, 1.0])
    batch = torch.export.Dim("batch", min=1, max=4096)
    program = torch.onnx.export(graph, (ex1, ex2, exm), dynamo=True, external_data=False, opset_version=OPSET,
                                input_names=list(INPUTS), output_names=list(OUTPUTS),
                                dynamic_shapes=({0: batch}, {0: batch}, {0: batch}), optimize=True,
                                verbose=False)
    program.save(str(path))
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    names_in = [i.name for i in proto.graph.input]
    names_out = [o.name for o in proto.graph.output]
    if names_in != list(INPUTS) or names_out != list(OUTPUTS):
        raise BundleError(f"{path}: exported graph has inputs {names_in}, outputs {names_out}; "
                          f"expected {list(INPUTS)}, {list(OUTPUTS)}", path)
    if "rotation" not in {t.name for t in proto.graph.initializer}:
        raise BundleError(f"{path}: R is not a graph initializer named 'rotation'", path)


# --------------------------------------------------------------------------- parity crops

@dataclass(frozen=True)
class ParityCrops:
    """Network inputs for parity checks: view1, view2 (N, 3, 128, 128) float32 in [-0.5, 0.5],
    mirrored (N,) float32; `source` says where they came from."""

    view1: np.ndarray
    view2: np.ndarray
    mirrored: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.view1.shape[0])


def _with_mirrored_copies(v1: np.ndarray, v2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs as given (mirrored 0) and flipped left-right (mirrored 1): exercises M R M."""
    f1, f2 = v1[..., ::-1], v2[..., ::-1]
    m = np.concatenate([np.zeros(len(v1)), np.ones(len(v1))]).astype(np.float32)
    return (np.ascontiguousarray(np.concatenate([v1, f1]), dtype=np.float32),
            np.ascontiguousarray(np.concatenate([v2, f2]), dtype=np.float32), m)


def stb_pair() -> tuple[np.ndarray, np.ndarray]:
    """The repository's STB pair (frame 0, a left hand) as mirrored network crops (1, 3, 128, 128) x2."""
    from adapter.demo import stb_crops
    from adapter.paths import STB_DIR
    from handpose.crop import normalise_image

    try:
        crops, _ = stb_crops(STB_DIR)
    except FileNotFoundError as exc:
        raise BundleError(f"{exc.filename}: cannot read the STB image", Path(exc.filename)) from exc
    left, right = (normalise_image(crop[:, ::-1])[None] for crop in crops)  # left hand: mirrored before the net
    return left, right


def pair_crops(root: str | Path, split: str, cams: tuple[str, str], limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Unlabeled pairs of a headset set or a folder of pairs as network crops (n, 3, 128, 128) x2."""
    from adapter.adapt import load_pairs

    pairs = load_pairs(str(root), split, tuple(cams), limit)
    x1, x2 = pairs.batch(torch.arange(len(pairs)))
    return x1.numpy(), x2.numpy()


def generated_headset(out: Path, frames: int = 4, rig: str | Path | None = None, seed: int = 7,
                      split: str = "test") -> Path:
    """A tiny synthetic headset set (all four cameras), rendered now into `out`."""
    from adapter.data.rig import load_rig
    from adapter.data.synth import Config, generate
    from adapter.paths import REPO_ROOT

    rig = Path(rig) if rig is not None else REPO_ROOT / "rigs" / "headset1.json"
    generate(Config(domain="headset", out=out, seed=seed, rig=load_rig(rig).spec, splits={split: frames},
                    workers=1), progress=False)
    return out


def default_parity_crops(frames: int = 4) -> ParityCrops:
    """The shipped model's parity set: the STB pair (mirrored) and a synthetic headset split
    generated on the spot (two camera pairs per frame, as given and mirrored)."""
    s1, s2 = stb_pair()
    with tempfile.TemporaryDirectory(prefix="s2dhand-parity-") as tmp:
        root = generated_headset(Path(tmp) / "h", frames)
        a = [pair_crops(root, "test", c, 0) for c in (("top_left", "top_right"), ("bottom_left", "bottom_right"))]
    h1, h2, hm = _with_mirrored_copies(np.concatenate([p[0] for p in a]), np.concatenate([p[1] for p in a]))
    return ParityCrops(np.concatenate([s1, h1]).astype(np.float32), np.concatenate([s2, h2]).astype(np.float32),
                       np.concatenate([np.ones(1, np.float32), hm]),
                       f"STB frame 0 (mirrored) + {frames} generated headset1 frames x 2 camera pairs, "
                       "as given and mirrored")


def data_parity_crops(root: str | Path, split: str, cams: tuple[str, str], limit: int = 16) -> ParityCrops:
    """Parity on given pairs (e.g. the adaptation's own), as given and mirrored."""
    v1, v2 = pair_crops(root, split, cams, limit)
    v1, v2, m = _with_mirrored_copies(v1, v2)
    return ParityCrops(v1, v2, m, f"{len(v1) // 2} pairs of {root} ({split}, {cams[0]}-{cams[1]}), "
                                  "as given and mirrored")


# --------------------------------------------------------------------------- parity

def _session(path: Path):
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


def int8_change(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], bone_mm: float) -> dict[str, Any]:
    """The int8 graph against the fp32 graph on the same crops: mean / p95 joint change in mm,
    the share of argmax changes, the largest confidence change."""
    d = np.concatenate([np.linalg.norm(ref["joints" + k] - got["joints" + k], axis=-1) for k in "12"]) * bone_mm
    f = np.concatenate([np.linalg.norm(ref[k] - got[k], axis=-1) for k in ("fused1", "fused2")]) * bone_mm
    flips = np.concatenate([np.any(ref["peaks" + k] != got["peaks" + k], -1) for k in "12"])
    return {"reference": "the fp32 graph on the same crops", "pairs": int(len(ref["joints1"])),
            "joint_change_mean_mm": float(d.mean()), "joint_change_p95_mm": float(np.percentile(d, 95)),
            "fused_change_mean_mm": float(f.mean()), "argmax_change_fraction": float(flips.mean()),
            "confidence_change_max": float(max(np.abs(ref["confidence" + k] - got["confidence" + k]).max()
                                               for k in "12"))}


# --------------------------------------------------------------------------- int8

def calibration_crops(root: str | Path, split: str = "adapt", limit: int = 64) -> ParityCrops:
    """Unlabeled crops of a headset set for int8 calibration: every camera pair of the rig in
    turn (top pair, bottom pair), up to `limit` pairs, as given and mirrored."""
    from adapter.data.datasets import camera_pairs

    v1, v2 = [], []
    cams = camera_pairs(root)
    per = max(1, limit // max(1, len(cams)))
    for c in cams:
        a, b = pair_crops(root, split, c, per)
        v1.append(a)
        v2.append(b)
    x1, x2, m = _with_mirrored_copies(np.concatenate(v1)[:limit], np.concatenate(v2)[:limit])
    return ParityCrops(x1, x2, m, f"{len(x1) // 2} pairs of {root} ({split}), as given and mirrored")


def int8_excluded_convs(model_path: Path) -> list[str]:
    """Conv nodes int8 leaves in fp32: the stem (its int8 input and output moved joints by
    11 mm on average against 3.4 mm with it in fp32, measured on headset crops; it is 1.3 %
    of the MACs) and the heads' 1x1 prediction convolutions (heatmap logits and the location
    maps: quantised, the sigmoid heatmaps tie and the argmax read-out jumps)."""
    import onnx

    proto = onnx.load(str(model_path))
    keep = ("model.resnet50.conv1.", ".prediction.")
    return [n.name for n in proto.graph.node
            if n.op_type == "Conv" and len(n.input) > 1 and any(k in n.input[1] for k in keep)]


def quantize_int8(fp32: Path, out: Path, calib: ParityCrops, batch: int = 8) -> dict:
    """ONNX Runtime static quantisation, QDQ, per-channel int8 weights, uint8 activations
    calibrated (MinMax) on `calib`. Only convolutions are quantised, less `int8_excluded_convs`;
    the argmax/gather read-out and the fusion stay fp32, so R keeps full precision.
    Returns what was done, for the manifest."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.starts = iter(range(0, len(calib), batch))

        def get_next(self) -> dict[str, np.ndarray] | None:
            s = next(self.starts, None)
            if s is None:
                return None
            return {"view1": calib.view1[s:s + batch], "view2": calib.view2[s:s + batch],
                    "mirrored": calib.mirrored[s:s + batch]}

    pre = out.with_name(out.stem + ".pre.onnx")
    quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)
    excluded = int8_excluded_convs(pre)
    quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8,
                    op_types_to_quantize=["Conv"], nodes_to_exclude=excluded)
    pre.unlink(missing_ok=True)
    onnx.checker.check_model(onnx.load(str(out)), full_check=True)
    return {"method": "onnxruntime quantize_static, QDQ, per-channel QInt8 weights, QUInt8 activations, MinMax",
            "fp32_convs": len(excluded), "calibration_pairs": len(calib)}


# --------------------------------------------------------------------------- sources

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
        outs.append((torch.cat([x.joints for x in o]).double().numpy(), torch.cat([x.confidence for x in o]).double().numpy()))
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
        raise BundleError(f"{path} is a pre-trained checkpoint without a learned R: give --rotation identity|FILE", path)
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


# --------------------------------------------------------------------------- writing

def make_bundle_id(layout: str, trunk: str, precision: str, source_sha256: str, rotation: np.ndarray) -> str:
    """'<layout>-<trunk>-<precision>-<10 hex>', the hex from what the bundle is made of, so the
    same source, R and precision give the same id."""
    safe = "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in layout) or "pair"
    h = hashlib.sha256(f"{SCHEMA_VERSION}|{source_sha256}|{precision}|".encode())
    h.update(np.round(np.asarray(rotation, dtype=np.float64), 9).tobytes())
    return f"{safe}-{trunk}-{precision}-{h.hexdigest()[:10]}"


def stb_intrinsics() -> dict:
    """K of the STB BB stereo pair (rectified: both views share it), from assets/stb."""
    from adapter.paths import STB_DIR

    cam = json.loads((STB_DIR / "camera_params.json").read_text())["BB2Stereo"]
    k = [[cam["fx"], 0.0, cam["tx"]], [0.0, cam["fy"], cam["ty"]], [0.0, 0.0, 1.0]]
    return {"K1": k, "K2": k, "note": "STB BB2Stereo, 640x480, rectified pair"}


def input_spec() -> dict:
    return {"size": INPUT_SIZE, "layout": "NCHW", "dtype": "float32", "range": [-0.5, 0.5],
            "normalisation": NORMALISATION, "channel_order": "RGB", "gray": "replicated to 3 channels",
            "mirrored_left": True, "heatmap_size": HEATMAP_SIZE, "joints_unit": "bone",
            "reference_bone": list(REFERENCE_BONE), "frame": "the crop the network saw (mirrored pairs mirrored)"}


def write_bundle(src: Source, out_dir: Path, precision: str = "fp32", parity_crops: ParityCrops | None = None,
                 calibration: ParityCrops | None = None, bundle_id: str | None = None, force: bool = False,
                 intrinsics: dict | None = None, max_int8_change_mm: float = 5.0,
                 presence_crops: PresenceCrops | None = None) -> Path:
    """Export, check parity, measure the hand-presence rule on the written graph
    (adapter.presence: `presence_crops`, default every source this machine has), and write
    the bundle folder atomically; returns its path.
    Raises BundleError (nothing written) when parity fails or the folder exists (unless force)."""

    if precision not in ("fp32", "int8"):
        raise BundleError(f"precision must be fp32 or int8, got {precision!r}")
    if precision == "int8" and calibration is None:
        raise BundleError("int8 needs calibration crops (--calibration DATA, a headset set)")
    trunk = src.model.cfg.trunk
    bundle_id = bundle_id or make_bundle_id(src.layout, trunk, precision, src.provenance["source_sha256"], src.rotation)
    if not valid_bundle_id(bundle_id):
        raise BundleError(f"bundle id {bundle_id!r} is not valid (letters, digits, . _ -)")
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / bundle_id
    if final.exists() and not force:
        raise BundleError(f"{final}: a bundle of that id exists; pass --force to replace it", final)
    tmp = out_dir / f".{bundle_id}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        graph = DualViewGraph(src.model, src.rotation)
        fp32 = tmp / (MODEL_FILE if precision == "fp32" else "model.fp32.onnx")
        export_onnx(graph, fp32)
        crops = parity_crops if parity_crops is not None else default_parity_crops()
        ref = torch_reference(src.model, src.rotation, crops)
        got = run_session(_session(fp32), crops)
        parity = {"crops": crops.source, "fp32": parity_report(ref, got)}
        if not parity["fp32"]["ok"]:
            raise BundleError(f"ONNX Runtime does not match torch on {crops.source}: "
                              f"{json.dumps(parity['fp32'])}; nothing written")
        if precision == "int8":
            how = quantize_int8(fp32, tmp / MODEL_FILE, calibration)
            change = int8_change(got, run_session(_session(tmp / MODEL_FILE), crops), src.bone_mm)
            change |= {"calibration": calibration.source, **how}
            parity["int8"] = change
            fp32.unlink()
            if change["joint_change_mean_mm"] > max_int8_change_mm:
                raise BundleError(f"int8 moves joints by {change['joint_change_mean_mm']:.2f} mm on average "
                                  f"(limit {max_int8_change_mm} mm); nothing written")
        # On the graph the bundle ships (int8 included): its outputs are what serving reads.
        presence = measure_presence(_session(tmp / MODEL_FILE),
                                    presence_crops if presence_crops is not None else default_presence_crops())
        ckpt = tmp / CHECKPOINT_FILE
        if src.provenance["kind"] == "published":  # re-adaptation loads this project's format
            save_checkpoint(ckpt, src.model, reference_bone_mm=src.bone_mm, published_source=src.provenance)
        else:
            shutil.copyfile(src.checkpoint, ckpt)
        r, q = rotation_fields(src.rotation)
        prov = {**src.provenance, "readout": src.model.cfg.readout,
                "exporter": f"torch {torch.__version__} dynamo, opset {OPSET}"}
        manifest = Manifest(schema_version=SCHEMA_VERSION, bundle_id=bundle_id, created=utc_now(), layout=src.layout,
                            rotation=r, rotation_quaternion=q, reference_bone_mm=src.bone_mm, intrinsics=intrinsics,
                            input=input_spec(), joint_names=list(JOINT_NAMES), trunk=trunk, precision=precision,
                            inputs=list(INPUTS), outputs=list(OUTPUTS), provenance=prov, parity=parity,
                            hand_presence=json_safe(presence.to_manifest()),
                            files={MODEL_FILE: file_sha256(tmp / MODEL_FILE), CHECKPOINT_FILE: file_sha256(ckpt)})
        write_json_atomic(tmp / MANIFEST, manifest.to_dict())
        verify_bundle(tmp)
        old = None
        if final.exists():
            old = out_dir / f".{bundle_id}.old-{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return final
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    from adapter.paths import BUNDLES_DIR

    p = argparse.ArgumentParser(prog="python -m adapter export", description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="a checkpoint of this project (pre-trained or adapted)")
    src.add_argument("--published", type=Path, help="a published S2DHand state dict (faithful trunk)")
    p.add_argument("--layout", help="the camera pair's name (default for an adapted model: its cameras)")
    p.add_argument("--rotation", help="R (x2 = R @ x1): 'identity' or a .npy / .json 3x3 file")
    p.add_argument("--estimate-rotation", metavar="DATA", help="published model: estimate R on these pairs")
    p.add_argument("--cams", nargs=2, default=["top_left", "top_right"], help="cameras of DATA's pairs")
    p.add_argument("--split", default="adapt", help="split of DATA (estimate, calibration)")
    p.add_argument("--root", type=int, default=0, help="published model: the joint its location maps are relative to")
    p.add_argument("--bone-mm", type=float, default=DEFAULT_REFERENCE_BONE_MM, help="published model: reference bone")
    p.add_argument("--precision", choices=["fp32", "int8"], default="fp32")
    p.add_argument("--calibration", metavar="DATA", help="int8: headset set of unlabeled calibration crops")
    p.add_argument("--calibration-pairs", type=int, default=64)
    p.add_argument("--parity-data", metavar="DATA", help="parity on these pairs (default: the adaptation's own, "
                                                         "else STB + a generated headset split)")
    p.add_argument("--parity-split", default="adapt")
    p.add_argument("--intrinsics", help="'stb' or a JSON file {K1, K2}")
    p.add_argument("--out", type=Path, default=BUNDLES_DIR, help="folder the bundle folder goes into")
    p.add_argument("--bundle-id", help="default: <layout>-<trunk>-<precision>-<hash of source, R, precision>")
    p.add_argument("--presence-every", type=int, default=4, metavar="N",
                   help="hand presence: every Nth frame of the real capture (where ../shared has it)")
    p.add_argument("--force", action="store_true", help="replace a bundle of the same id")
    p.add_argument("--default", action="store_true", help=f"also name it in <out>/{DEFAULT_FILE} (the shipped one)")
    a = p.parse_args(argv)
    if a.checkpoint is not None:
        source = project_source(a.checkpoint, a.layout, a.rotation)
    else:
        est = (a.estimate_rotation, a.split, tuple(a.cams)) if a.estimate_rotation else None
        source = published_source(a.published, a.layout, a.rotation, a.root, est, a.bone_mm)
    crops = None
    if a.parity_data:
        crops = data_parity_crops(a.parity_data, a.parity_split, tuple(a.cams))
    elif source.parity_data is not None and Path(source.parity_data[0]).exists():
        crops = data_parity_crops(*source.parity_data)
    calib = calibration_crops(a.calibration, a.split, a.calibration_pairs) if a.calibration else None
    intr = None
    if a.intrinsics == "stb":
        intr = stb_intrinsics()
    elif a.intrinsics:
        try:
            intr = json.loads(Path(a.intrinsics).read_text())
        except (OSError, ValueError) as exc:
            raise BundleError(f"{a.intrinsics}: cannot read intrinsics JSON ({exc})") from None
    presence = default_presence_crops(capture_every=max(1, a.presence_every))
    path = write_bundle(source, a.out, a.precision, crops, calib, a.bundle_id, a.force, intr,
                        presence_crops=presence)
    m = verify_bundle(path)
    if a.default:
        (a.out / DEFAULT_FILE).write_text(m.bundle_id + "\n")
    par = m.parity.get("fp32", {})
    print(f"bundle {m.bundle_id}: {path} ({m.trunk} trunk, {m.precision}, layout {m.layout})")
    print(f"summary: parity max |diff| {par.get('max_abs', float('nan')):.2e} bone units over {par.get('pairs')} pairs, "
          f"argmax flips {par.get('view1', {}).get('argmax_flips', 0) + par.get('view2', {}).get('argmax_flips', 0)}"
          + (f"; int8 joint change {m.parity['int8']['joint_change_mean_mm']:.2f} mm" if "int8" in m.parity else ""))
    print(presence_table(m.hand_presence))
    return 0


def presence_table(hand_presence: dict) -> str:
    """The manifest's hand-presence figures as a table: per fold and source, the crops and
    the shares of hand crops found and background crops rejected."""
    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    lines = [f"hand presence: quality = {hand_presence['weights'][0]:.3f} log mean confidence + "
             f"{hand_presence['weights'][1]:.3f} log mean bone + {hand_presence['bias']:.3f}; "
             f"hand_found when quality >= {hand_presence['threshold']:.4f}",
             "| fold | crops | hand crops | found | background crops | rejected |", "| --- | --- | --- | --- | --- | --- |"]
    for fold in ("calibration", "held_out"):
        f = hand_presence[fold]
        for name in ["all"] + [k for k in f if isinstance(f[k], dict)]:
            r = f if name == "all" else f[name]
            lines.append(f"| {fold} | {name} | {r['hand']} | {pct(r['hand_found'])} | {r['background']} | "
                         f"{pct(r['background_rejected'])} |")
    return "\n".join(lines)


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except (BundleError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1)
