"""The crop's ray frame (handpose.crop.crop_ray_rotation): the geometry, labels in that frame
(SingleViewDataset, pre-training's --label-frame) and predictions taken back to the camera
(adapter.evaluate's --frame ray)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from adapter.checkpoint import load_checkpoint, save_checkpoint, trained_frame
from adapter.data.__main__ import main as data_cli
from adapter.data.datasets import SingleViewDataset
from adapter.detnet import build_detnet
from adapter.evaluate import main as evaluate_cli
from adapter.evaluate import predict_split
from adapter.pretrain import PretrainConfig, load_crops, pretrain
from handpose.crop import camera_to_ray, crop_ray_rotation, ray_to_camera
from handpose.geometry import rotation_angle

RIGS = Path(__file__).resolve().parents[2] / "rigs"
K = np.array([[250.0, 0.0, 319.5], [0.0, 250.0, 239.5], [0.0, 0.0, 1.0]])
M = np.diag([-1.0, 1.0, 1.0])


def _centre_ray(k: np.ndarray, box: np.ndarray) -> np.ndarray:
    c = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1.0])
    r = np.linalg.inv(k) @ c
    return r / np.linalg.norm(r)


def test_the_rotation_points_the_crop_centre_ray_down_z(rng):
    boxes = np.concatenate([rng.uniform(-50, 500, (20, 2)), np.zeros((20, 2))], 1)
    boxes[:, 2:] = boxes[:, :2] + rng.uniform(40, 200, (20, 1))
    r = crop_ray_rotation(np.broadcast_to(K, (20, 3, 3)), boxes)
    assert r.shape == (20, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    for ri, box in zip(r, boxes):
        np.testing.assert_allclose(ri @ _centre_ray(K, box), [0.0, 0.0, 1.0], atol=1e-12)
        # the smallest such rotation: its angle is the ray's tilt from the optical axis
        tilt = np.degrees(np.arccos(_centre_ray(K, box)[2]))
        assert rotation_angle(ri) == pytest.approx(tilt, abs=1e-9)


def test_a_centred_crop_needs_no_rotation_and_a_mirrored_one_the_mirrored_rotation():
    centred = np.array([269.5, 189.5, 369.5, 289.5])  # centred on the principal point
    np.testing.assert_allclose(crop_ray_rotation(K, centred), np.eye(3), atol=1e-12)
    box = np.array([480.0, 300.0, 600.0, 420.0])
    # the same crop mirrored about the principal point's column: x -> 2 cx - x
    mirrored = np.array([2 * 319.5 - box[2], box[1], 2 * 319.5 - box[0], box[3]])
    np.testing.assert_allclose(crop_ray_rotation(K, mirrored), M @ crop_ray_rotation(K, box) @ M, atol=1e-12)


def test_camera_and_ray_frames_round_trip(rng):
    r = crop_ray_rotation(K, np.array([0.0, 0.0, 120.0, 120.0]))
    joints = rng.normal(0, 50, (3, 21, 3))
    ray = camera_to_ray(joints, r)
    np.testing.assert_allclose(ray_to_camera(ray, r), joints, atol=1e-9)
    np.testing.assert_allclose(ray[0, 4], r @ joints[0, 4], atol=1e-9)  # x_ray = R x_cam


@pytest.fixture(scope="module")
def headset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("frame") / "h1"
    assert data_cli(["synth", "--domain", "headset", "--rig", str(RIGS / "headset1.json"), "--frames", "8",
                     "--test-frac", "0.25", "--train-frac", "0.25", "--left-frac", "0.5", "--out", str(root),
                     "--workers", "1", "--quiet", "--seed", "3"]) == 0
    return root


def test_ray_labels_are_the_camera_labels_rotated_about_the_camera(headset):
    cam = SingleViewDataset(headset, "test", label_frame="camera")
    ray = SingleViewDataset(headset, "test", label_frame="ray")
    sides = set()
    for i in range(len(cam)):
        a, b = cam[i], ray[i]
        r = np.asarray(a["ray_rotation"])
        if a["mirrored"]:  # the mirrored crop's own ray frame is M R M
            r = M @ r @ M
        sides.add(a["side"])
        np.testing.assert_allclose(np.asarray(b["joints"]), camera_to_ray(np.asarray(a["joints"], np.float64), r),
                                   atol=1e-3)
        np.testing.assert_array_equal(np.asarray(a["uv"]), np.asarray(b["uv"]))  # 2D is unchanged
    assert sides == {"left", "right"}  # both mirroring branches were checked
    with pytest.raises(ValueError, match="unknown label frame"):
        SingleViewDataset(headset, "test", label_frame="world")


def test_ray_frame_predictions_are_the_raw_ones_taken_back_to_the_camera(headset):
    torch.manual_seed(0)
    model = build_detnet("light")
    raw = predict_split(model, headset, "test", frame="camera")
    back = predict_split(model, headset, "test", frame="ray")
    ds = SingleViewDataset(headset, "test")
    rotations = {(str(ds.ann["camera"][r]), int(ds.ann["frame"][r])):
                 crop_ray_rotation(ds.ann["K"][r], ds.ann["box"][r]) for r in ds.rows}
    for name, c in raw.items():
        for k, frame in enumerate(c.frames):
            np.testing.assert_allclose(back[name].pred[k], ray_to_camera(c.pred[k], rotations[(name, int(frame))]),
                                       atol=1e-9)
        np.testing.assert_array_equal(back[name].gt, c.gt)  # the truth stays in the camera frame
    with pytest.raises(ValueError, match="unknown frame"):
        predict_split(model, headset, "test", frame="crop")


@pytest.mark.slow
def test_pretraining_in_the_ray_frame_is_recorded_and_evaluated_in_it(headset, tmp_path, capsys):
    crops = load_crops((str(headset),), "train", label_frame="ray")
    camera = load_crops((str(headset),), "train")
    assert not torch.allclose(crops.joints, camera.joints)
    summary = pretrain(PretrainConfig(data=(str(headset),), out=str(tmp_path / "pre"), epochs=1, batch_size=8,
                                      warmup_steps=1, precision="fp32", label_frame="ray"))
    payload = torch.load(summary["checkpoint"], weights_only=False)
    assert trained_frame(payload) == "ray"
    assert trained_frame({"pretrain_config": {"epochs": 1}}) == "camera"  # older checkpoints
    out = tmp_path / "eval"
    assert evaluate_cli(["--checkpoint", summary["checkpoint"], "--data", str(headset), "--out", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["frame"] == "ray"
    assert evaluate_cli(["--checkpoint", summary["checkpoint"], "--data", str(headset), "--out", str(out),
                         "--frame", "camera"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["frame"] == "camera"


@pytest.fixture(scope="module")
def random_model(tmp_path_factory) -> Path:
    torch.manual_seed(1)
    return save_checkpoint(tmp_path_factory.mktemp("model") / "random.pt", build_detnet("light"),
                           reference_bone_mm=80.0)


@pytest.mark.slow
def test_ray_frame_adaptation_relates_the_views_in_the_cameras(headset, random_model, tmp_path):
    """With --frame ray the pseudo-labels are made from camera-frame joints (each view's
    ray-frame output rotated by its crop's rotation) and handed back in the ray frame."""
    from adapter.adapt import AdaptConfig, adapt
    from adapter.pairset import load_pairs
    from adapter.teacher import initial_rotation_from, teacher_predict
    from handpose.geometry import kabsch, mean_rotation

    cams = ("top_left", "bottom_right")
    pairs = load_pairs(str(headset), "adapt", cams, rays=True)
    assert pairs.rays.shape == (len(pairs), 2, 3, 3)
    model = load_checkpoint(random_model)[0].eval()
    x1, x2 = pairs.batch(torch.arange(len(pairs)))
    j1 = teacher_predict(model, x1).joints.double().numpy() @ pairs.rays[:, 0].numpy()
    j2 = teacher_predict(model, x2).joints.double().numpy() @ pairs.rays[:, 1].numpy()
    r0 = initial_rotation_from(model, pairs, len(pairs), frame="ray").double().numpy()
    np.testing.assert_allclose(r0, mean_rotation(kabsch(j1, j2)), atol=1e-5)

    seen = []

    def identity_labels(index, v1, v2, r):  # records what the merge would see, changes nothing
        seen.append((index.clone(), v1.joints.clone(), v2.joints.clone()))
        return v1.joints, v2.joints

    cfg = AdaptConfig(checkpoint=str(random_model), data=str(headset), cams=cams, out=str(tmp_path / "run"),
                      epochs=1, batch_size=2, n_init=len(pairs), precision="fp32", frame="ray")
    summary = adapt(cfg, labels=identity_labels)
    assert summary["finished"] and summary["config"]["frame"] == "ray"
    first_index, first_v1, _ = seen[0]
    teacher_ray = teacher_predict(model, pairs.batch(first_index)[0]).joints
    np.testing.assert_allclose(first_v1.numpy(), (teacher_ray @ pairs.rays[first_index, 0].float()).numpy(), atol=1e-4)
    # the labels went back to the ray frame: identity labels moved nothing
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    assert log["steps"][0]["pseudo_shift_mm"] == pytest.approx(0.0, abs=1e-3)
    assert trained_frame(torch.load(summary["checkpoint"], weights_only=False)) == "ray"


def test_ray_frame_needs_crop_geometry_and_a_ray_model_is_not_exported(headset, random_model, tmp_path):
    from adapter.adapt import AdaptConfig, adapt
    from adapter.errors import ConfigError
    from adapter.export.sources import project_source
    from handpose.bundle import BundleError

    folder = tmp_path / "pairs"
    for view in ("view1", "view2"):
        (folder / view).mkdir(parents=True)
        ds = SingleViewDataset(headset, "adapt", cameras=["top_left" if view == "view1" else "top_right"])
        for i in range(2):
            (folder / view / f"{i}.png").write_bytes((headset / str(ds.ann["image"][ds.rows[i]])).read_bytes())
    with pytest.raises(ConfigError, match="ray frame needs each crop's intrinsics and box"):
        adapt(AdaptConfig(checkpoint=str(random_model), data=str(folder), out=str(tmp_path / "run"),
                          frame="ray", precision="fp32"))
    with pytest.raises(ConfigError, match="frame must be one of"):
        AdaptConfig(frame="world")
    ray_model = save_checkpoint(tmp_path / "ray.pt", load_checkpoint(random_model)[0],
                                pretrain_config={"label_frame": "ray"})
    with pytest.raises(BundleError, match="ray frame"):
        project_source(ray_model, None, None)


@pytest.mark.slow
def test_the_study_caches_each_frame_apart_and_relates_ray_views_in_the_cameras(headset, random_model, tmp_path):
    from adapter.study import cached_predictions, study

    cache = tmp_path / "cache"
    camera = cached_predictions(str(random_model), str(headset), "test", cache)
    ray = cached_predictions(str(random_model), str(headset), "test", cache, "ray")
    assert len(list(cache.glob("*.npz"))) == 2  # one file per frame: a ray read never reuses a camera one
    again = cached_predictions(str(random_model), str(headset), "test", cache, "ray")
    for name in camera:
        assert not np.allclose(camera[name].pred, ray[name].pred)
        np.testing.assert_array_equal(again[name].pred, ray[name].pred)
        np.testing.assert_array_equal(camera[name].gt, ray[name].gt)
    result = study(str(random_model), [str(headset)], cache, "ray")
    assert result["frame"] == "ray" and len(result["pairs"]) == 6
