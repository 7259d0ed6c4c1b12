"""handpose.rotation's predicted error, refusals, RANSAC variants and cycle consistency."""

import inspect
import os
from pathlib import Path

import numpy as np
import pytest

from bench.synthetic_pairs import Noise, generator_cameras, synthetic_pair
from handpose.geometry import axis_angle_to_matrix, rotation_angle
from handpose.rotation import RotationReport, estimate_rotation, uncertainty
from handpose.rotation.averaging import average_rotations, cycle_errors_deg
from handpose.rotation.uncertainty import error_quantile_deg


def _pair(seed: int, angle: float, frames: int, noise: Noise | None = None):
    noise = Noise() if noise is None else noise
    rng = np.random.default_rng(seed)
    c1, c2, centre = generator_cameras(rng, angle)
    return synthetic_pair(rng, c1, c2, centre, frames, noise)


def test_estimate_rotation_signature_unchanged():
    params = inspect.signature(estimate_rotation).parameters
    assert list(params) == ["j1", "j2", "conf1", "conf2", "uv1", "uv2", "K1", "K2", "dist1", "dist2", "method",
                            "threshold_px", "scale_px", "prior_sigma_deg", "prior_weight", "frame_times",
                            "min_conf", "epipolar_kw"]
    assert [params[k].default for k in ("method", "threshold_px", "scale_px", "prior_sigma_deg",
                                        "prior_weight", "frame_times", "min_conf")] == ["auto", 4.0, 3.0, 20.0,
                                                                                       1.0, None, 0.0]
    assert RotationReport.__module__ == "handpose.rotation.report"


@pytest.mark.slow
def test_predicted_error_covers_the_true_one_on_a_seeded_synthetic_set():
    pairs = [_pair(100 + i, angle, frames) for i, (angle, frames) in
             enumerate([(40, 60), (60, 80), (90, 60), (120, 100), (150, 60), (170, 80), (75, 120), (100, 50),
                        (135, 70), (25, 90)])]
    covered, widths = [], []
    for p in pairs:
        r, rep = estimate_rotation(**p.inputs())
        covered.append(rotation_angle(r, p.R_true) <= rep.predicted_error_deg)
        widths.append(rep.predicted_error_deg)
    # 90 % coverage is the claim (bench/bench_rotation_sweep.py measures it on ~500 pairs);
    # on 10 seeded pairs at most one miss.
    assert sum(covered) >= 9, (covered, widths)
    assert np.median(widths) < 15.0  # and the prediction is not vacuous


def test_twenty_frames_are_refused_never_acceptable():
    p = _pair(7, 90, 20)
    r, rep = estimate_rotation(**p.inputs())
    assert rep.refused and "too few co-visible frames" in rep.refused[0]
    assert not rep.acceptable() and not rep.acceptable(max_deg=90.0)
    assert np.isfinite(r).all()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_cameras_5_degrees_apart_are_flagged_or_right(seed):
    p = _pair(seed, 5, 80)
    r, rep = estimate_rotation(**p.inputs())
    err = rotation_angle(r, p.R_true)
    # Never a yes with a wrong R; a yes is allowed only when the prediction holds.
    if rep.acceptable():
        assert err <= rep.predicted_error_deg <= uncertainty.DEFAULT_MAX_DEG
    else:
        assert rep.refused or rep.predicted_error_deg > uncertainty.DEFAULT_MAX_DEG or rep.leans_on_3d


def test_acceptable_default_threshold_and_the_callers_threshold():
    p = _pair(11, 120, 120, Noise(white_px=0.5, drift_px=0.0, bias_mm=0.0, shared_mm=0.0, outlier_frac=0.0,
                                   wrong_hand_frac=0.0, max_k1=0.0))
    r, rep = estimate_rotation(**p.inputs())
    assert rotation_angle(r, p.R_true) < 1.0
    assert rep.acceptable() is True  # default threshold uncertainty.DEFAULT_MAX_DEG
    assert rep.acceptable(max_deg=rep.predicted_error_deg + 0.01)
    assert not rep.acceptable(max_deg=rep.predicted_error_deg - 0.01)
    assert not rep.acceptable(max_deg=5.0, min_inlier_ratio=1.01)  # the old checks still apply
    d = rep.to_dict()
    assert d["predicted_error_deg"] == pytest.approx(rep.predicted_error_deg)


def test_3d_only_estimate_is_never_acceptable_by_default(rng):
    p = _pair(5, 60, 60)
    _, rep = estimate_rotation(p.j1, p.j2)
    assert rep.method == "3d_robust" and rep.leans_on_3d
    assert rep.predicted_error_deg == uncertainty.THREE_D_BIAS_DEG and not rep.acceptable()


def test_error_quantile_matches_monte_carlo():
    rng = np.random.default_rng(0)
    for eig in ([1.0, 1.0, 1.0], [4.0, 1.0, 0.1], [1.0, 0.0, 0.0]):
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        cov = np.radians(1.0) ** 2 * (q * np.array(eig)) @ q.T
        d = rng.multivariate_normal(np.zeros(3), cov, size=200_000)
        mc = np.degrees(np.quantile(np.linalg.norm(d, axis=1), 0.9))
        assert error_quantile_deg(cov) == pytest.approx(mc, rel=0.05)
    assert error_quantile_deg(np.full((3, 3), np.inf)) == np.inf


@pytest.mark.parametrize("variant", ["ransac", "magsac", "usac_accurate", "lmeds"])
def test_ransac_variants_recover_the_rotation(variant):
    p = _pair(21, 90, 60, Noise(white_px=1.0, drift_px=0.0, bias_mm=0.0, shared_mm=0.0, outlier_frac=0.1,
                                 wrong_hand_frac=0.0, max_k1=0.0))
    r, rep = estimate_rotation(**p.inputs(), ransac=variant)
    assert rep.method == "combined" and rotation_angle(r, p.R_true) < 2.0
    with pytest.raises(ValueError, match="ransac must be one of"):
        estimate_rotation(**p.inputs(), ransac="nope")


def _three_camera_rotations(seed: int, n_cams: int = 3):
    rng = np.random.default_rng(seed)
    a = [np.eye(3)] + [axis_angle_to_matrix(rng.normal(size=3), rng.uniform(40, 150)) for _ in range(n_cams - 1)]
    return a


def test_cycle_consistency_repairs_a_corrupted_pair_among_three_cameras():
    # Three cameras, pairs estimated from their own synthetic data; pair (0, 2) gets bad data
    # (few frames, heavy noise, many wrong-hand frames), the others good data.
    rng = np.random.default_rng(3)
    c0, c1, centre = generator_cameras(rng, 70)
    _, c2, _ = generator_cameras(np.random.default_rng(4), 60)
    # Put camera 2 at 110 deg from camera 1 and looking at the same hand (rotate c1 about the hand).
    from bench.synthetic_pairs import Camera
    turn = axis_angle_to_matrix(np.array([0.0, 1.0, 0.2]), 110.0)
    c2 = Camera(c1.K, c1.R @ turn.T, c1.t)  # x_c2 = c1.R turn^T x_w + t: camera 1 turned about the origin
    cams = [c0, c1, c2]
    bad = Noise(white_px=12.0, outlier_frac=0.3, wrong_hand_frac=0.3)
    est, preds, truth = {}, {}, {}
    for (i, j), noise, n in (((0, 1), Noise(), 120), ((1, 2), Noise(), 120), ((0, 2), bad, 32)):
        p = synthetic_pair(np.random.default_rng([5, i, j]), cams[i], cams[j], centre, n, noise)
        r, rep = estimate_rotation(**p.inputs())
        est[(i, j)], preds[(i, j)], truth[(i, j)] = r, rep.predicted_error_deg, p.R_true
    # Corrupt it for sure: whatever the estimator made of the bad data, turn it 25 deg further.
    est[(0, 2)] = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 25.0) @ est[(0, 2)]
    preds[(0, 2)] = max(preds[(0, 2)], 12.0)
    before = rotation_angle(est[(0, 2)], truth[(0, 2)])
    cyc = cycle_errors_deg(est)[(0, 1, 2)]
    out = average_rotations(est, preds)
    assert cyc > 10.0 and before > 10.0, (cyc, before)
    assert out.inconsistent == ((0, 2),), (preds, out.residual_deg, cyc)
    after = rotation_angle(out.pairs[(0, 2)], truth[(0, 2)])
    assert after < 0.5 * before and after <= out.predicted_error_deg[(0, 2)]
    for k in ((0, 1), (1, 2)):  # the good pairs are left where they were, within their errors
        assert rotation_angle(out.pairs[k], truth[k]) <= preds[k]
    assert cycle_errors_deg(out.pairs)[(0, 1, 2)] < 1e-6


def test_averaging_finds_a_confident_wrong_pair_among_four_cameras():
    a = _three_camera_rotations(8, 4)
    rng = np.random.default_rng(9)
    est = {}
    for i in range(4):
        for j in range(i + 1, 4):
            noise = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0.5, 2.0))
            est[(i, j)] = noise @ a[j] @ a[i].T
    truth = dict((k, a[k[1]] @ a[k[0]].T) for k in est)
    est[(1, 3)] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 30.0) @ est[(1, 3)]  # confidently wrong
    out = average_rotations(est, {k: 4.0 for k in est})
    assert out.inconsistent == ((1, 3),), out.residual_deg
    assert rotation_angle(out.pairs[(1, 3)], truth[(1, 3)]) < 3.0
    assert all(rotation_angle(out.pairs[k], truth[k]) < 3.0 for k in est)


def test_averaging_needs_connected_cameras():
    with pytest.raises(ValueError, match="not connected"):
        average_rotations({(0, 1): np.eye(3), (2, 3): np.eye(3)})


# ----------------------------------------------------------------------------- real pairs

def _shared() -> Path:
    env = os.environ.get("S2DHAND_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared"


REAL = _shared() / "data" / "multiview_real" / "mediapipe_4cams.npz"


@pytest.mark.skipif(not REAL.exists(), reason=f"real multi-view capture not found at {REAL} "
                                              f"(set S2DHAND_SHARED to the shared folder)")
@pytest.mark.slow
def test_real_pairs_median_and_coverage():
    data = np.load(REAL)
    w, h = (float(v) for v in data["image_size_wh"])
    uv = data["img_landmarks_norm"][..., :2].astype(np.float64) * np.array([w, h])
    errs, covered = [], []
    for a, b in data["pairs"]:
        key = f"pair_{a}_{b}"
        frames = data[f"{key}_frames"].astype(np.int64)
        r, rep = estimate_rotation(data[f"{key}_world_1"].astype(float), data[f"{key}_world_2"].astype(float),
                                   uv1=uv[a, frames], uv2=uv[b, frames], K1=data["K"][a], K2=data["K"][b],
                                   frame_times=frames)
        err = rotation_angle(r, data[f"{key}_R"])
        errs.append(err)
        covered.append(err <= rep.predicted_error_deg)
    assert np.median(errs) <= 4.0, errs
    assert all(covered), (errs, covered)


@pytest.mark.skipif(not REAL.exists(), reason=f"real multi-view capture not found at {REAL} "
                                              f"(set S2DHAND_SHARED to the shared folder)")
@pytest.mark.slow
def test_real_four_cameras_averaged_jointly():
    from handpose.rotation import estimate_rotations

    data = np.load(REAL)
    w, h = (float(v) for v in data["image_size_wh"])
    uv = data["img_landmarks_norm"][..., :2].astype(np.float64) * np.array([w, h])
    n_cam, n = uv.shape[:2]
    j = np.full((n_cam, n, 21, 3), np.nan)
    for a, b in data["pairs"]:  # each camera's world landmarks, from the pairs it is in
        frames = data[f"pair_{a}_{b}_frames"].astype(np.int64)
        j[a, frames] = data[f"pair_{a}_{b}_world_1"]
        j[b, frames] = data[f"pair_{a}_{b}_world_2"]
    views = {c: {"j": j[c], "uv": uv[c], "K": data["K"][c], "frame_times": np.arange(n, dtype=float)}
             for c in range(n_cam)}
    out, reports = estimate_rotations(views)
    errs = {tuple(map(int, (a, b))): rotation_angle(out.pairs[(int(a), int(b))], data[f"pair_{a}_{b}_R"])
            for a, b in data["pairs"]}
    assert len(reports) == 6 and max(out.cycles_deg.values()) > 1.0  # measured pairs do not close
    assert cycle_errors_deg(out.pairs) and max(cycle_errors_deg(out.pairs).values()) < 1e-6
    assert np.median(list(errs.values())) <= 4.0, errs
    assert all(errs[k] <= out.predicted_error_deg[k] for k in errs), (errs, out.predicted_error_deg)
