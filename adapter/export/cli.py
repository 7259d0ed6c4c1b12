"""Export a DetNet and its camera pair's rotation R as a model bundle (handpose/bundle.py).

    python -m adapter export --checkpoint models/pretrained/detnet_light.pt --layout stb \
        --rotation identity --out models/bundles                     # a pre-trained model, R given
    python -m adapter export --checkpoint runs/adapt_h1/adapted.pt --out models/bundles
                                                                     # an adapted one, its learned R
    python -m adapter export --published ckp_detnet_37.pth --layout h1 \
        --estimate-rotation data/h1 --cams top_left top_right       # a published S2DHand checkpoint

What the bundle holds and how it is checked: adapter/export/__init__.py.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from adapter.export.crops import data_parity_crops
from adapter.export.int8 import calibration_crops
from adapter.export.sources import project_source, published_source
from adapter.export.write import stb_intrinsics, write_bundle
from adapter.presence import default_presence_crops
from handpose.bundle import BundleError, verify_bundle
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM

DEFAULT_FILE = "DEFAULT"  # models/bundles/DEFAULT holds the shipped bundle's id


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
    print(f"summary: parity max |diff| {par.get('max_abs', float('nan')):.2e} bone units over "
          f"{par.get('pairs')} pairs, "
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
             "| fold | crops | hand crops | found | background crops | rejected |",
             "| --- | --- | --- | --- | --- | --- |"]
    for fold in ("calibration", "held_out"):
        f = hand_presence[fold]
        for name in ["all"] + [k for k in f if isinstance(f[k], dict)]:
            r = f if name == "all" else f[name]
            lines.append(f"| {fold} | {name} | {r['hand']} | {pct(r['hand_found'])} | {r['background']} | "
                         f"{pct(r['background_rejected'])} |")
    return "\n".join(lines)
