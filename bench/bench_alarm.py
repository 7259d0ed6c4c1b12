"""Layout-change alarm on synthetic headsets: requests until the alarm after a camera is
turned partway through a stream, and false alarms over long unchanged streams.

    .venv/bin/python -m bench.bench_alarm [--frames 300] [--after 80] [--out data/bench_alarm]

The rig is headset1's top pair; the stream's second half comes from the same rig with
top_right turned by 10, 20 and 40 degrees (inward in yaw and about its optical axis). Each request
is the shipped network (models/pretrained/detnet_light.pt, torch, the same weights the ONNX
bundle holds) on the two hand crops; its 2D peaks go back to full-image px with the crops'
transforms. The bundle's R is the rig's true R (an ideal adapted bundle); the alarm
(service/alarm.py, defaults but the window) runs twice: 3D route only (no intrinsics) and 3D +
2D (intrinsics known); and, to show what the 2D route does with accurate peaks, with the true
2D joints (labels, plus 2 px noise) in place of the network's. False alarms: the unchanged
stream in 5 shuffled orders per route.
Prints a table, writes bench/results/alarm.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import machine, print_table, write_json
from handpose.crop import crop_to_full
from handpose.geometry import rotation_angle
from service.alarm import LayoutAlarm
from service.config import AlarmConfig

ROOT = Path(__file__).resolve().parent.parent

CAMS = ("top_left", "top_right")


def two_camera_rig(turn_deg: float) -> dict:
    """headset1 with only the top pair, top_right turned by about turn_deg: inward in yaw
    (0.6) and about its optical axis (0.8), so the hand stays in both views."""
    spec = json.loads((ROOT / "rigs" / "headset1.json").read_text())
    spec = copy.deepcopy(spec)
    spec["name"] = f"headset1-top-turn{turn_deg:g}"
    spec["cameras"] = [c for c in spec["cameras"] if c["name"] in CAMS]
    cam = spec["cameras"][1]
    ypr = list(cam["yaw_pitch_roll_deg"])
    cam["yaw_pitch_roll_deg"] = [ypr[0] - 0.6 * turn_deg, ypr[1], ypr[2] + 0.8 * turn_deg]
    return spec


def render(out: Path, spec: dict, frames: int, seed: int) -> Path:
    from adapter.data.synth import Config, generate

    if not (out / "meta.json").exists():
        generate(Config(domain="headset", out=out, seed=seed, rig=spec, splits={"test": frames}, workers=1),
                 progress=False)
    return out


def predictions(root: Path) -> dict[str, np.ndarray]:
    """Per frame: joints1/2 (N, 21, 3) mm, conf1/2 (N, 21), uv1/2 (N, 21, 2) full-image px,
    K1/2 (3, 3), the true R (3, 3)."""
    from adapter.checkpoint import load_checkpoint
    from adapter.data.datasets import PairDataset, rig_relative_rotation
    from adapter.predict import predict_crops

    ds = PairDataset(root, "test", *CAMS, labels=False)
    model, payload = load_checkpoint(ROOT / "models" / "pretrained" / "detnet_light.pt")
    bone = float(payload.get("reference_bone_mm", 80.0))
    ann, out = ds.ann, {}
    for k, col in (("1", 0), ("2", 1)):
        rows = np.array([p[col] for p in ds.pairs])
        crops = []
        for r in rows:
            from adapter.data.datasets import read_image

            crops.append(read_image(root / str(ann["image"][r])))
        crops = np.stack(crops)
        preds = [predict_crops(model, crops[i:i + 32], bone_mm=bone) for i in range(0, len(crops), 32)]
        out["joints" + k] = np.concatenate([p.joints for p in preds])
        out["conf" + k] = np.concatenate([p.confidence for p in preds])
        uv = np.concatenate([p.uv for p in preds])
        out["uv" + k] = crop_to_full(uv, ann["crop_affine"][rows].astype(np.float64))
        out["K" + k] = ann["K"][rows[0]].astype(np.float64)
    out["R"] = rig_relative_rotation(root, *CAMS)
    # The true 2D joints (labels: only to show what the 2D route does with accurate peaks).
    rng = np.random.default_rng(5)
    for k, col in (("1", 0), ("2", 1)):
        rows = np.array([p[col] for p in ds.pairs])
        out["uv_true" + k] = ann["uv_full"][rows].astype(np.float64) + rng.normal(scale=2.0, size=(len(rows), 21, 2))
    return out


def run_alarm(streams: list[tuple[dict, np.ndarray]], r: np.ndarray, intr, window: int,
              uv: str = "uv") -> tuple[int | None, LayoutAlarm]:
    """Feed (predictions, frame indices) in order; the request number the alarm rose at.
    uv: "uv" (the network's peaks) or "uv_true" (the true 2D joints + 2 px noise)."""
    alarm = LayoutAlarm(r, AlarmConfig(window=window), intr)
    n = 0
    for p, idx in streams:
        for i in idx:
            n += 1
            alarm.observe(p["joints1"][i], p["joints2"][i], p["conf1"][i], p["conf2"][i],
                          p[uv + "1"][i], p[uv + "2"][i])
            if alarm.changed:
                return n, alarm
    return None, alarm


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="unchanged stream length")
    ap.add_argument("--before", type=int, default=60, help="requests before the turn")
    ap.add_argument("--after", type=int, default=80, help="requests after the turn (frames rendered per angle)")
    ap.add_argument("--window", type=int, default=40)
    ap.add_argument("--turns", type=float, nargs="+", default=[10.0, 20.0, 40.0])
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "bench_alarm")
    a = ap.parse_args(argv)
    info = machine()
    t0 = time.perf_counter()
    base = predictions(render(a.out / "turn0", two_camera_rig(0.0), a.frames, seed=11))
    r_true, intr = base["R"], (base["K1"], base["K2"])
    rows, per_turn = [], {}
    for turn in a.turns:
        turned = predictions(render(a.out / f"turn{turn:g}", two_camera_rig(turn), a.after, seed=12))
        actual = float(rotation_angle(r_true, turned["R"]))
        stream = [(base, np.arange(a.before)), (turned, np.arange(a.after))]
        row = {"turn_deg": turn, "relative_rotation_change_deg": actual}
        for route, k, uv in (("3d", None, "uv"), ("2d", intr, "uv"), ("2d_true_peaks", intr, "uv_true")):
            n, alarm = run_alarm(stream, r_true, k, a.window, uv)
            s = alarm.status()
            row[f"{route}_requests_after_turn"] = None if n is None or n <= a.before else n - a.before
            row[f"{route}_raised_before_turn"] = n is not None and n <= a.before
            row[f"{route}_route"] = s["route"]
            row[f"{route}_shift_deg"] = s["rotation_shift_deg"]
            row[f"{route}_threshold_deg"] = s["rotation_threshold_deg"]
            row[f"{route}_epipolar_px"] = s["epipolar_px"]
            row[f"{route}_epipolar_threshold_px"] = s["epipolar_threshold_px"]
        rows.append(row)
        per_turn[turn] = row
    rng = np.random.default_rng(0)
    false = {"3d": 0, "2d": 0, "2d_true_peaks": 0}
    orders = 5
    shifts = {"3d": [], "2d_epipolar_px": [], "2d_reference_px": None}
    for _o in range(orders):
        idx = rng.permutation(a.frames)
        for route, k, uv in (("3d", None, "uv"), ("2d", intr, "uv"), ("2d_true_peaks", intr, "uv_true")):
            n, alarm = run_alarm([(base, idx)], r_true, k, a.window, uv)
            false[route] += n is not None
            s = alarm.status()
            if route == "3d":
                shifts["3d"].append(s["rotation_shift_deg"])
            elif route == "2d":
                shifts["2d_epipolar_px"].append(s["epipolar_px"])
                shifts["2d_reference_px"] = s["epipolar_reference_px"]
    per_frame = rotation_angle(r_true[None], __import__("handpose.geometry", fromlist=["kabsch"]).kabsch(
        base["joints1"], base["joints2"], base["conf1"] * base["conf2"]))
    print(f"alarm on headset1 top pair, window {a.window}; per-request 3D rotation vs the true R: "
          f"median {np.median(per_frame):.1f}°, mean confidence {base['conf1'].mean():.3f}/{base['conf2'].mean():.3f}")
    fmt = lambda v: "-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v))  # noqa: E731
    table = [{k: fmt(v) for k, v in r.items()} for r in rows]
    print_table(table, [("turn_deg", "turn deg", ""), ("relative_rotation_change_deg", "dR deg", ""),
                        ("3d_requests_after_turn", "3D: requests", ""), ("3d_shift_deg", "3D shift", ""),
                        ("3d_threshold_deg", "3D thr", ""), ("2d_requests_after_turn", "2D: requests", ""),
                        ("2d_route", "2D route", ""), ("2d_epipolar_px", "epi px", ""),
                        ("2d_epipolar_threshold_px", "epi thr px", ""),
                        ("2d_true_peaks_requests_after_turn", "true 2D: requests", ""),
                        ("2d_true_peaks_epipolar_px", "true epi px", ""),
                        ("2d_true_peaks_epipolar_threshold_px", "true thr px", "")])
    print(f"false alarms over {a.frames} unchanged requests, {orders} orders: 3D route {false['3d']}/{orders}, "
          f"3D+2D {false['2d']}/{orders}, 3D+2D with the true 2D joints {false['2d_true_peaks']}/{orders}; "
          f"('-': no alarm within {a.after} requests after the turn)")
    print("(other work shared the machine: figures are counts, not timings)")
    write_json("alarm.json", {"machine": info, "seconds": time.perf_counter() - t0, "window": a.window,
                              "frames_unchanged": a.frames, "before": a.before, "after": a.after,
                              "per_request_3d_error_deg_median": float(np.median(per_frame)),
                              "turns": rows, "false_alarms": false, "orders": orders, "unchanged_stats": shifts,
                              "note": "bundle R = the rig's true R; network = models/pretrained/detnet_light.pt"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
