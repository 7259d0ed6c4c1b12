"""Synthetic data generator: hand model, renderer, rigs, on-disk format, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from adapter.data import hand_model as hm
from adapter.data.__main__ import main as cli
from adapter.data.crops import crop_intrinsics
from adapter.data.hand_surface import hand_primitives, occlusion
from adapter.data.raycast import Primitives, raycast
from adapter.data.rig import load_rig, parse_rig
from adapter.errors import RigError
from handpose.crop import apply_affine
from handpose.geometry import rotation_angle, wrist_align

RIGS = Path(__file__).resolve().parents[2] / "rigs"


# ---------------------------------------------------------------------------------------
# Tiny data sets, generated once through the command line
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    h = root / "h1"
    s = root / "src"
    assert cli(["synth", "--domain", "headset", "--rig", str(RIGS / "headset1.json"),
                "--frames", "3", "--test-frac", "0.34", "--train-frac", "0.34",
                "--out", str(h), "--workers", "1", "--quiet", "--seed", "7"]) == 0
    assert cli(["synth", "--domain", "source", "--count", "4", "--test-frac", "0.25",
                "--out", str(s), "--workers", "1", "--quiet", "--seed", "7"]) == 0
    return {"headset": h, "source": s}


def _ann(root: Path, split: str) -> dict:
    with np.load(root / split / "annotations.npz") as z:
        return {k: z[k] for k in z.files}


def test_layout_and_meta(tiny_sets):
    h = tiny_sets["headset"]
    meta = json.loads((h / "meta.json").read_text())
    assert meta["domain"] == "headset" and meta["seed"] == 7
    assert meta["splits"] == {"adapt": {"frames": 1, "crops": 4}, "test": {"frames": 1, "crops": 4},
                              "train": {"frames": 1, "crops": 4}}
    assert meta["rig"]["name"] == "headset1"
    ann = _ann(h, "adapt")
    assert ann["image"][0] == "adapt/images/000000_top_left.png"
    assert (h / ann["image"][0]).is_file()
    assert set(ann["camera"]) == {"top_left", "top_right", "bottom_left", "bottom_right"}
    assert ann["joints_cam"].dtype == np.float32 and ann["joints_cam"].shape == (4, 21, 3)
    assert ann["visible"].dtype == bool and ann["crop_affine"].shape == (4, 2, 3)
    # frames are global and disjoint across splits
    frames = {sp: set(_ann(h, sp)["frame"].tolist()) for sp in ("adapt", "test", "train")}
    assert frames == {"adapt": {0}, "test": {1}, "train": {2}}
    src = _ann(tiny_sets["source"], "train")
    assert len(src["image"]) == 3 and set(src["side"]) <= {"left", "right"}


def test_3d_labels_project_onto_2d_labels(tiny_sets):
    for root, split in ((tiny_sets["headset"], "adapt"), (tiny_sets["headset"], "test"),
                        (tiny_sets["source"], "train")):
        a = _ann(root, split)
        for i in range(len(a["image"])):
            j = a["joints_cam"][i].astype(np.float64)
            K = a["K"][i].astype(np.float64)
            full = (j @ K.T)[:, :2] / j[:, 2:3]
            assert np.abs(full - a["uv_full"][i]).max() < 0.5
            crop = apply_affine(a["crop_affine"][i].astype(np.float64), full)
            assert np.abs(crop - a["uv"][i]).max() < 0.5
            kc = crop_intrinsics(K, a["crop_affine"][i].astype(np.float64))
            via_crop_k = (j @ kc.T)[:, :2] / j[:, 2:3]
            assert np.abs(via_crop_k - a["uv"][i]).max() < 0.5
            x0, y0, x1, y1 = a["box"][i]
            assert abs((x1 - x0) - (y1 - y0)) < 1e-3  # square box


def test_views_of_one_frame_are_related_by_the_rig(tiny_sets):
    from adapter.data.datasets import rig_relative_rotation

    h = tiny_sets["headset"]
    a = _ann(h, "test")
    rows = {c: i for i, c in enumerate(a["camera"])}
    rig = load_rig(RIGS / "headset1.json")
    for c1 in rig.names:
        for c2 in rig.names:
            e1 = a["extrinsic"][rows[c1]].astype(np.float64)
            e2 = a["extrinsic"][rows[c2]].astype(np.float64)
            j1 = a["joints_cam"][rows[c1]].astype(np.float64)
            j2 = a["joints_cam"][rows[c2]].astype(np.float64)
            world = (j1 - e1[:, 3]) @ e1[:, :3]  # x_w = R1^T (x1 - t1)
            assert np.abs(world @ e2[:, :3].T + e2[:, 3] - j2).max() < 0.05
            R = rig_relative_rotation(h, c1, c2)
            assert np.allclose(R, rig.relative_rotation(c1, c2))
            assert np.abs(wrist_align(j1) @ R.T - wrist_align(j2)).max() < 0.05


# ---------------------------------------------------------------------------------------
# Renderer
# ---------------------------------------------------------------------------------------


def _brute_sdf(p, a, b, ra, rb, steps=4001):
    s = np.linspace(0.0, 1.0, steps)
    c = a + s[:, None] * (b - a)
    r = ra + s * (rb - ra)
    d = np.linalg.norm(p[..., None, :] - c, axis=-1) - r
    k = d.argmin(-1)
    return d.min(-1), c[k]


@pytest.mark.slow
def test_ray_round_cone_intersection_is_exact():
    rng = np.random.default_rng(3)
    for _ in range(8):
        a = rng.normal(0, 30, 3) + [0, 0, 300]
        b = a + rng.normal(0, 25, 3)
        ra, rb = rng.uniform(3, 20), rng.uniform(3, 20)
        prims = Primitives(a[None], b[None], np.array([ra]), np.array([rb]), np.zeros(1, int))
        target = a + rng.uniform(-0.3, 1.3) * (b - a) + rng.normal(0, 12, (150, 3))
        rd = target / np.linalg.norm(target, axis=-1, keepdims=True)
        t, idx, n = raycast(prims, rd)
        t2, idx2, _ = raycast(prims, rd, cull=False)
        assert np.array_equal(idx, idx2) and np.allclose(t[idx >= 0], t2[idx2 >= 0])
        hit = idx >= 0
        assert hit.any() and (~hit).any()
        p = t[hit, None] * rd[hit]
        sdf, centre = _brute_sdf(p, a, b, ra, rb)
        assert np.abs(sdf).max() < 0.05
        expect = (p - centre) / np.linalg.norm(p - centre, axis=-1, keepdims=True)
        assert np.degrees(np.arccos(np.clip((expect * n[hit]).sum(-1), -1, 1))).max() < 3
        before, _ = _brute_sdf((t[hit, None] - 0.2) * rd[hit], a, b, ra, rb)
        assert (before > 0).all()  # nothing in front of the reported hit
        # misses really miss: every point along the ray stays outside
        miss = rd[~hit][:10]
        near = np.linalg.norm(0.5 * (a + b))
        along = np.linspace(near - 60, near + 60, 480)[None, :, None] * miss[:, None]
        sd, _ = _brute_sdf(along.reshape(-1, 3), a, b, ra, rb, steps=801)
        assert (sd > -1e-6).all()


def _camera_view_of(hand_local, axes_cam, dist=400.0):
    """hand-frame joints -> camera coordinates for hand axes (columns in camera frame)."""
    return hm.place(hand_local, axes_cam[None], np.array([[0.0, 0.0, dist]]))[0]


def test_joint_behind_the_palm_is_hidden():
    shape = hm.template_shape()
    fist = hm.forward_kinematics(shape, hm.clip_to_limits(hm.Articulation(
        mcp_flex=np.full(4, 85.0), abduction=np.zeros(4), pip_flex=np.full(4, 100.0),
        dip_flex=np.full(4, 60.0), thumb=np.array([30.0, 0.0, 40.0, 40.0]), cup=0.3)))
    flat = hm.forward_kinematics(shape, hm.clip_to_limits(hm.Articulation(
        np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), np.array([-10.0, 10, 0, 0]), 0)))
    # Hand axes X, Y, Z -> camera x, y, z: the palmar normal points away from the camera,
    # so the camera sees the back of the hand; a fist's fingertips are curled behind it.
    back = np.eye(3)
    palm = np.diag([-1.0, 1.0, -1.0])  # rotated 180 deg about Y: palm faces the camera
    j = _camera_view_of(hm.canonicalise(fist), back)
    occ = occlusion(hand_primitives(j, shape.radii), j, shape.radii)
    assert occ[[12, 16]].all(), occ  # middle and ring tips hidden behind the back of the hand
    assert not occ[[5, 9, 13]].any()  # the knuckles face the camera
    j = _camera_view_of(hm.canonicalise(flat), palm)
    assert not occlusion(hand_primitives(j, shape.radii), j, shape.radii).any()
    j = _camera_view_of(hm.canonicalise(flat), back)
    assert not occlusion(hand_primitives(j, shape.radii), j, shape.radii).any()


# ---------------------------------------------------------------------------------------
# Hand model, rigs
# ---------------------------------------------------------------------------------------


def test_stb_articulations_are_right_hands_in_project_order():
    poses = hm.load_stb_poses()
    assert poses.shape == (1500, 21, 3)
    ref = np.linalg.norm(poses[:, 9] - poses[:, 0], axis=-1)
    assert np.allclose(ref, ref.mean(), atol=1.0) and 70 < ref.mean() < 85
    # thumb on +X (radial) and fingers flexing toward +Z (palmar) = a right hand
    assert (poses[:, 1, 0] > 0).all() and (poses[:, 17, 0] < 0).all()
    assert poses[:, [8, 12, 16, 20], 2].mean() > 5


def test_shared_dir_env_override(monkeypatch, tmp_path):
    from adapter import paths

    monkeypatch.setenv(paths.SHARED_ENV, str(tmp_path))
    assert paths.shared_dir() == tmp_path
    monkeypatch.delenv(paths.SHARED_ENV)
    assert paths.shared_dir() == paths.REPO_ROOT.parent / "shared"


def test_random_poses_respect_limits_and_bone_lengths():
    rng = np.random.default_rng(0)
    for _ in range(30):
        shape = hm.sample_shape(rng)
        a = hm.sample_articulation(rng)
        assert (a.mcp_flex >= -25).all() and (a.mcp_flex <= 90).all()
        assert (a.pip_flex >= 0).all() and (a.pip_flex <= 110).all()
        j = hm.forward_kinematics(shape, a)
        from handpose.skeleton import PARENTS
        lengths = np.linalg.norm(j[1:] - j[PARENTS[1:]], axis=-1)
        assert np.allclose(lengths, shape.bones[1:], atol=1e-6)
        pose, kind = hm.sample_pose(rng, shape)
        assert kind in ("stb", "random") and pose.shape == (21, 3)
        assert np.allclose(np.linalg.norm(pose[9] - pose[0]), shape.bones[9], atol=1e-6)


def test_rigs_are_valid_and_different():
    r1, r2 = load_rig(RIGS / "headset1.json"), load_rig(RIGS / "headset2.json")
    for rig in (r1, r2):
        assert len(rig.cameras) == 4
        for c in rig.cameras:
            assert 70 <= c.fov_deg()[0] <= 110
        angles = [rotation_angle(rig.relative_rotation(a, b))
                  for i, a in enumerate(rig.names) for b in rig.names[i + 1:]]
        assert min(angles) > 10 and max(angles) - min(angles) > 15  # pairs differ
    assert not np.allclose(r1.relative_rotation("top_left", "bottom_right"),
                           r2.relative_rotation("top_left", "bottom_right"))


def test_rig_validation_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RigError, match="bad.json"):
        load_rig(bad)
    with pytest.raises(RigError, match="missing.json"):
        load_rig(tmp_path / "missing.json")
    spec = json.loads((RIGS / "headset1.json").read_text())
    spec["cameras"][1]["name"] = spec["cameras"][0]["name"]
    with pytest.raises(RigError, match="unique"):
        parse_rig(spec, "x.json")
    spec = json.loads((RIGS / "headset1.json").read_text())
    spec["cameras"][0]["rotation"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    del spec["cameras"][0]["yaw_pitch_roll_deg"]
    with pytest.raises(RigError, match="det"):
        parse_rig(spec, "x.json")


def test_placement_fits_every_camera():
    from adapter.data.scenes import sample_headset_scene

    for name in ("headset1.json", "headset2.json"):
        rig = load_rig(RIGS / name)
        for i in range(5):
            scene, _ = sample_headset_scene(np.random.default_rng(i), rig)
            centre = 0.5 * (scene.joints[0] + scene.joints[9])
            assert 200 < np.linalg.norm(centre) < 650
            for c in rig.cameras:
                cam = scene.joints @ c.R.T + c.t
                uv = cam[:, :2] / cam[:, 2:3] * np.diag(c.K)[:2] + c.K[:2, 2]
                assert (cam[:, 2] > 0).all()
                assert (uv >= 0).all() and (uv[:, 0] < c.width).all() and (uv[:, 1] < c.height).all()


# ---------------------------------------------------------------------------------------
# Determinism
# ---------------------------------------------------------------------------------------


def _tree_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_same_seed_gives_the_same_bytes(tmp_path, tiny_sets):
    args = ["synth", "--domain", "headset", "--rig", str(RIGS / "headset1.json"),
            "--frames", "3", "--test-frac", "0.34", "--train-frac", "0.34", "--quiet",
            "--seed", "7"]
    assert cli(args + ["--out", str(tmp_path / "a"), "--workers", "2"]) == 0
    assert _tree_bytes(tmp_path / "a") == _tree_bytes(tiny_sets["headset"])  # 1 vs 2 workers
    assert cli(args[:-1] + ["8", "--out", str(tmp_path / "b"), "--workers", "1"]) == 0
    other = _tree_bytes(tmp_path / "b")
    assert other["adapt/images/000000_top_left.png"] != \
        _tree_bytes(tmp_path / "a")["adapt/images/000000_top_left.png"]


def test_cli_refuses_to_overwrite_and_reports_bad_rig(tmp_path, tiny_sets, capsys):
    out = str(tiny_sets["source"])
    assert cli(["synth", "--domain", "source", "--count", "2", "--out", out, "--quiet"]) == 1
    assert "already holds" in capsys.readouterr().err
    bad = tmp_path / "rig.json"
    bad.write_text("[]")
    assert cli(["synth", "--domain", "headset", "--rig", str(bad), "--frames", "1",
                "--out", str(tmp_path / "x"), "--quiet"]) == 1
    assert "rig.json" in capsys.readouterr().err


def test_contact_sheet(tiny_sets, tmp_path):
    import cv2

    out = tmp_path / "sheet.png"
    assert cli(["sheet", "--root", str(tiny_sets["headset"]), "--split", "adapt",
                "--by-camera", "--rows", "1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > 4 * 128


def test_rendered_hand_lies_under_its_labels():
    """Visible joints fall on hand pixels of the depth buffer (image and labels aligned),
    and the depth there is near the joint's."""
    from adapter.data.render import render_view
    from adapter.data.scenes import sample_headset_scene, sample_source_scene

    rig = load_rig(RIGS / "headset1.json")
    views = []
    for i in range(3):
        scene, _ = sample_headset_scene(np.random.default_rng(i), rig)
        cam = rig.cameras[i]
        views.append(render_view(scene, cam.R, cam.t, cam.K, (cam.width, cam.height),
                                 "headset", np.random.default_rng(10 + i)))
        scene, K, _, _ = sample_source_scene(np.random.default_rng(i), "left")
        views.append(render_view(scene, np.eye(3), np.zeros(3), K, (640, 480), "source",
                                 np.random.default_rng(20 + i)))
    checked = 0
    for v in views:
        assert v.image.dtype == np.uint8 and v.image.shape[:2] == (128, 128)
        for j in np.flatnonzero(v.visible):
            u, w = np.clip(np.round(v.uv[j]).astype(int), 1, 126)
            patch = v.depth[w - 1:w + 2, u - 1:u + 2]
            assert np.isfinite(patch).any()
            dist = np.linalg.norm(v.joints_cam[j])
            assert np.nanmin(np.where(np.isfinite(patch), np.abs(patch - dist), np.nan)) < 30
            checked += 1
    assert checked > 40


def test_source_domain_is_deterministic(tmp_path):
    args = ["synth", "--domain", "source", "--count", "2", "--test-frac", "0", "--quiet",
            "--workers", "1", "--seed", "5"]
    assert cli(args + ["--out", str(tmp_path / "a")]) == 0
    assert cli(args + ["--out", str(tmp_path / "b")]) == 0
    assert _tree_bytes(tmp_path / "a") == _tree_bytes(tmp_path / "b")
