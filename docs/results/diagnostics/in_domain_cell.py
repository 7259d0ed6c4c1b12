"""Diagnostics, not product paths: one reduced-size in-domain cell (1 epoch, the first 600
adapt pairs, N = 1000) with one thing changed, to find what makes in-domain adaptation worse.

    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --oracle-r0     # R0 = the rig's true R
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --lr 5e-5       # a tenth of the paper's lr
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --frozen-bn     # BatchNorm statistics kept
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --only heatmap  # one loss term (heatmap | 3d)
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --no-bone-norm  # L* in the teacher's own scale
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --weight-3d peak  # D*/L* weights (target_weights)
    .venv/bin/python docs/results/diagnostics/in_domain_cell.py --oracle-fraction 0.5  # labels half way to the truth

Writes docs/results/diagnostics/<name>.json (baseline and adapted figures of the pair).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

import adapter.adapt as A
import adapter.loss as L
from adapter.checkpoint import load_checkpoint
from adapter.evaluate import evaluate_pair, predict_split, true_rotation

p = argparse.ArgumentParser()
DEFAULT_CHECKPOINT = "models/pretrained/detnet_light_indomain.pt"
p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
p.add_argument("--data", default="data/h1")
p.add_argument("--cams", nargs=2, default=["top_left", "top_right"])
p.add_argument("--oracle-r0", action="store_true")
p.add_argument("--frozen-bn", action="store_true")
p.add_argument("--lr", type=float, default=5e-4)
p.add_argument("--no-bone-norm", action="store_true",
               help="location targets = pseudo-labels as they are, not divided by their own 0 -> 9 bone")
p.add_argument("--only", choices=["heatmap", "3d"], help="train on that loss term alone")
p.add_argument("--oracle-fraction", type=float,
               help="labels = the teacher moved this fraction of the way to the ground truth (both at unit "
                    "0 -> 9 bone) in place of the pseudo-labels; 1: the ground truth, an upper bound for this size")
p.add_argument("--epochs", type=int, default=1)
p.add_argument("--limit", type=int, default=600, help="adapt pairs (the first ones)")
p.add_argument("--fp32", action="store_true", help="no bf16 autocast (faster on CPUs without native bf16)")
p.add_argument("--weight-3d", choices=A.WEIGHTS_3D, default="teacher", help="AdaptConfig.weight_3d")
a = p.parse_args()
cams = tuple(a.cams)
name = (f"{Path(a.checkpoint).stem}_" if a.checkpoint != DEFAULT_CHECKPOINT else "") + "-".join(cams) + \
    ("_oracle_r0" if a.oracle_r0 else "") + ("_frozen_bn" if a.frozen_bn else "") + \
    (f"_lr{a.lr:g}" if a.lr != 5e-4 else "") + (f"_only_{a.only}" if a.only else "") + \
    ("_no_bone_norm" if a.no_bone_norm else "") + (f"_weight_{a.weight_3d}" if a.weight_3d != "teacher" else "") + \
    (f"_oracle{a.oracle_fraction:g}" if a.oracle_fraction is not None else "") + ("_fp32" if a.fp32 else "") + \
    (f"_{a.epochs}ep_{a.limit}" if (a.epochs, a.limit) != (1, 600) else "")
model, _ = load_checkpoint(a.checkpoint)
before_p = predict_split(model, a.data, "test", cameras=list(cams))
before = evaluate_pair(before_p[cams[0]], before_p[cams[1]])
if a.oracle_r0:
    r_true = true_rotation(before_p[cams[0]], before_p[cams[1]])
    A.initial_rotation_from = lambda *args, **kw: torch.tensor(r_true, dtype=torch.float64)
if a.oracle_fraction is not None:  # scoring-only labels, read in the order load_pairs reads the unlabeled pairs
    from adapter.data.datasets import PairDataset

    labelled = PairDataset(a.data, "adapt", *cams, labels=True)
    gt = [torch.tensor(np.stack([labelled[i][f"joints{v}"] for i in range(a.limit)]), dtype=torch.float32)
          for v in (1, 2)]
    last_index = {}
    plain_batch = A.PairSet.batch

    def batch(self, index):
        last_index["i"] = index
        return plain_batch(self, index)

    A.PairSet.batch = batch
    unit_bone = L.location_targets  # wrist-aligned, 0 -> 9 bone of length 1 (bound before --no-bone-norm)

    def oracle_labels(j1, j2, *args, **kw):
        return tuple((1 - a.oracle_fraction) * unit_bone(j) + a.oracle_fraction * unit_bone(g[last_index["i"]])
                     for j, g in zip((j1, j2), gt))

    A.s2dhand.pseudo_labels = oracle_labels
if a.frozen_bn:  # the student's BatchNorm layers normalise with the pre-trained statistics, never updated
    torch.nn.BatchNorm2d.train = lambda self, mode=True: torch.nn.Module.train(self, False)
if a.only == "heatmap":  # the teacher's heatmaps only: no delta / location targets
    L.WEIGHTS.update(delta=0.0, location=0.0)
elif a.only == "3d":  # the pseudo-labels' delta / location targets only
    L.WEIGHTS.update(heatmap=0.0)
if a.no_bone_norm:  # make_targets looks the function up at call time
    L.location_targets = lambda joints, root=0: joints - joints[:, root:root + 1]
cfg = A.AdaptConfig(checkpoint=a.checkpoint, data=a.data, cams=cams, out=f"runs/diagnostics/{name}",
                    epochs=a.epochs, limit=a.limit, lr=a.lr, weight_3d=a.weight_3d, bf16=not a.fp32)
summary = A.adapt(cfg)
adapted, payload = load_checkpoint(summary["checkpoint"])
after_p = predict_split(adapted, a.data, "test", cameras=list(cams))
after = evaluate_pair(after_p[cams[0]], after_p[cams[1]], r_learned=payload["rotation"].numpy())
out = Path("docs/results/diagnostics") / f"{name}.json"
out.write_text(json.dumps({"pair": cams, "change": name, "baseline": before, "s2dhand": after}, indent=1) + "\n")
print({k: (round(before[k], 1), round(after[k], 1)) for k in ("mono_m", "dual_m", "dual_m_true_r")})
