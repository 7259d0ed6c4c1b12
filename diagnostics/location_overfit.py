"""Diagnostic: how fast DetNet's 3D (location) maps learn. Fine-tunes the in-domain model on
the first 256 crops of headset 1's train split, no augmentation, bf16 as in pre-training, and
prints the location loss and the read-out 3D error (bone lengths, at the predicted heatmap
peaks) every 25 steps. Run from the repository root:

    .venv/bin/python -m diagnostics.location_overfit [--checkpoint F] [--steps 150]
"""

import argparse

import torch

from adapter.checkpoint import load_checkpoint
from adapter.loss import detnet_loss, make_targets
from adapter.pretrain import load_crops


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", default="models/pretrained/detnet_light_indomain.pt")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--lr", type=float, default=1e-3)
    a = p.parse_args(argv)
    torch.manual_seed(0)
    model = load_checkpoint(a.checkpoint)[0].train().to(memory_format=torch.channels_last)
    crops = load_crops(("data/h1",), "train", limit=256)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    for step in range(a.steps):
        x, uv, joints = crops.batch(torch.randint(0, len(crops), (32,)))
        targets = make_targets(joints, uv)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(x.contiguous(memory_format=torch.channels_last))
        terms = detnet_loss(out.heatmaps.float(), out.delta.float(), out.location.float(), targets)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        if step % 25 == 0 or step == a.steps - 1:
            err = float((out.joints.detach().float() - targets.location).norm(dim=-1).mean())
            print(f"step {step:4d}  location loss {float(terms.location.detach()):.3f}  "
                  f"3D error {err:.3f} bone lengths", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
