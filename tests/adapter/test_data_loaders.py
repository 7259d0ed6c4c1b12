"""Loaders: generated sets (single view, pairs), AssemblyHands, folders of pairs, videos."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from adapter.data.__main__ import main as cli
from adapter.data.datasets import (
    ASSEMBLYHANDS_TO_PROJECT,
    AssemblyHandsDataset,
    AssemblyHandsPairDataset,
    DataError,
    FolderPairDataset,
    PairDataset,
    SingleViewDataset,
    VideoPairDataset,
    camera_pairs,
    headset_cameras,
    rig_relative_rotation,
)
from handpose.skeleton import mirror_uv

RIGS = Path(__file__).resolve().parents[2] / "rigs"
SINGLE_KEYS = {"image", "joints", "uv", "visible", "side", "camera", "frame", "mirrored", "ray_rotation"}
PAIR_KEYS = {"image1", "image2", "side", "frame", "cam1", "cam2", "mirrored"}
PAIR_LABELS = {"joints1", "joints2", "uv1", "uv2", "visible1", "visible2", "K1", "K2",
               "crop_affine1", "crop_affine2"}


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("loaders")
    assert cli(["synth", "--domain", "headset", "--rig", str(RIGS / "headset2.json"),
                "--frames", "2", "--test-frac", "0.5", "--train-frac", "0", "--out",
                str(root / "h"), "--workers", "1", "--quiet", "--seed", "3"]) == 0
    assert cli(["synth", "--domain", "source", "--count", "6", "--test-frac", "0",
                "--out", str(root / "s"), "--workers", "1", "--quiet", "--seed", "3"]) == 0
    return root


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_single_view_items(sets):
    ds = SingleViewDataset(sets / "s", "train")
    assert len(ds) == 6
    sides = set()
    for i in range(len(ds)):
        it = ds[i]
        assert set(it) == SINGLE_KEYS
        assert it["image"].dtype == torch.float32 and it["image"].shape == (3, 128, 128)
        assert it["image"].min() >= -0.5 and it["image"].max() <= 0.5
        assert it["joints"].dtype == torch.float32 and it["joints"].shape == (21, 3)
        assert it["uv"].dtype == torch.float32 and it["uv"].shape == (21, 2)
        assert it["visible"].dtype == torch.bool and it["visible"].shape == (21,)
        assert isinstance(it["frame"], int) and it["camera"] == "cam"
        assert it["mirrored"] == (it["side"] == "left")
        sides.add(it["side"])
    assert sides == {"left", "right"}  # seed 3 draws both
    raw = SingleViewDataset(sets / "s", "train", mirror_left=False)
    left = next(i for i in range(len(ds)) if ds[i]["side"] == "left")
    a, b = ds[left], raw[left]
    assert torch.equal(a["image"], b["image"].flip(-1))
    assert torch.allclose(a["uv"], torch.from_numpy(mirror_uv(b["uv"].numpy(), 128)))
    assert torch.allclose(a["joints"][:, 0], -b["joints"][:, 0])
    loader = torch.utils.data.DataLoader(ds, batch_size=3)
    batch = next(iter(loader))
    assert batch["image"].shape == (3, 3, 128, 128) and len(batch["side"]) == 3


def test_headset_gray_pngs_load_as_three_channels(sets):
    ds = SingleViewDataset(sets / "h", "adapt", cameras=["top_left"])
    assert len(ds) == 1
    img = ds[0]["image"]
    assert img.shape == (3, 128, 128) and torch.equal(img[0], img[2])
    png = cv2.imread(str(sets / "h" / ds.ann["image"][0]), cv2.IMREAD_UNCHANGED)
    assert png.ndim == 2  # stored single-channel


def test_pair_loader_without_labels_carries_none(sets):
    assert headset_cameras(sets / "h") == ["top_left", "top_right", "bottom_left",
                                          "bottom_right"]
    assert len(camera_pairs(sets / "h")) == 6
    ds = PairDataset(sets / "h", "adapt", "top_left", "bottom_right")
    assert len(ds) == 1
    it = ds[0]
    assert set(it) == PAIR_KEYS
    assert it["image1"].shape == (3, 128, 128) and it["cam2"] == "bottom_right"
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=1)))
    assert set(batch) == PAIR_KEYS


def test_pair_loader_with_labels(sets):
    ds = PairDataset(sets / "h", "test", "top_right", "bottom_left", labels=True)
    it = ds[0]
    assert set(it) == PAIR_KEYS | PAIR_LABELS
    assert it["K1"].shape == (3, 3) and it["crop_affine2"].shape == (2, 3)
    R = rig_relative_rotation(sets / "h", "top_right", "bottom_left")
    j1 = it["joints1"].double().numpy()
    j2 = it["joints2"].double().numpy()
    assert np.abs((j1 - j1[0]) @ R.T - (j2 - j2[0])).max() < 0.05


def test_missing_and_corrupt_files_name_the_file(sets, tmp_path):
    root = _copy(sets / "h", tmp_path / "h")
    ds = SingleViewDataset(root, "adapt")
    victim = root / ds.ann["image"][1]
    victim.unlink()
    with pytest.raises(DataError, match=victim.name):
        ds[1]
    victim.write_bytes(b"\x89PNG garbage")
    with pytest.raises(DataError, match="corrupt.*" + victim.name):
        ds[1]
    cv2.imwrite(str(victim), np.zeros((64, 64), np.uint8))
    with pytest.raises(DataError, match="expected 128x128.*" + victim.name):
        ds[1]
    pairs = PairDataset(root, "adapt", "top_left", "top_right")
    with pytest.raises(DataError, match=victim.name):
        pairs[0]
    (root / "adapt" / "annotations.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="annotations.npz"):
        SingleViewDataset(root, "adapt")
    with pytest.raises(DataError, match="annotations.npz"):
        SingleViewDataset(root, "nosuchsplit")
    (root / "meta.json").write_text("{")
    with pytest.raises(DataError, match="meta.json"):
        SingleViewDataset(root, "test")


def test_mismatched_annotations_are_refused(sets, tmp_path):
    root = _copy(sets / "h", tmp_path / "h")
    path = root / "test" / "annotations.npz"
    with np.load(path) as z:
        ann = {k: z[k] for k in z.files}
    ann["uv"] = ann["uv"][:-1]
    np.savez(path, **ann)
    with pytest.raises(DataError, match="annotations.npz.*uv"):
        SingleViewDataset(root, "test")
    with np.load(root / "adapt" / "annotations.npz") as z:
        ann = {k: z[k] for k in z.files}
    keep = ann["camera"] != "top_left"
    np.savez(root / "adapt" / "annotations.npz", **{k: v[keep] for k, v in ann.items()})
    with pytest.raises(DataError, match="only one of"):
        PairDataset(root, "adapt", "top_left", "top_right")
    with pytest.raises(DataError, match="no camera"):
        PairDataset(root, "adapt", "top_left", "nose")


# ---------------------------------------------------------------------------------------
# AssemblyHands
# ---------------------------------------------------------------------------------------


def _assemblyhands_fixture(root: Path):
    """Two cameras, one frame, both hands: tiny PNGs and the three annotation JSONs."""
    rng = np.random.default_rng(0)
    seq, frame = "nusar-2021_action_both_9081-c11b", 42
    # Project order right hand, then its AssemblyHands order: ah[ASSEMBLY[j]] = ours[j].
    ours = {"right": rng.normal(0, 40, (21, 3)) + [0, 0, 500],
            "left": rng.normal(0, 40, (21, 3)) + [-100, 0, 520]}
    world = np.zeros((42, 3))
    for k, side in enumerate(("right", "left")):
        world[21 * k + ASSEMBLYHANDS_TO_PROJECT] = ours[side]
    cams = {"HMC_84346135": (np.eye(3), np.zeros(3)),
            "HMC_21176875": (cv2.Rodrigues(np.array([0.1, -0.3, 0.05]))[0], np.array([30., -5, 10]))}
    K = np.array([[200.0, 0, 31.5], [0, 200.0, 23.5], [0, 0, 1]])
    images, anns, intr, extr = [], [], {}, {}
    for i, (cam, (R, t)) in enumerate(cams.items()):
        name = f"ego_images_rectified/test/{seq}/{cam}/{frame:06d}.jpg"
        path = root / "images" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), rng.integers(0, 255, (48, 64), dtype=np.uint8))
        images.append({"id": i, "file_name": name, "seq_name": seq, "camera": cam,
                       "frame_idx": frame, "width": 64, "height": 48})
        anns.append({"id": i, "image_id": i, "joint_valid": [1] * 20 + [0] + [1] * 21,
                     "bbox": {"right": [10, 8, 40, 30], "left": None if i else [5, 5, 25, 25]}})
        intr[cam + "_mono10bit"] = K.tolist()
        extr[cam + "_mono10bit"] = np.concatenate([R, t[:, None]], 1).tolist()
    files = {
        "data": {"images": images, "annotations": anns},
        "calib": {"calibration": {seq: {"intrinsics": intr,
                                        "extrinsics": {f"{frame:06d}": extr}}}},
        "joints": {"annotations": {seq: {f"{frame:06d}": {"world_coord": world.tolist()}}}},
    }
    paths = {}
    for key, obj in files.items():
        paths[key] = root / f"assemblyhands_test_ego_{key}_v1-1.json"
        paths[key].write_text(json.dumps(obj))
    return paths, ours, cams, K


def test_assemblyhands_loads_and_reorders(tmp_path):
    paths, ours, cams, K = _assemblyhands_fixture(tmp_path)
    ds = AssemblyHandsDataset(paths["data"], paths["calib"], paths["joints"], tmp_path / "images")
    assert len(ds) == 3  # right in both cameras, left in the first
    d = ds.load(0)
    assert d["side"] == "right" and d["camera"] == "HMC_84346135" and d["frame"] == 42
    assert np.allclose(d["joints"], ours["right"], atol=1e-3)  # identity extrinsic
    assert d["image"].shape == (128, 128)
    # AssemblyHands' wrist (index 20, invalid here) became joint 0
    assert not d["visible"][0] and d["visible"][1:].all()
    full = d["joints"] @ K.T
    full = full[:, :2] / full[:, 2:3]
    assert np.allclose(full @ d["crop_affine"][:, :2].T + d["crop_affine"][:, 2], d["uv"],
                       atol=1e-3)
    order = [(im["camera"], side) for im, _, side, _ in ds.items]
    d1 = ds.load(order.index(("HMC_21176875", "right")))
    R, t = cams["HMC_21176875"]
    assert np.allclose(d1["joints"], ours["right"] @ R.T + t, atol=1e-3)
    it = ds[order.index(("HMC_84346135", "left"))]
    assert it["side"] == "left" and it["mirrored"]
    assert torch.allclose(it["joints"][:, 0], -torch.from_numpy(ours["left"][:, 0]).float(),
                          atol=1e-3)
    assert it["image"].shape == (3, 128, 128)
    pairs = AssemblyHandsPairDataset(paths["data"], paths["calib"], paths["joints"],
                                     tmp_path / "images", "HMC_84346135", "HMC_21176875")
    assert len(pairs) == 1 and set(pairs[0]) == PAIR_KEYS | {"seq"}
    labelled = AssemblyHandsPairDataset(paths["data"], paths["calib"], paths["joints"],
                                        tmp_path / "images", "HMC_84346135", "HMC_21176875",
                                        labels=True)
    assert PAIR_LABELS <= set(labelled[0])


def test_assemblyhands_missing_image_names_it(tmp_path):
    paths, *_ = _assemblyhands_fixture(tmp_path)
    ds = AssemblyHandsDataset(paths["data"], paths["calib"], paths["joints"], tmp_path / "images")
    victim = tmp_path / "images" / ds.items[0][0]["file_name"]
    victim.unlink()
    with pytest.raises(DataError, match="000042.jpg"):
        ds[0]
    paths["calib"].write_text("{")
    with pytest.raises(DataError, match="ego_calib"):
        AssemblyHandsDataset(paths["data"], paths["calib"], paths["joints"], tmp_path)


# ---------------------------------------------------------------------------------------
# Unlabelled pairs: folders and videos
# ---------------------------------------------------------------------------------------


def test_folder_pairs(tmp_path):
    for v in ("view1", "view2"):
        (tmp_path / v).mkdir()
        for name in ("000001", "000002"):
            cv2.imwrite(str(tmp_path / v / f"{name}.png"),
                        np.full((90, 120, 3), 100 if v == "view1" else 200, np.uint8))
    (tmp_path / "boxes.json").write_text(json.dumps(
        {"000002": {"view1": [10, 10, 60, 70], "side": "left"}}))
    ds = FolderPairDataset(tmp_path, boxes=tmp_path / "boxes.json", mirror_left=True)
    assert len(ds) == 2
    it = ds[0]
    assert set(it) == PAIR_KEYS | {"name"} and it["name"] == "000001"
    assert it["image1"].shape == (3, 128, 128) and it["side"] == "right"
    assert ds[1]["side"] == "left" and ds[1]["mirrored"]
    assert not any(k.startswith(("joints", "uv", "visible")) for k in it)
    (tmp_path / "view2" / "000002.png").unlink()
    with pytest.raises(DataError, match="000002.png has no partner"):
        FolderPairDataset(tmp_path)
    (tmp_path / "view2" / "000002.png").write_bytes(b"junk")
    with pytest.raises(DataError, match="000002.png"):
        FolderPairDataset(tmp_path)[1]


def _pair_folder(root: Path, names, shape=(90, 120, 3)) -> Path:
    for v in ("view1", "view2"):
        (root / v).mkdir(exist_ok=True)
        for name in names:
            cv2.imwrite(str(root / v / f"{name}.png"), np.full(shape, 100, np.uint8))
    return root


def test_folder_pairs_skip_unusable_pairs_up_to_a_limit(tmp_path):
    root = _pair_folder(tmp_path, [f"{i:06d}" for i in range(20)])
    cv2.imwrite(str(root / "view1" / "lonely.png"), np.zeros((8, 8), np.uint8))
    (root / "view2" / "000005.png").write_bytes(b"junk")  # undecodable
    ds = FolderPairDataset(root, max_skipped=0.1)  # 2 of 21 pairs unusable: allowed
    assert len(ds) == 19 and "000005" not in ds.names and "lonely" not in ds.names
    assert [s.name for s in ds.skipped] == ["000005", "lonely"]
    assert ds.skipped[0].path == root / "view2" / "000005.png"
    assert "cannot decode" in ds.skipped[0].reason and "has no partner" in ds.skipped[1].reason
    assert [ds[i]["name"] for i in range(len(ds))] == ds.names
    with pytest.raises(DataError, match=r"2 of 21 pairs .*max_skipped=0.05 .*000005.png") as e:
        FolderPairDataset(root)  # the default allows 5 %
    assert "\n" not in str(e.value)
    with pytest.raises(DataError, match="1 of 20 pairs"):
        (root / "view1" / "lonely.png").unlink()
        FolderPairDataset(root, max_skipped=0)
    for name in ds.names:
        (root / "view2" / f"{name}.png").unlink()
    with pytest.raises(DataError, match="20 of 20 pairs"):  # nothing usable, whatever the limit
        FolderPairDataset(root, max_skipped=1.0)


def test_unboxed_views_are_padded_square_not_stretched(tmp_path):
    """Without a box a view's crop is handpose.crop.full_image_box cut by crop_image, the
    service's rule: a wide image keeps its aspect (black above and below), and a
    crop-sized image reaches the network pixel for pixel."""
    from handpose.crop import normalise_image

    root = _pair_folder(tmp_path, ["wide"], shape=(60, 120, 3))
    crop = np.random.default_rng(1).integers(0, 256, (128, 128, 3), dtype=np.uint8)
    cv2.imwrite(str(root / "view1" / "crop.png"), crop[..., ::-1])  # RGB stored as BGR
    cv2.imwrite(str(root / "view2" / "crop.png"), crop[..., ::-1])
    ds = FolderPairDataset(root)
    wide = ds[ds.names.index("wide")]["image1"]
    assert torch.all(wide[:, :28] == -0.5) and torch.all(wide[:, 100:] == -0.5)
    assert torch.allclose(wide[:, 34:94, 1:127], torch.tensor(100 / 255 - 0.5))
    same = ds[ds.names.index("crop")]["image2"]
    assert torch.equal(same, torch.from_numpy(normalise_image(crop)))
    v1 = _video(tmp_path / "a.avi", 2, 200)  # 64x48 frames
    frame = next(iter(VideoPairDataset(v1, v1)))["image1"]
    assert torch.all(frame[:, :12] == -0.5) and torch.all(frame[:, 116:] == -0.5)
    assert frame[:, 20:108, 1:127].min() > 0.2


def _video(path: Path, frames: int, value: int) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened()
    for _ in range(frames):
        w.write(np.full((48, 64, 3), value, np.uint8))
    w.release()
    return path


def test_video_pairs(tmp_path):
    v1 = _video(tmp_path / "a.avi", 4, 50)
    v2 = _video(tmp_path / "b.avi", 4, 150)
    ds = VideoPairDataset(v1, v2, boxes=([0, 0, 40, 40], [10, 5, 50, 45]))
    items = list(ds)
    assert len(items) == len(ds) == 4 and [it["frame"] for it in items] == [0, 1, 2, 3]
    assert set(items[0]) == PAIR_KEYS and items[0]["image1"].shape == (3, 128, 128)
    assert items[0]["image2"].mean() > items[0]["image1"].mean()
    short = _video(tmp_path / "c.avi", 2, 150)
    with pytest.raises(DataError, match="c.avi"):
        VideoPairDataset(v1, short)
    assert len(list(VideoPairDataset(v1, short, truncate=True))) == 2
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"nothing")
    with pytest.raises(DataError, match="bad.avi"):
        VideoPairDataset(v1, bad)
