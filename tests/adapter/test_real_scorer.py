"""The real-set scorer (adapter.real_eval.scorer, registry; bench.bench_real_sets): Mono-M,
Dual-M and the 2D error against figures computed by hand on a two-frame set; MediaPipe's side
runner's npz contract (skipped with a reason where .venv-mediapipe is absent, as in CI); the
registry."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from adapter.real_eval import registry, scorer
from adapter.real_eval.mediapipe_side import RUNNER, SIDE_ENV, SideEnvMissing, side_python
from adapter.real_eval.sets import RealSet
from handpose.geometry import axis_angle_to_matrix

HAVE_SIDE_ENV = (SIDE_ENV / "bin" / "python").is_file()
needs_side_env = pytest.mark.skipif(not HAVE_SIDE_ENV, reason=f"MediaPipe's side environment is not here "
                                    f"({SIDE_ENV}; make it with scripts/mediapipe-env)")


def _two_frames() -> tuple[RealSet, np.ndarray]:
    """Two views of two hands, view 1 = R @ view 0 (60 deg about y), 2D labels on a 640x480
    image; returns the set and R."""
    rng = np.random.default_rng(3)
    gt0 = rng.normal(0.0, 30.0, (2, 21, 3)) + np.array([0.0, 0.0, 500.0])
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 60.0)
    gt1 = gt0 @ r.T
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    uv = {c: (g @ K.T)[..., :2] / (g @ K.T)[..., 2:] for c, g in ((0, gt0), (1, gt1))}
    s = RealSet(name="two", views=("a", "b"), frames={0: np.array([0, 1]), 1: np.array([0, 1])},
                crops={c: (np.zeros((2, 128, 128, 3), np.uint8), np.zeros((2, 2, 3))) for c in (0, 1)},
                reference={0: gt0, 1: gt1}, K=np.stack([K, K]), pair_rotations={(0, 1): r}, uv=uv)
    return s, r


def _methods(s: RealSet) -> dict[str, dict]:
    """'net': view 0 exact but joint 5 of frame 0 3 mm off in x and joint 12 of frame 1 4 mm
    off in z, its 2D (3, 4) px off everywhere; view 1 exact up to scale x2 and a shift (the
    metric wrist-aligns and scales to the 0 -> 9 bone), its 2D exact.
    'mp': like 'net', but it found the hand in frame 0 of each view only."""
    j0 = s.reference[0].copy()
    j0[0, 5, 0] += 3.0
    j0[1, 12, 2] += 4.0
    j1 = s.reference[1] * 2.0 + np.array([10.0, -5.0, 7.0])
    net = {"cams": {0: {"frames": s.frames[0], "joints": j0, "conf": None, "uv": s.uv[0] + np.array([3.0, 4.0])},
                    1: {"frames": s.frames[1], "joints": j1, "conf": None, "uv": s.uv[1].copy()}},
           "rotation": None}
    found = np.array([True, False])
    mp = {"cams": {c: {**v, "found": found} for c, v in net["cams"].items()}, "rotation": None}
    return {"net": net, "mp": mp}


def test_mono_m_dual_m_and_2d_by_hand():
    s, _ = _two_frames()
    out = scorer.score_set(s, _methods(s))
    a, b = out["views"]["a"]["all"]["net"], out["views"]["b"]["all"]["net"]
    # view a: frame 0 has one joint 3 mm off of 21, frame 1 one joint 4 mm off: (3/21 + 4/21) / 2
    assert a["mono_m"] == pytest.approx((3.0 + 4.0) / 42.0, abs=1e-9)
    assert b["mono_m"] == pytest.approx(0.0, abs=1e-9)
    assert a["px_2d_median"] == pytest.approx(5.0) and b["px_2d_median"] == pytest.approx(0.0, abs=1e-9)
    assert a["scored"] == a["frames"] == 2
    pair = out["pairs"]["0-1"]["all"]["net"]
    assert pair["mono_m"] == pytest.approx((1.0 / 6.0 + 0.0) / 2.0, abs=1e-9)
    # calibrated R, view b exact: the fused joints are halfway, so each view's error halves
    assert pair["dual_m_calibrated_r"] == pytest.approx(1.0 / 12.0, abs=1e-9)
    mean = out["mean"]["all"]["net"]
    assert mean["mono_m"] == pytest.approx(1.0 / 12.0, abs=1e-9) and mean["pairs"] == 1
    assert mean["dual_m_calibrated_r"] == pytest.approx(1.0 / 12.0, abs=1e-9)


def test_a_method_that_missed_is_scored_where_it_found_a_hand():
    s, _ = _two_frames()
    out = scorer.score_set(s, _methods(s))
    a = out["views"]["a"]["all"]["mp"]
    assert (a["scored"], a["frames"]) == (1, 2)
    assert a["mono_m"] == pytest.approx(3.0 / 21.0, abs=1e-9)  # frame 0 only
    pair = out["pairs"]["0-1"]["all"]["mp"]
    assert pair["scored"] == 1 and pair["mono_m"] == pytest.approx(3.0 / 42.0, abs=1e-9)
    both = out["views"]["a"]["answered"]  # every method on the frames all of them answered on
    assert both["net"]["mono_m"] == pytest.approx(3.0 / 21.0, abs=1e-9) and both["net"]["frames"] == 1


def test_trained_frames_are_scored_apart():
    s, _ = _two_frames()
    out = scorer.score_set(s, {"net": _methods(s)["net"]}, train_frames=(0, 1))
    assert set(out["views"]["a"]) == {"all", "held_out", "trained"}
    assert out["views"]["a"]["trained"]["net"]["mono_m"] == pytest.approx(3.0 / 21.0, abs=1e-9)
    assert out["views"]["a"]["held_out"]["net"]["mono_m"] == pytest.approx(4.0 / 21.0, abs=1e-9)


def test_registry_lists_the_capture_and_stb():
    assert {"capture", "stb"} <= set(registry.SETS)
    cap = registry.SETS["capture"]
    assert cap.role in registry.ROLES and cap.train_frames == (0, 60)
    assert cap.trained and "0-59" in cap.trained and "distillation" in cap.trained
    assert all(e.role in registry.ROLES for e in registry.SETS.values())
    with pytest.raises(ValueError, match="role"):
        registry.Registered("x", load=lambda: None, role="training", trained=None, about="")
    with pytest.raises(ValueError, match="already"):
        registry.register(registry.Registered("capture", load=lambda: None, role="report", trained=None, about=""))


def test_label_crops_cut_around_the_labels_by_the_margin():
    from handpose.crop import apply_affine

    img = np.zeros((480, 640, 3), np.uint8)
    uv = np.zeros((1, 21, 2)) + np.array([300.0, 200.0])
    uv[0, :, 0] += np.linspace(0.0, 100.0, 21)  # 100 px wide, 0 px tall
    uv[0, 3] = np.nan  # a joint without a label is left out
    crops, aff = registry.label_crops([img], uv, margin=1.25)
    assert crops.shape == (1, 128, 128, 3) and crops.dtype == np.uint8
    ends = apply_affine(aff[0], np.array([[300.0, 200.0], [400.0, 200.0]]))
    assert ends[1, 0] - ends[0, 0] == pytest.approx(128.0 / 1.25)  # 100 px of a 125 px box


def test_the_stb_pair_as_a_set():
    from adapter.real_eval.side_sets import stb_set
    from handpose.crop import apply_affine

    s = stb_set()
    assert s.views == ("left", "right") and s.left[0].all() and s.pair_rotations[(0, 1)].tolist() == np.eye(3).tolist()
    for c in (0, 1):
        assert s.crops[c][0].shape == (1, 128, 128, 3)
        inside = apply_affine(s.crops[c][1][0], s.uv[c][0])  # the labels' extent is 1 / 1.375 of the crop
        assert np.ptp(inside, axis=0).max() == pytest.approx(128.0 / 1.375)


def test_missing_side_env_names_the_script(tmp_path):
    with pytest.raises(SideEnvMissing, match="scripts/mediapipe-env"):
        side_python(tmp_path / "nothing")


@needs_side_env
def test_mediapipe_runner_npz_contract(tmp_path):
    from adapter.demo import stb_crops
    from adapter.paths import STB_DIR

    crops = np.concatenate([stb_crops(STB_DIR)[0], np.full((1, 128, 128, 3), 128, np.uint8)])  # 2 hands, 1 grey
    np.savez(tmp_path / "in.npz", crops=crops)
    subprocess.run([str(side_python()), str(RUNNER), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, capture_output=True)
    with np.load(tmp_path / "out.npz", allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    assert out["world"].shape == (3, 21, 3) and out["uv"].shape == (3, 21, 2)
    assert out["found"].dtype == bool and out["found"].shape == (3,) and out["attempt"].shape == (3,)
    assert out["handedness"].shape == (3,) and str(out["version"]) == "0.10.21"
    assert out["found"][:2].any() and not out["found"][2]  # STB's hands, no hand on grey
    assert np.isnan(out["world"][2]).all() and out["attempt"][2] == -1 and out["handedness"][2] == ""
    f = np.flatnonzero(out["found"])
    bone = np.linalg.norm(out["world"][f, 9] - out["world"][f, 0], axis=-1)
    assert ((bone > 40.0) & (bone < 150.0)).all()  # mm, not metres
    assert ((out["uv"][f] > -20.0) & (out["uv"][f] < 148.0)).all()  # crop px


def test_the_bench_page_and_table_from_a_scored_set(capsys):
    from bench import bench_real_sets as b

    s, _ = _two_frames()
    entry = registry.Registered("two", load=lambda: s, role="selection", trained=None, about="two frames by hand")
    rec = {"role": entry.role, "trained": None, "trained_nothing": True, "about": entry.about, "train_frames": None,
           "views": list(s.views), "frames": {"a": 2, "b": 2}, "pairs": ["0-1"], "has_2d": True, "left_hands": 0,
           "mediapipe": {}, "scores": scorer.score_set(s, _methods(s))}
    report = {"machine": {"cores": 2, "cpu": "x", "load_1min": 0.0, "date": "d"}, "command": b.COMMAND,
              "methods": {"net": "a net", "mp": "MediaPipe"}, "sets": {"two": rec, "gone": {
                  "role": "report", "trained": None, "trained_nothing": True, "about": "", "skipped": "not here"}},
              "seconds": 1.0}
    page = b.markdown(report)
    assert "| two | selection | yes |" in page and "gone: not here" in page
    assert "| all | a | 0.2 (5.0 px) | 0.1 (5.0 px) [1/2] |" in page
    b.print_report(report)
    assert "gone: skipped (not here)" in capsys.readouterr().out


def test_mediapipe_is_imported_by_its_runner_only_and_no_dependency():
    """MediaPipe stays in its side environment: no module but the runner imports it (at the top
    or inside a function), and no requirement of pyproject names it."""
    import ast
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    offenders = []
    for folder in ("adapter", "handpose", "service", "clients", "jobstore", "bench"):
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n.split(".")[0] == "mediapipe" for n in names) and path != RUNNER:
                    offenders.append(f"{path.relative_to(root)}:{node.lineno}")
    assert not offenders, offenders
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    reqs = list(project.get("dependencies", [])) + [r for v in project.get("optional-dependencies", {}).values()
                                                    for r in v]
    assert not [r for r in reqs if "mediapipe" in r.lower()], reqs


def test_a_ray_checkpoint_is_rotated_to_the_camera_and_a_left_hand_mirrored(tmp_path):
    from adapter.checkpoint import load_checkpoint
    from adapter.predict import predict_crops
    from adapter.real_eval.predict import crop_boxes, model_predictions
    from handpose.crop import box_to_affine, crop_ray_rotation, ray_to_camera

    box = np.array([400.0, 50.0, 560.0, 210.0])  # off-centre: the ray frame differs from the camera's
    crop = np.random.default_rng(0).integers(0, 255, (1, 128, 128, 3), dtype=np.uint8)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    s = RealSet(name="one", views=("a",), frames={0: np.array([0])}, crops={0: (crop, box_to_affine(box)[None])},
                reference={0: np.zeros((1, 21, 3))}, K=K[None], pair_rotations={}, left={0: np.array([True])})
    assert crop_boxes(s.crops[0][1]) == pytest.approx(box[None])
    path = "models/pretrained/detnet_light_ray.pt"
    got = model_predictions(path, s, cache_dir=tmp_path)["cams"][0]["joints"]
    model, payload = load_checkpoint(path)
    raw = predict_crops(model, crop, True, bone_mm=float(payload["reference_bone_mm"])).joints
    assert got == pytest.approx(ray_to_camera(raw, crop_ray_rotation(K, box)), abs=1e-6)
    assert model_predictions(path, s, cache_dir=tmp_path)["cams"][0]["joints"] == pytest.approx(got)  # cached


def test_a_2d_only_set_gets_its_2d_error_and_no_mono_m():
    """A set labelled in 2D only (reference NaN, K NaN: has_3d False) is scored in 2D: the
    served 2D's median error against its labels, no Mono-M, no pairs."""
    s, r = _two_frames()
    flat = RealSet(name="flat", views=s.views, frames=s.frames, crops=s.crops,
                   reference={c: np.full_like(v, np.nan) for c, v in s.reference.items()},
                   K=np.full_like(s.K, np.nan), pair_rotations={(0, 1): r}, uv=s.uv)
    assert not flat.has_3d and s.has_3d
    out = scorer.score_set(flat, _methods(s))
    a = out["views"]["a"]["all"]["net"]
    assert a["mono_m"] is None and a["px_2d_median"] == pytest.approx(5.0)
    mean = out["mean"]["all"]["net"]
    assert out["pairs"] == {} and mean["mono_m"] is None and mean["px_2d_median"] == pytest.approx(2.5)
