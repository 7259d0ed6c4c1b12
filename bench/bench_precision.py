"""bf16 autocast vs fp32 for pre-training the light trunk: speed and accuracy, side by side.
(The step's time per part, with channels_last, compile and threads: bench.bench_train_step.)

    .venv/bin/python -m bench.bench_precision --data data/source --steps 150

Both variants start from the same initial weights and see the same augmented batches; they
alternate in blocks of `--block` steps so machine load hits both alike. Reports images/s
(median over blocks), the loss curves, and the mean per-joint error (mm, root-relative,
scale-aligned) of each on held-out crops. Writes bench/results/precision.json.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import numpy as np
import torch

from adapter.augment import augment_batch, batch_generator
from adapter.detnet import build_detnet
from adapter.loss import make_targets
from adapter.pretrain import epoch_batches, load_crops
from adapter.runtime import autocast, step_loss
from bench.common import machine, print_table, write_json
from handpose.metrics import joint_errors

CPU = torch.device("cpu")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/source")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--train-crops", type=int, default=6000)
    p.add_argument("--test-crops", type=int, default=500)
    a = p.parse_args()
    info = machine()
    train = load_crops((a.data,), "train", a.train_crops)
    test = load_crops((a.data,), "test", a.test_crops)
    torch.manual_seed(0)
    init = build_detnet("light")
    runs = {}
    for name in ("fp32", "bf16"):
        model = copy.deepcopy(init).train().to(memory_format=torch.channels_last)
        runs[name] = {"model": model, "opt": torch.optim.Adam(model.parameters(), lr=1e-3),
                      "losses": [], "block_ips": []}
    batches = [b for e in range(100) for b in epoch_batches(len(train), a.batch_size, 0, e)][:a.steps]
    for start in range(0, a.steps, a.block):
        for name, run in runs.items():
            t0 = time.perf_counter()
            for step in range(start, min(start + a.block, a.steps)):
                x, uv, joints = augment_batch(*train.batch(batches[step]), batch_generator(0, 0, step))
                terms = step_loss(run["model"], x, make_targets(joints, uv), CPU, name)  # pretrain's own
                run["opt"].zero_grad(set_to_none=True)
                terms.total.backward()
                run["opt"].step()
                run["losses"].append(float(terms.total.detach()))
            n = min(start + a.block, a.steps) - start
            run["block_ips"].append(n * a.batch_size / (time.perf_counter() - t0))
        print(f"step {min(start + a.block, a.steps)}/{a.steps}: " + ", ".join(
            f"{k} loss {np.mean(r['losses'][-a.block:]):.2f}" for k, r in runs.items()), flush=True)
    rows = []
    for name, run in runs.items():
        run["model"].eval()
        errs = []
        with torch.no_grad():
            for s in range(0, len(test), 64):
                idx = torch.arange(s, min(s + 64, len(test)))
                x, _, joints = test.batch(idx)
                with autocast(CPU, name):
                    out = run["model"](x)
                errs.append(joint_errors(out.joints.double().numpy(), joints.double().numpy()))
        rows.append({"precision": name, "images_per_s": statistics.median(run["block_ips"]),
                     "first_loss": float(np.mean(run["losses"][:a.block])),
                     "last_loss": float(np.mean(run["losses"][-a.block:])),
                     "test_mpjpe_mm": float(np.concatenate(errs).mean()), "losses": run["losses"]})
    print(f"machine: {info}; {a.steps} steps of {a.batch_size}, {len(train)} train / {len(test)} test crops")
    print_table(rows, [("precision", "precision", ""), ("images_per_s", "img/s", ".1f"),
                       ("first_loss", "first loss", ".2f"), ("last_loss", "last loss", ".2f"),
                       ("test_mpjpe_mm", "test mm", ".1f")])
    write_json("precision.json", {"machine": info, "steps": a.steps, "batch_size": a.batch_size, "rows": rows})


if __name__ == "__main__":
    main()
