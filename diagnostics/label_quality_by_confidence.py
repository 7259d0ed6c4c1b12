"""Diagnostic, not a product path: are the pseudo-labels better than the teacher where the
loss looks? The location / delta terms weight each joint by the teacher's heatmap, so a joint
counts about as conf² in the squared error. This scores the teacher and its ABM + RGR
pseudo-labels (R0 from all adapt pairs, as adaptation starts) per joint, pooled over every
camera pair of a headset, per teacher-confidence quartile and with the loss's conf² weight.
Ground-truth visibility is read for scoring only.

    .venv/bin/python -m diagnostics.label_quality_by_confidence \
        --checkpoint models/pretrained/detnet_light_indomain.pt --data data/h1

Writes docs/results/diagnostics/label_quality_<checkpoint stem>_<headset>.json. With a
ray-frame model the views are rotated to their cameras first (`--frame`, as `adapt --frame ray`).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from adapter import s2dhand
from adapter.checkpoint import load_checkpoint, trained_frame
from adapter.data.datasets import camera_pairs
from adapter.evaluate import common_frames, true_rotation
from adapter.study import cached_predictions
from handpose.crop import LABEL_FRAMES
from handpose.metrics import joint_errors


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", default="models/pretrained/detnet_light_indomain.pt")
    p.add_argument("--data", default="data/h1")
    p.add_argument("--cache", type=Path, default=Path("runs/study"))
    p.add_argument("--frame", choices=LABEL_FRAMES, default=None,
                   help="the frame the network's joints are in (default: the one it was trained in); "
                        "the views are related and scored in the cameras either way, as adapt does")
    a = p.parse_args(argv)
    frame = a.frame or trained_frame(load_checkpoint(a.checkpoint)[1])

    preds = cached_predictions(a.checkpoint, a.data, "adapt", a.cache, frame)
    rows = {name: {"conf": [], "other": [], "vis": [], "teacher": [], "label": []} for name in ("r0", "true_r")}
    for c1, c2 in camera_pairs(a.data):
        pa, pb = preds[c1], preds[c2]
        ia, ib = common_frames(pa, pb)
        j1, j2 = torch.from_numpy(pa.pred[ia]), torch.from_numpy(pb.pred[ib])
        k1, k2 = torch.from_numpy(pa.conf[ia]), torch.from_numpy(pb.conf[ib])
        for name, r in (("r0", s2dhand.initial_rotation(j1, j2)), ("true_r", torch.from_numpy(true_rotation(pa, pb)))):
            y1, y2 = s2dhand.pseudo_labels(j1, j2, k1, k2, r)
            for j, y, k, o, pr, idx in ((j1, y1, k1, k2, pa, ia), (j2, y2, k2, k1, pb, ib)):
                rows[name]["conf"].append(k.numpy())
                rows[name]["other"].append(o.numpy())
                rows[name]["vis"].append(pr.visible[idx])
                rows[name]["teacher"].append(joint_errors(j.numpy(), pr.gt[idx]))
                rows[name]["label"].append(joint_errors(y.numpy(), pr.gt[idx]))

    result = {"checkpoint": a.checkpoint, "data": a.data, "frame": frame}
    for name, d in rows.items():
        conf, other, vis, t, y = (np.concatenate(d[k]).ravel() for k in ("conf", "other", "vis", "teacher", "label"))
        w = conf ** 2
        w_label = np.maximum(conf, other) ** 2  # the confidence of the view a beta = inf label mostly came from
        edges = np.quantile(conf, [0, 0.25, 0.5, 0.75, 1.0])
        bins = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (conf >= lo) & (conf <= hi)
            bins.append({"conf": [float(lo), float(hi)], "joints": int(m.sum()), "visible": float(vis[m].mean()),
                         "teacher_mm": float(t[m].mean()), "label_mm": float(y[m].mean()),
                         "label_better": float((y[m] < t[m]).mean())})
        result[name] = {"teacher_mm": float(t.mean()), "label_mm": float(y.mean()),
                        "teacher_conf2_mm": float((w * t).sum() / w.sum()),
                        "label_conf2_mm": float((w * y).sum() / w.sum()),
                        "teacher_maxconf2_mm": float((w_label * t).sum() / w_label.sum()),
                        "label_maxconf2_mm": float((w_label * y).sum() / w_label.sum()),
                        "visible": {"teacher_mm": float(t[vis > 0].mean()), "label_mm": float(y[vis > 0].mean())},
                        "hidden": {"teacher_mm": float(t[vis == 0].mean()), "label_mm": float(y[vis == 0].mean())},
                        "quartiles": bins}
        print(f"{name}: plain teacher {t.mean():.1f} -> label {y.mean():.1f} mm; conf²-weighted "
              f"{result[name]['teacher_conf2_mm']:.1f} -> {result[name]['label_conf2_mm']:.1f}; "
              "max(conf1, conf2)²-weighted "
              f"{result[name]['teacher_maxconf2_mm']:.1f} -> {result[name]['label_maxconf2_mm']:.1f}; visible "
              f"{result[name]['visible']['teacher_mm']:.1f} -> {result[name]['visible']['label_mm']:.1f}; hidden "
              f"{result[name]['hidden']['teacher_mm']:.1f} -> {result[name]['hidden']['label_mm']:.1f}")
        for b in bins:
            print(f"  conf {b['conf'][0]:.2f}-{b['conf'][1]:.2f}: visible {b['visible']:.2f}, "
                  f"teacher {b['teacher_mm']:.1f}"
                  f" -> label {b['label_mm']:.1f} mm, label better for {100 * b['label_better']:.0f} %")
    out = Path("docs/results/diagnostics") / f"label_quality_{Path(a.checkpoint).stem}_{Path(a.data).name}.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
