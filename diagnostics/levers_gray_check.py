"""Diagnostic: how much the colour -> grayscale shift alone costs a model, on the lever study's
source test crops in colour and converted to luminance (the grayscale lever's weights).

    .venv/bin/python -m diagnostics.levers_gray_check [CHECKPOINT ...]

Prints Mono (mm) with the three read-outs and the visible joints' peaks within one cell, for
each checkpoint on both versions of the same crops (levers.py's scoring).
"""

import sys

import torch

from adapter.checkpoint import load_checkpoint
from adapter.pretrain import CropSet
from diagnostics import levers


def main(argv: list[str] | None = None) -> int:
    checkpoints = (sys.argv[1:] if argv is None else argv) or ["models/pretrained/detnet_light.pt",
                                                                "runs/levers/grayscale/step_00036.pt"]
    torch.set_num_threads(1)
    colour = levers.eval_set(["runs/levers/source_s1"], "test", 128)
    im = colour.crops.images.float()
    luma = (0.299 * im[:, 0] + 0.587 * im[:, 1] + 0.114 * im[:, 2]).round().clamp(0, 255).to(torch.uint8)
    gray = levers.EvalSet(CropSet(luma[:, None].expand(-1, 3, -1, -1).contiguous(), colour.crops.uv,
                                  colour.crops.joints), colour.visible)
    for name in checkpoints:
        model, _ = load_checkpoint(name)
        for tag, es in (("colour", colour), ("gray", gray)):
            r = levers.score(model, None, es)
            print(f"{name} {tag}: Mono argmax {r['argmax']['mono_mm']:.1f}, heatmap-weighted "
                  f"{r['heatmap_weighted']['mono_mm']:.1f}, true cell {r['true_cell']['mono_mm']:.1f} mm; "
                  f"peaks within one cell {100 * r['peak_within_1_cell_visible']:.0f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
