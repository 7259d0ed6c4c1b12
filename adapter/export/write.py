"""Writing a bundle: export, parity, int8, the hand-presence rule measured on the written graph,
the manifest; the folder is written under a temporary name and renamed, so a crash never
leaves a half bundle."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from adapter.checkpoint import file_sha256, save_checkpoint
from adapter.export.crops import ParityCrops, default_parity_crops
from adapter.export.graph import OPSET, DualViewGraph, export_onnx
from adapter.export.int8 import int8_change, quantize_int8
from adapter.export.parity import cpu_session, parity_report, run_session, torch_reference
from adapter.export.sources import Source
from adapter.presence import PresenceCrops, default_presence_crops, measure_presence
from handpose.bundle import (
    CHECKPOINT_FILE,
    INPUTS,
    MANIFEST,
    MODEL_FILE,
    OUTPUTS,
    SCHEMA_VERSION,
    BundleError,
    Manifest,
    json_safe,
    rotation_fields,
    valid_bundle_id,
    verify_bundle,
    write_json_atomic,
)
from handpose.clock import utc_now
from handpose.crop import HEATMAP_SIZE, INPUT_SIZE, NORMALISATION
from handpose.skeleton import JOINT_NAMES, REFERENCE_BONE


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
        got = run_session(cpu_session(fp32), crops)
        parity = {"crops": crops.source, "fp32": parity_report(ref, got)}
        if not parity["fp32"]["ok"]:
            raise BundleError(f"ONNX Runtime does not match torch on {crops.source}: "
                              f"{json.dumps(parity['fp32'])}; nothing written")
        if precision == "int8":
            how = quantize_int8(fp32, tmp / MODEL_FILE, calibration)
            change = int8_change(got, run_session(cpu_session(tmp / MODEL_FILE), crops), src.bone_mm)
            change |= {"calibration": calibration.source, **how}
            parity["int8"] = change
            fp32.unlink()
            if change["joint_change_mean_mm"] > max_int8_change_mm:
                raise BundleError(f"int8 moves joints by {change['joint_change_mean_mm']:.2f} mm on average "
                                  f"(limit {max_int8_change_mm} mm); nothing written")
        # On the graph the bundle ships (int8 included): its outputs are what serving reads.
        presence = measure_presence(cpu_session(tmp / MODEL_FILE),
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
