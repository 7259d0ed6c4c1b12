"""Diagnostics, not product paths: one reduced-size in-domain cell (1 epoch, the first 600
adapt pairs, N = 1000) with one thing changed, to find what makes in-domain adaptation worse.

    .venv/bin/python -m diagnostics.in_domain_cell --oracle-r0     # R0 = the rig's true R
    .venv/bin/python -m diagnostics.in_domain_cell --lr 5e-5       # a tenth of the paper's lr
    .venv/bin/python -m diagnostics.in_domain_cell --frozen-bn     # BatchNorm statistics kept
    .venv/bin/python -m diagnostics.in_domain_cell --only heatmap  # one loss term (heatmap | 3d)
    .venv/bin/python -m diagnostics.in_domain_cell --no-bone-norm  # L* in the teacher's own scale
    .venv/bin/python -m diagnostics.in_domain_cell --weight-3d peak  # D*/L* weights (target_weights)
    .venv/bin/python -m diagnostics.in_domain_cell --oracle-fraction 0.5  # labels half way to the truth

Writes docs/results/diagnostics/<name>.json (baseline and adapted figures of the pair).
A thin caller of `adapter.adapt.adapt`: each change is one of its settings (AdaptConfig:
lr, freeze_bn, loss weights, bone_norm, weight_3d, precision) or injection points (the initial R,
the pseudo-label function); nothing of the adapter is replaced.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from adapter.adapt import AdaptConfig, LabelFn, adapt
from adapter.checkpoint import load_checkpoint
from adapter.evaluate import evaluate_pair, predict_split, true_rotation
from adapter.loss import location_targets
from adapter.teacher import WEIGHTS_3D, TeacherView

DEFAULT_CHECKPOINT = "models/pretrained/detnet_light_indomain.pt"
OUT_DIR = Path("docs/results/diagnostics")
_SIZE = {"epochs": 1, "limit": 600, "batch_size": AdaptConfig.batch_size, "rgr_iters": AdaptConfig.rgr_iters,
         "n_init": AdaptConfig.n_init}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    p.add_argument("--data", default="data/h1")
    p.add_argument("--cams", nargs=2, default=["top_left", "top_right"])
    p.add_argument("--oracle-r0", action="store_true", help="initial R = the rig's true R (from the test labels)")
    p.add_argument("--frozen-bn", action="store_true", help="AdaptConfig.freeze_bn")
    p.add_argument("--lr", type=float, default=AdaptConfig.lr)
    p.add_argument("--no-bone-norm", action="store_true",
                   help="location targets = pseudo-labels as they are, not divided by their own 0 -> 9 bone")
    p.add_argument("--only", choices=["heatmap", "3d"], help="train on that loss term alone")
    p.add_argument("--oracle-fraction", type=float,
                   help="labels = the teacher moved this fraction of the way to the ground truth (both at unit "
                        "0 -> 9 bone) in place of the pseudo-labels; 1: the ground truth, an upper bound for this size")
    p.add_argument("--fp32", action="store_true",
                   help="fp32 (else --precision auto: bf16 where it is native and faster)")
    p.add_argument("--weight-3d", choices=WEIGHTS_3D, default="teacher", help="AdaptConfig.weight_3d")
    for key, default in _SIZE.items():
        p.add_argument(f"--{key.replace('_', '-')}", type=int, default=default, help=f"AdaptConfig.{key}")
    p.add_argument("--out-dir", type=Path, default=OUT_DIR, help="where <name>.json goes")
    p.add_argument("--work", type=Path, default=Path("runs/diagnostics"), help="the adaptation's folders")
    return p


def cell_name(a: argparse.Namespace) -> str:
    """The result's name: the pair and every change from the reduced cell's defaults."""
    size = [f"{getattr(a, k)}{k}" for k in ("batch_size", "rgr_iters", "n_init") if getattr(a, k) != _SIZE[k]]
    return (f"{Path(a.checkpoint).stem}_" if a.checkpoint != DEFAULT_CHECKPOINT else "") + "-".join(a.cams) + \
        ("_oracle_r0" if a.oracle_r0 else "") + ("_frozen_bn" if a.frozen_bn else "") + \
        (f"_lr{a.lr:g}" if a.lr != AdaptConfig.lr else "") + (f"_only_{a.only}" if a.only else "") + \
        ("_no_bone_norm" if a.no_bone_norm else "") + (f"_weight_{a.weight_3d}" if a.weight_3d != "teacher" else "") + \
        (f"_oracle{a.oracle_fraction:g}" if a.oracle_fraction is not None else "") + ("_fp32" if a.fp32 else "") + \
        (f"_{a.epochs}ep_{a.limit}" if (a.epochs, a.limit) != (1, 600) else "") + "".join(f"_{s}" for s in size)


def oracle_labels(data: str, cams: tuple[str, str], limit: int, fraction: float) -> LabelFn:
    """Labels the teacher moved `fraction` of the way to the ground truth, both at unit 0 -> 9
    bone (loss.location_targets). The labels are read for scoring only, in the order
    adapt's loader reads the unlabeled pairs, and looked up by the batch's indices."""
    from adapter.data.datasets import PairDataset

    labelled = PairDataset(data, "adapt", *cams, labels=True)
    n = min(limit, len(labelled)) if limit else len(labelled)
    gt = [torch.tensor(np.stack([labelled[i][f"joints{v}"] for i in range(n)]), dtype=torch.float32) for v in (1, 2)]

    def labels(index: torch.Tensor, v1: TeacherView, v2: TeacherView, r: torch.Tensor):
        return tuple((1 - fraction) * location_targets(v.joints) + fraction * location_targets(g[index])
                     for v, g in zip((v1, v2), gt))

    return labels


def config(a: argparse.Namespace, out: Path) -> AdaptConfig:
    """The cell's adaptation settings: the paper's, with the changes asked for."""
    weights = {"heatmap": {"loss_delta": 0.0, "loss_location": 0.0}, "3d": {"loss_heatmap": 0.0}}.get(a.only, {})
    return AdaptConfig(checkpoint=a.checkpoint, data=a.data, cams=tuple(a.cams), out=str(out), lr=a.lr,
                       weight_3d=a.weight_3d, precision="fp32" if a.fp32 else "auto", freeze_bn=a.frozen_bn,
                       bone_norm=not a.no_bone_norm,
                       **{k: getattr(a, k) for k in _SIZE}, **weights)


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    cams, name = tuple(a.cams), cell_name(a)
    model, _ = load_checkpoint(a.checkpoint)
    before_p = predict_split(model, a.data, "test", cameras=list(cams))
    before = evaluate_pair(before_p[cams[0]], before_p[cams[1]])
    r0 = true_rotation(before_p[cams[0]], before_p[cams[1]]) if a.oracle_r0 else None
    labels = None if a.oracle_fraction is None else oracle_labels(a.data, cams, a.limit, a.oracle_fraction)
    summary = adapt(config(a, a.work / name), initial_rotation=r0, labels=labels)
    adapted, payload = load_checkpoint(summary["checkpoint"])
    after_p = predict_split(adapted, a.data, "test", cameras=list(cams))
    after = evaluate_pair(after_p[cams[0]], after_p[cams[1]], r_learned=payload["rotation"].numpy())
    a.out_dir.mkdir(parents=True, exist_ok=True)
    out = a.out_dir / f"{name}.json"
    out.write_text(json.dumps({"pair": cams, "change": name, "baseline": before, "s2dhand": after}, indent=1) + "\n")
    print({k: (round(before[k], 1), round(after[k], 1)) for k in ("mono_m", "dual_m", "dual_m_true_r")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
