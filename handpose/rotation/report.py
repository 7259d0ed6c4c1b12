"""RotationReport: what `estimate_rotation` did, its predicted error and the accept decision."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from handpose.rotation.uncertainty import COVERAGE, DEFAULT_MAX_DEG


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np.round(x.astype(np.float64), 10).tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x



@dataclass(frozen=True, eq=False)
class RotationReport:
    """What `estimate_rotation` did. Every R maps view 1 to view 2 (x2 = R @ x1).

    method: the estimate returned ('combined', '2d_rotation_only', '3d_robust', or the
    one asked for). rotations: every estimate computed (None where degenerate).
    degenerate: estimate name -> reasons it was not usable (empty when all were fine).
    ok: the returned R passed its route's checks. Quality figures a caller can threshold
    (see `acceptable`): inlier_ratio, median_sampson_px (of the combined fit when it ran,
    else of RANSAC); angle_2d_3d_deg, angle_combined_3d_deg
    (a gross disagreement flags a failure; the 3D estimate itself is biased on real cameras,
    docs/results/README.md "Relative rotation on real cameras"); spread_3d_deg (frame-to-frame
    disagreement of the 3D route);
    parallax_px (near 0: zero baseline), homography_px (near 0: near-planar points).
    translation_dir: unit t of x2 = R @ x1 + t (combined route). time_offset: fitted capture
    delay of view 2 in frame-time units (only with frame_times).
    predicted_error_deg: the returned R's error, in degrees, predicted to hold for 90 % of
    pairs (see uncertainty.py; inf when nothing could be predicted); predicted_error_2d_deg:
    the same from the images alone (without the 3D prior); leans_on_3d: the images leave part
    of R free (a narrow or weak pair) and the 3D prior decides it; ambiguity_deg: another
    minimum the data cannot exclude; refused: why the pair must not be trusted whatever its
    predicted error (too few frames, a failed check); notes: plain-language remarks.
    covariance: (3, 3) rad^2 of the combined R's left tangent (R = exp(d) R_hat);
    covariance_parts: its statistical part and its bias part per px^2 of uncertainty.BIAS_PX
    (what the sweep's calibration fits). baseline_check_deg: angle between the fitted
    translation direction and the one the hand's rough positions imply (large: a false
    minimum, see estimate._baseline_check_deg).
    """
    method: str
    R: np.ndarray
    ok: bool
    rotations: dict[str, np.ndarray | None]
    translation_dir: np.ndarray | None
    degenerate: dict[str, tuple[str, ...]]
    n_frames: int
    n_frames_3d: int
    spread_3d_deg: float
    outlier_frames_3d: int
    n_points_2d: int = 0
    n_inliers: int = 0
    inlier_ratio: float = float("nan")
    median_sampson_px: float = float("nan")
    median_sampson_all_px: float = float("nan")
    parallax_px: float = float("nan")
    homography_px: float = float("nan")
    cheirality_ratio: float = float("nan")
    angle_2d_3d_deg: float = float("nan")
    angle_combined_3d_deg: float = float("nan")
    angle_combined_2d_deg: float = float("nan")
    combined_start: str | None = None
    time_offset: float | None = None
    predicted_error_deg: float = float("inf")
    predicted_error_2d_deg: float = float("inf")
    leans_on_3d: bool = False
    ambiguity_deg: float = 0.0
    refused: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    baseline_check_deg: float = float("nan")
    covariance: np.ndarray | None = None
    covariance_parts: dict[str, np.ndarray] | None = None

    def acceptable(self, max_deg: float | None = None, *, min_inlier_ratio: float = 0.4,
                   max_sampson_px: float = 4.0, max_angle_to_3d_deg: float = 60.0) -> bool:
        """Whether to trust R for a use that tolerates max_deg degrees of error (default
        DEFAULT_MAX_DEG): not refused, its route's checks passed, and the predicted error
        (which covers the true one for >= 90 % of pairs) within max_deg. Image-based results
        must also keep the old sanity checks: enough inliers, a small epipolar error, and no
        gross disagreement with the 3D estimate (itself biased by tens of degrees on real cameras,
        docs/results/README.md, hence the loose default)."""
        limit = DEFAULT_MAX_DEG if max_deg is None else float(max_deg)
        if not self.ok or self.refused or not self.predicted_error_deg <= limit:
            return False
        if self.method not in ("combined", "2d_epipolar", "2d_rotation_only"):
            return True
        angle = self.angle_combined_3d_deg if self.method == "combined" else self.angle_2d_3d_deg
        return bool(self.inlier_ratio >= min_inlier_ratio and self.median_sampson_px <= max_sampson_px
                    and not angle > max_angle_to_3d_deg)

    @property
    def coverage(self) -> float:
        """The fraction of pairs whose true error the predicted one is meant to cover."""
        return COVERAGE

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict: matrices as nested lists, NaN as None."""
        return _jsonable(asdict(self))


