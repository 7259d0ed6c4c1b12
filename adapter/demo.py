"""Demo: DetNet on one real stereo pair (STB, frame 0), per-view and fused 3D joints.

The hand boxes come from STB's own labels projected into each image (standing in for a
hand detector); the joints come from the network alone. STB shows a left hand, so both
crops are mirrored to right before the network, and the outputs mirrored back.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from adapter.paths import DEFAULT_CHECKPOINT, STB_DIR
from handpose.crop import crop_image, square_box
from handpose.geometry import fuse, kabsch, rotation_angle
from handpose.metrics import joint_errors
from handpose.skeleton import DEFAULT_REFERENCE_BONE_MM, JOINT_NAMES


def stb_frame0(stb: Path) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Boxes of frame 0's hand in the left and right STB images, and its 21 joints (mm, this
    project's order, true left hand; the same in both cameras up to a shift, as the pair is
    rectified), both from STB's labels."""
    from scipy.io import loadmat

    from adapter.data.hand_model import stb_to_project
    from handpose.skeleton import mirror_joints

    para = loadmat(stb / "B1Counting_BB.mat")["handPara"][:, :, :1]  # (3, 21, 1) mm, left cam
    joints = para[:, :, 0].T
    cam = json.loads((stb / "camera_params.json").read_text())["BB2Stereo"]
    u = cam["fx"] * joints[:, 0] / joints[:, 2] + cam["tx"]
    v = cam["fy"] * joints[:, 1] / joints[:, 2] + cam["ty"]
    u_right = u - cam["fx"] * cam["baseline"] / joints[:, 2]
    boxes = square_box(np.stack([u, v], -1), 1.5), square_box(np.stack([u_right, v], -1), 1.5)  # the reference's
    return boxes, mirror_joints(stb_to_project(para)[0])  # stb_to_project mirrors to a right hand


STB_IMAGES = ("BB_left_0.png", "BB_right_0.png")


def stb_crops(stb: Path) -> tuple[np.ndarray, np.ndarray]:
    """Frame 0's two crops (2, 128, 128, 3) uint8 RGB, boxes from STB's labels (stb_frame0),
    and its joints (21, 3) mm; FileNotFoundError (its `filename` set) for an image that cannot be read."""
    images = []
    for name in STB_IMAGES:
        image = cv2.imread(str(stb / name), cv2.IMREAD_COLOR)
        if image is None:
            error = FileNotFoundError(f"cannot read {stb / name}")
            error.filename = str(stb / name)
            raise error
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    boxes, truth = stb_frame0(stb)
    return np.stack([crop_image(im, box)[0] for im, box in zip(images, boxes)]), truth


def predict_stb(model, crops: np.ndarray, bone_mm: float):
    """Both views of the STB crops (a left hand, mirrored into the network) and their fusion
    in view 1's frame with R = identity (the pair is rectified): (ViewPrediction, fused (21, 3) mm)."""
    from adapter.predict import predict_crops

    pred = predict_crops(model, crops, left=True, bone_mm=bone_mm)
    fused1, _ = fuse(pred.joints[0], pred.joints[1], np.eye(3), pred.confidence[0], pred.confidence[1])
    return pred, fused1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m adapter demo", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--trunk", default="light", help="trunk to build when no checkpoint exists")
    args = parser.parse_args(argv)

    import torch

    from adapter.checkpoint import load_checkpoint
    from adapter.detnet import build_detnet
    try:
        crops, truth = stb_crops(STB_DIR)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    bone_mm = DEFAULT_REFERENCE_BONE_MM
    if args.checkpoint.is_file():
        model, payload = load_checkpoint(args.checkpoint)
        bone_mm = float(payload.get("reference_bone_mm", bone_mm))
        print(f"model: {args.checkpoint} ({model.cfg.trunk} trunk)")
    else:
        torch.manual_seed(0)
        model = build_detnet(args.trunk).eval()
        print(f"model: NO CHECKPOINT at {args.checkpoint}; untrained {args.trunk} DetNet (seed 0):"
              " the joints below are meaningless until a pre-trained model is shipped")

    pred, fused1 = predict_stb(model, crops, bone_mm)
    print(f"{'joint':<12}{'left view (mm)':>27}{'right view (mm)':>27}{'fused (mm)':>27}  conf L/R")
    for j, name in enumerate(JOINT_NAMES):
        row = [f"{pred.joints[v, j, 0]:8.1f}{pred.joints[v, j, 1]:8.1f}{pred.joints[v, j, 2]:8.1f}" for v in (0, 1)]
        row.append(f"{fused1[j, 0]:8.1f}{fused1[j, 1]:8.1f}{fused1[j, 2]:8.1f}")
        print(f"{name:<12}" + "".join(f"{c:>27}" for c in row)
              + f"  {pred.confidence[0, j]:.2f}/{pred.confidence[1, j]:.2f}")
    angle = float(rotation_angle(kabsch(pred.joints[0], pred.joints[1]), np.eye(3)))
    # STB's labels, used here only to score the output (wrist-relative, scale-aligned).
    err = [float(joint_errors(j, truth).mean()) for j in (pred.joints[0], pred.joints[1], fused1)]
    print(f"error vs STB labels: left {err[0]:.1f} mm, right {err[1]:.1f} mm, fused {err[2]:.1f} mm")
    print(f"summary: 2 views, mean confidence {pred.confidence.mean():.2f}, "
          f"views disagree by {angle:.1f}° of rotation (0° for a perfect estimator)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
