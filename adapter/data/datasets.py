"""torch Datasets over the generated sets and over real data a user brings (docs/data.md).

The index of the loaders, each in the module named for what it reads:
- `generated`: `SingleViewDataset(root, split)` (labelled crops, left hands mirrored),
  `PairDataset(root, split, cam1, cam2, labels=False)` (the two cameras' crops of each
  frame; without labels=True no label key exists in the items at all), `headset_cameras`,
  `camera_pairs`, `rig_relative_rotation` (the rig's true R, x_cam2 = R @ x_cam1, rows
  J2 ≈ J1 @ R.T, for evaluation).
- `assemblyhands`: `AssemblyHandsDataset` / `AssemblyHandsPairDataset` (AssemblyHands ego
  annotations, joints reordered to this project's order).
- `pairs`: `FolderPairDataset` (unlabelled pairs view1/NAME.png + view2/NAME.png, optional
  boxes; unusable pairs skipped and counted, up to a limit), `VideoPairDataset` (two
  synchronised videos, iterable).
- `loading`: what they share (`DataError`, `read_image`, `to_tensor`, `view_crop`, mirroring).

Every image reaches the network as float32 (3, 128, 128) in [-0.5, 0.5]
(handpose.crop.normalise_image); grayscale is replicated to 3 channels. Corrupt, missing or
mismatched files raise `DataError` naming the file. Callers import from here.
"""

from __future__ import annotations

from .assemblyhands import (
                            ASSEMBLYHANDS_TO_PROJECT,
                            AssemblyHandsDataset,
                            AssemblyHandsPairDataset,
                            assemblyhands_to_project,
)
from .generated import (
                            REQUIRED_ANNOTATIONS,
                            PairDataset,
                            SingleViewDataset,
                            camera_pairs,
                            headset_cameras,
                            load_annotations,
                            read_meta,
                            rig_relative_rotation,
)
from .loading import DataError, load_json, mirror_image, mirror_labels, read_image, to_tensor, view_crop
from .pairs import IMAGE_EXTENSIONS, MAX_SKIPPED, FolderPairDataset, SkippedPair, VideoPairDataset, load_boxes

__all__ = ["ASSEMBLYHANDS_TO_PROJECT", "IMAGE_EXTENSIONS", "MAX_SKIPPED",
           "REQUIRED_ANNOTATIONS", "AssemblyHandsDataset", "AssemblyHandsPairDataset",
           "DataError", "FolderPairDataset", "PairDataset", "SingleViewDataset", "SkippedPair",
           "VideoPairDataset", "assemblyhands_to_project", "camera_pairs", "headset_cameras",
           "load_annotations", "load_boxes", "load_json", "mirror_image", "mirror_labels",
           "read_image", "read_meta", "rig_relative_rotation", "to_tensor",
           "view_crop"]
