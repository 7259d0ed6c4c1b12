"""Relative rotation of a camera pair from hand predictions: 3D only, 2D epipolar, or both,
with a predicted error that says when the estimate is wrong, and joint rotation averaging
over three or more cameras.

Convention (DESIGN.md): every R here maps view-1 camera coordinates to view-2 for column
vectors, x2 = R @ x1 (rows: J2 ≈ J1 @ R.T); a translation direction t, where there is one,
completes it as x2 = R @ x1 + t (unit length, view-2 axes, scale unknown). Camera axes are
x right, y down, z forward; pixel coordinates (u, v) are full-image pixels, pixel-centre
convention, in the undistorted pinhole model unless distortion coefficients are given.

One entry point per job:

- `estimate_rotation` (estimate.py): one pair. The 3D route (route3d.py), the 2D epipolar
  route (route2d.py, on the two-view geometry of handpose.epipolar), the combined robust
  refinement (refine.py), the predicted error (uncertainty.py) and the `RotationReport`
  (report.py) with `acceptable(max_deg)`.
- `average_rotations` / `estimate_rotations` (averaging.py): three or more cameras; pair
  rotations made cycle consistent (R_jk R_ij ≈ R_ik), the inconsistent pair found and fixed.

numpy + OpenCV only (the shared package's dependency set; no scipy, no torch).
"""

from handpose.crop import crop_to_full, invert_affine
from handpose.rotation.averaging import Averaged, average_rotations, cycle_errors_deg, estimate_rotations
from handpose.rotation.estimate import estimate_rotation
from handpose.rotation.refine import Combined
from handpose.rotation.report import RotationReport
from handpose.rotation.route2d import Epipolar, rotation_from_epipolar
from handpose.rotation.route3d import Rotation3D, rotation_from_3d
from handpose.rotation.so3 import robust_mean_rotation, so3_exp, so3_log

__all__ = [
    "so3_log", "so3_exp", "robust_mean_rotation", "invert_affine", "crop_to_full",
    "Rotation3D", "Epipolar", "Combined", "RotationReport",
    "rotation_from_3d", "rotation_from_epipolar", "estimate_rotation",
    "Averaged", "average_rotations", "cycle_errors_deg", "estimate_rotations",
]
