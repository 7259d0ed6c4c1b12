"""int8: ONNX Runtime static QDQ quantisation (per-channel weights) of the fp32 graph, calibrated
on unlabeled headset crops, and its change against the fp32 graph (recorded instead of the
fp32 parity)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from adapter.export.crops import ParityCrops, pair_crops, with_mirrored_copies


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
    x1, x2, m = with_mirrored_copies(np.concatenate(v1)[:limit], np.concatenate(v2)[:limit])
    return ParityCrops(x1, x2, m, f"{len(x1) // 2} pairs of {root} ({split}), as given and mirrored")


def int8_excluded_convs(model_path: Path) -> list[str]:
    """Conv nodes int8 leaves in fp32: the stem (its int8 input and output moved joints by
    several times more than with it in fp32 on headset crops, docs/bundles.md; it is a small
    share of the MACs) and the heads' 1x1 prediction convolutions (heatmap logits and the location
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
