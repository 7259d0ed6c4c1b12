"""The ONNX Runtime engine on the shipped bundle: the same numbers as the torch path, left
hands un-mirrored, 2D back in image pixels, clear errors for bad images and boxes, and the
Mono-M of `adapter evaluate` on the same crops."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from adapter.checkpoint import load_checkpoint
from adapter.demo import stb_frame0
from adapter.paths import STB_DIR
from adapter.predict import predict_crops
from adapter.s2dhand import attention_merge
from handpose.crop import crop_image, crop_to_full, full_image_box
from service.engine import Engine, EngineOptions, ImageError, PairInput, check_box, decode_image
from tests.support.jobs import shipped_bundle


@pytest.fixture(scope="module")
def engine() -> Engine:
    e = Engine.load(shipped_bundle())
    e.warmup()
    return e


@pytest.fixture(scope="module")
def torch_model(engine: Engine):
    model, payload = load_checkpoint(engine.bundle_dir / "checkpoint.pt")
    return model, float(payload["reference_bone_mm"])


@pytest.fixture(scope="module")
def stb():
    boxes, _ = stb_frame0(STB_DIR)
    images = [decode_image((STB_DIR / n).read_bytes(), field=f"view{i + 1}")
              for i, n in enumerate(("BB_left_0.png", "BB_right_0.png"))]
    return images, boxes


def test_engine_matches_the_torch_path_on_the_stb_pair(engine, torch_model, stb):
    model, bone = torch_model
    images, boxes = stb
    [out] = engine.predict([PairInput(images[0], images[1], boxes[0], boxes[1], left=True)])
    assert out.bundle_id == engine.bundle_id
    assert engine.manifest.reference_bone_mm == pytest.approx(bone)
    crops = np.stack([crop_image(im, b)[0] for im, b in zip(images, boxes)])
    ref = predict_crops(model, crops, left=True, bone_mm=bone)
    for k, view in enumerate((out.view1, out.view2)):
        np.testing.assert_allclose(view.joints_mm, ref.joints[k], atol=1e-3)  # mm
        np.testing.assert_allclose(view.confidence, ref.confidence[k], atol=1e-5)
        np.testing.assert_allclose(view.uv, crop_to_full(ref.uv[k], view.crop_affine), atol=1e-9)
        np.testing.assert_allclose(view.box, boxes[k])
        assert np.abs(view.joints_mm[0]).max() == 0.0  # wrist-aligned
    f1, f2 = attention_merge(torch.from_numpy(ref.joints[:1]), torch.from_numpy(ref.joints[1:]),
                             torch.from_numpy(ref.confidence[:1]), torch.from_numpy(ref.confidence[1:]),
                             torch.eye(3, dtype=torch.float64))
    np.testing.assert_allclose(out.fused1, f1.numpy()[0], atol=1e-3)
    np.testing.assert_allclose(out.fused2, f2.numpy()[0], atol=1e-3)
    assert 0.0 <= out.disagreement_deg <= 180.0


def test_left_hand_is_the_mirror_image_of_a_right_hand(engine, stb):
    """A flipped image with the flipped box and left=True gives the network the same crop:
    joints come back with x negated and uv mirrored about the image width."""
    images, _ = stb
    h, w = images[0].shape[:2]
    box = np.array([200.5, 150.5, 328.5, 278.5])  # 128 px: the crop is a pixel-exact copy
    flipped_box = np.array([w - 1 - box[2], box[1], w - 1 - box[0], box[3]])
    right, left = engine.predict([
        PairInput(images[0], images[1], box, box, left=False),
        PairInput(images[0][:, ::-1].copy(), images[1][:, ::-1].copy(), flipped_box, flipped_box, left=True)])
    sign = np.array([-1.0, 1.0, 1.0])
    for a, b in ((right.view1, left.view1), (right.view2, left.view2)):
        np.testing.assert_allclose(b.joints_mm, a.joints_mm * sign, atol=1e-9)
        np.testing.assert_allclose(b.uv[:, 0], (w - 1) - a.uv[:, 0], atol=1e-9)
        np.testing.assert_allclose(b.uv[:, 1], a.uv[:, 1], atol=1e-9)
    # The fused joints go through the graph's mirrored branch (M R M, the RMS scale) in fp32:
    # equal to float rounding (a millionth of a millimetre here), not bit for bit.
    np.testing.assert_allclose(left.fused1, right.fused1 * sign, atol=1e-4)
    np.testing.assert_allclose(left.fused2, right.fused2 * sign, atol=1e-4)


def test_batch_equals_one_by_one_and_hand_scale(engine, stb):
    images, boxes = stb
    pairs = [PairInput(images[0], images[1], boxes[0], boxes[1], left=True),
             PairInput(images[1], images[0], None, None),
             PairInput(images[0][..., 0], images[1][..., 0], boxes[0], boxes[1], left=True, hand_scale_mm=100.0)]
    batch = engine.predict(pairs)
    for p, b in zip(pairs, batch):
        [one] = engine.predict([p])
        np.testing.assert_allclose(one.fused1, b.fused1, atol=1e-4)
        np.testing.assert_allclose(one.view2.uv, b.view2.uv, atol=1e-4)
    np.testing.assert_allclose(batch[1].view1.box, full_image_box(*images[1].shape[:2]))
    gray = engine.predict([PairInput(images[0][..., 0], images[1][..., 0], boxes[0], boxes[1], left=True)])[0]
    np.testing.assert_allclose(batch[2].view1.joints_mm,
                               gray.view1.joints_mm * 100.0 / engine.manifest.reference_bone_mm, atol=1e-6)


def test_decode_image_and_its_errors(tmp_path: Path):
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[..., 0] = 255  # red
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    assert ok
    out = decode_image(png.tobytes())
    assert out.shape == (20, 30, 3) and out[0, 0].tolist() == [255, 0, 0]
    ok, jpg = cv2.imencode(".jpg", np.full((16, 24), 128, np.uint8))
    gray = decode_image(jpg.tobytes())
    assert gray.shape == (16, 24, 3) and abs(int(gray[0, 0, 0]) - 128) <= 2
    with pytest.raises(ImageError) as e:
        decode_image(b"", field="view1")
    assert e.value.code == "image_empty" and e.value.field == "view1"
    with pytest.raises(ImageError) as e:
        decode_image(b"this is not an image", field="view2")
    assert e.value.code == "image_undecodable" and e.value.field == "view2"
    with pytest.raises(ImageError) as e:
        decode_image(png.tobytes(), max_pixels=599)
    assert e.value.code == "image_too_large"
    with pytest.raises(ImageError) as e:
        decode_image(jpg.tobytes(), max_pixels=100)
    assert e.value.code == "image_too_large"
    with pytest.raises(ImageError) as e:
        decode_image(png.tobytes()[:40])  # truncated
    assert e.value.code == "image_undecodable"


@pytest.mark.parametrize("box,code", [((10, 10, 5, 20), "box_invalid"), ((0, 0, float("nan"), 9), "box_invalid"),
                                      ((1, 2, 3), "box_invalid"), ((700, 10, 800, 100), "box_outside_image"),
                                      ((-50, -50, -1, -1), "box_outside_image")])
def test_bad_boxes_are_refused_with_a_code(engine, stb, box, code):
    images, boxes = stb
    with pytest.raises(ImageError) as e:
        engine.predict([PairInput(images[0], images[1], boxes[0], np.array(box, dtype=float))])
    assert e.value.code == code and e.value.field == "box2"
    with pytest.raises(ImageError) as e:
        engine.predict([PairInput(np.zeros((0, 5, 3), np.uint8), images[1])])
    assert e.value.code == "image_empty" and e.value.field == "view1"
    np.testing.assert_allclose(check_box(None, 480, 640, "box1"), full_image_box(480, 640))


def test_run_checks_shapes_and_options(engine):
    with pytest.raises(ValueError, match="expected view1"):
        engine.run(np.zeros((2, 3, 64, 64)), np.zeros((2, 3, 64, 64)), np.zeros(2))
    with pytest.raises(ValueError, match="graph_optimization"):
        EngineOptions(graph_optimization="max").session_options()
    e = Engine.load(engine.bundle_dir, EngineOptions(intra_op_threads=1, graph_optimization="basic"))
    z = np.zeros((1, 3, 128, 128), np.float32)
    a, b = e.run(z, z, np.zeros(1)), engine.run(z, z, np.zeros(1))
    np.testing.assert_allclose(a["joints1"], b["joints1"], atol=1e-4)


def test_engine_mono_m_equals_adapter_evaluate_on_the_same_crops(engine, torch_model, tmp_path):
    """`adapter evaluate`'s torch predictions against the engine's on a headset test split made now."""
    from adapter.data.datasets import SingleViewDataset
    from adapter.evaluate import CameraPredictions, evaluate_pair, predict_split
    from adapter.export.crops import generated_headset

    model, bone = torch_model
    root = generated_headset(tmp_path / "h", frames=3, split="test")
    ref = predict_split(model, root, "test")
    ds = SingleViewDataset(root, "test", mirror_left=False)
    identity_box = np.array([-0.5, -0.5, 127.5, 127.5])  # the stored crop itself, pixel for pixel
    rows = {}
    for i in range(len(ds)):
        r = int(ds.rows[i])
        image = cv2.cvtColor(cv2.imread(str(root / str(ds.ann["image"][r])), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        rows.setdefault(str(ds.ann["camera"][r]), []).append((int(ds.ann["frame"][r]), image,
                                                              str(ds.ann["side"][r]) == "left",
                                                              ds.ann["joints_cam"][r]))
    cams = sorted(rows)
    mine = {}
    for cam in cams:
        items = sorted(rows[cam], key=lambda t: t[0])
        outs = engine.predict([PairInput(it[1], it[1], identity_box, identity_box, left=it[2], hand_scale_mm=bone)
                               for it in items])
        mine[cam] = CameraPredictions(np.array([t[0] for t in items]), np.stack([o.view1.joints_mm for o in outs]),
                                      np.stack([o.view1.confidence for o in outs]),
                                      np.stack([t[3] for t in items]).astype(np.float64),
                                      np.ones((len(items), 21), bool))
    for a, b in (("top_left", "top_right"), ("bottom_left", "bottom_right")):
        theirs = evaluate_pair(ref[a], ref[b])["mono_m"]
        ours = evaluate_pair(mine[a], mine[b])["mono_m"]
        assert abs(theirs - ours) <= 0.1, (a, b, theirs, ours)


def test_pose_postprocessing_units_mirroring_and_rotation():
    from handpose.geometry import axis_angle_to_matrix
    from handpose.pose import MIRROR, disagreement_deg, effective_rotation, postprocess_fused, postprocess_view

    rng = np.random.default_rng(3)
    j = rng.normal(size=(2, 21, 3))
    uv = rng.uniform(0, 127, size=(2, 21, 2))
    affine = np.tile(np.array([[0.5, 0.0, -10.0], [0.0, 0.5, -20.0]]), (2, 1, 1))
    v = postprocess_view(j, np.full((2, 21), 0.5), uv, np.array([False, True]), np.array([80.0, 70.0]), affine)
    np.testing.assert_allclose(v.joints[0], (j[0] - j[0, :1]) * 80.0)
    np.testing.assert_allclose(v.joints[1], (j[1] - j[1, :1]) * 70.0 * np.array([-1.0, 1.0, 1.0]))
    np.testing.assert_allclose(v.uv_crop[1, :, 0], 127.0 - uv[1, :, 0])
    np.testing.assert_allclose(v.uv_full[0], (uv[0] - [-10.0, -20.0]) / 0.5)
    np.testing.assert_allclose(postprocess_fused(j, True, 1.0)[..., 0], -(j - j[:, :1])[..., 0])
    r = axis_angle_to_matrix(np.array([0.2, 1.0, 0.3]), 40.0)
    np.testing.assert_allclose(effective_rotation(r, [False, True]), np.stack([r, MIRROR @ r @ MIRROR]))
    # mirrored views are related by M R M
    a = j[0] - j[0, :1]
    np.testing.assert_allclose(disagreement_deg((a @ MIRROR)[None], (a @ r.T @ MIRROR)[None], MIRROR @ r @ MIRROR),
                               [0.0], atol=1e-6)
    with pytest.raises(ValueError, match="positive"):
        postprocess_view(j, np.zeros((2, 21)), uv, False, -1.0)
