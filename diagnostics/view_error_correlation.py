"""Diagnostic, not a product path: do the two views' errors cancel? ABM and RGR can only
correct what the second view sees differently. This takes each camera pair's `adapt` frames,
aligns every prediction as the evaluation does (wrist at the origin, 0 -> 9 bone scaled to the
truth's), maps view 2's error vector into view 1 with the rig's true R, and reports, per frame,
the cosine between the two views' 21x3 error vectors (0: independent, 1: the same mistake) and
how much of the error the plain average of the two views removes (about 29 % for independent
errors of equal size, 1 - 1/sqrt(2); 0 for identical ones). Ground truth is read for scoring.

    .venv/bin/python -m diagnostics.view_error_correlation \
        --models in=models/pretrained/detnet_light_indomain.pt ray=models/pretrained/detnet_light_indomain_ray.pt
    .venv/bin/python -m diagnostics.view_error_correlation --frame ray \
        --models "in, ray-read"=models/pretrained/detnet_light_indomain.pt

Writes docs/results/diagnostics/view_error_correlation.json (rows accumulate by name).
"""

import argparse
import json
from pathlib import Path

import numpy as np

from adapter.checkpoint import load_checkpoint, trained_frame
from adapter.data.datasets import camera_pairs
from adapter.evaluate import common_frames, true_rotation
from adapter.study import cached_predictions
from handpose.crop import LABEL_FRAMES
from handpose.geometry import wrist_align
from handpose.metrics import align_prediction

OUT = Path("docs/results/diagnostics/view_error_correlation.json")


def pair_errors(pred1: np.ndarray, gt1: np.ndarray, pred2: np.ndarray, gt2: np.ndarray,
                r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both views' aligned error vectors (F, 21, 3) mm, view 2's rotated into view 1
    (R maps view 1 to view 2: j2 = j1 @ R.T, so j1 = j2 @ R)."""
    e1 = align_prediction(pred1, gt1) - wrist_align(gt1)
    e2 = (align_prediction(pred2, gt2) - wrist_align(gt2)) @ r
    return e1, e2


def correlation(e1: np.ndarray, e2: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame: cosine of the two (21*3) error vectors, and the share of the mean joint
    error that averaging the views removes. (F, 21, 3) x2 -> {"cosine", "removed"}: (F,)."""
    a, b = e1.reshape(len(e1), -1), e2.reshape(len(e2), -1)
    cosine = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    single = (np.linalg.norm(e1, axis=2).mean(1) + np.linalg.norm(e2, axis=2).mean(1)) / 2
    removed = 1.0 - np.linalg.norm((e1 + e2) / 2, axis=2).mean(1) / np.maximum(single, 1e-12)
    return {"cosine": cosine, "removed": removed}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--models", nargs="+", required=True, help="name=checkpoint (read in the frame it was trained in)")
    p.add_argument("--data", nargs="+", default=["data/h1"])
    p.add_argument("--cache", type=Path, default=Path("runs/study"))
    p.add_argument("--frame", choices=LABEL_FRAMES, default=None,
                   help="read every model's joints in this frame (default: the frame each was trained in)")
    a = p.parse_args()
    result = json.loads(OUT.read_text()) if OUT.exists() else {}
    for spec in a.models:
        name, checkpoint = spec.split("=", 1)
        frame = a.frame or trained_frame(load_checkpoint(checkpoint)[1])
        for root in a.data:
            preds = cached_predictions(checkpoint, root, "adapt", a.cache, frame)
            rows, per_pair = [], []
            for c1, c2 in camera_pairs(root):
                pa, pb = preds[c1], preds[c2]
                ia, ib = common_frames(pa, pb)
                e1, e2 = pair_errors(pa.pred[ia], pa.gt[ia], pb.pred[ib], pb.gt[ib], true_rotation(pa, pb))
                c = correlation(e1, e2)
                per_pair.append(c)
                rows.append({"pair": f"{c1}-{c2}", "frames": len(ia), "cosine_median": float(np.median(c["cosine"])),
                             "removed_mean": float(c["removed"].mean())})
            cos = np.concatenate([c["cosine"] for c in per_pair])
            removed = np.concatenate([c["removed"] for c in per_pair])
            key = f"{name} {Path(root).name}"
            result[key] = {"checkpoint": checkpoint, "frame": frame, "data": root,
                           "cosine_median": float(np.median(cos)), "cosine_mean": float(cos.mean()),
                           "removed_mean": float(removed.mean()), "pairs": rows}
            print(f"{key} ({frame} frame): error cosine between the views median {np.median(cos):.2f}, "
                  f"mean {cos.mean():.2f}; the average of the two removes {100 * removed.mean():.1f} % of the error "
                  f"(independent errors: about 29 %)")
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
