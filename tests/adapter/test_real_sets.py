"""The independent real evaluation sets (assets/real_eval): each loader on its carried frames,
shapes, joint order, crops around the labelled hand; the RealSet fields they add."""

from __future__ import annotations

import numpy as np
import pytest

from adapter.real_eval import registry
from adapter.real_eval.hands import REAL_EVAL_DIR, Hand, build_set
from adapter.real_eval.registry import hand_box
from adapter.real_eval.sets import RealSet
from handpose.crop import apply_affine
from handpose.skeleton import BONES

# The roles fixed on 2026-12-20, before any model was trained against these sets (docs/data.md).
ROLES = {"interhand26m": "report", "freihand": "selection", "onehand10k": "selection",
         "panoptic_hand": "report", "coco_wholebody_hand": "report"}
SETS = tuple(ROLES)
FILES = {"interhand26m": "test_interhand2.6m_data.json", "freihand": "test_freihand.json",
         "onehand10k": "test_onehand10k.json", "panoptic_hand": "test_panoptic.json",
         "coco_wholebody_hand": "test_coco_wholebody.json"}


def _load(name: str) -> RealSet:
    if not (REAL_EVAL_DIR / name / FILES[name]).is_file():
        pytest.skip(f"assets/real_eval/{name} is not carried in this checkout")
    return registry.load(name)


@pytest.fixture(scope="module", params=SETS)
def real_set(request) -> RealSet:
    return _load(request.param)


def test_registered_with_their_roles_and_trained_nothing():
    for name, role in ROLES.items():
        entry = registry.SETS[name]
        assert entry.role == role and entry.trained is None and entry.train_frames is None and entry.about
    assert {"selection", "report"} == set(ROLES.values())
    with pytest.raises(KeyError, match="unknown real set"):
        registry.load("nothing")


def test_shapes(real_set):
    s = real_set
    assert len(s.views) == len(s.frames) == len(s.crops) == len(s.reference) == s.K.shape[0]
    assert s.K.shape[1:] == (3, 3) and s.pair_rotations == {} and s.people > 0
    for c, fr in s.frames.items():
        im, aff = s.crops[c]
        n = len(fr)
        assert n > 0 and np.all(np.diff(fr) > 0)
        assert im.shape == (n, 128, 128, 3) and im.dtype == np.uint8
        assert aff.shape == (n, 2, 3)
        assert s.reference[c].shape == (n, 21, 3)
        assert s.uv[c].shape == (n, 21, 2) and s.left_at(c).shape == (n,)
        assert im.reshape(n, -1).std(1).min() > 5  # an image, not padding


def test_crops_contain_the_labelled_hand(real_set):
    """The labels' 2D through each crop's affine lies inside the crop, with the margin's room."""
    s = real_set
    for c in s.frames:
        uv = apply_affine(s.crops[c][1], s.uv_at(c))
        ok = np.isfinite(uv).all(-1)
        assert ok.sum(1).min() >= 11
        assert uv[ok].min() >= -0.5 and uv[ok].max() <= 127.5
        extent = np.nanmax(uv, 1) - np.nanmin(uv, 1)  # (n, 2): the larger side is 128 / 1.375 px
        assert np.allclose(extent.max(1), 128 / 1.375, rtol=1e-6)


def test_3d_sets_joint_order_and_scale():
    s = _load("interhand26m")
    assert s.has_3d and np.isfinite(s.K).all()
    for c in s.frames:
        ref = s.reference[c]
        assert np.isfinite(ref).all() and (ref[..., 2] > 200).all()  # in front of the camera, mm
        bone = np.linalg.norm(ref[:, 9] - ref[:, 0], axis=-1)  # wrist -> middle MCP
        assert ((bone > 60) & (bone < 110)).all()
        lengths = np.stack([np.linalg.norm(ref[:, b] - ref[:, a], axis=-1) for a, b in BONES], -1)
        assert ((lengths > 8) & (lengths < 110)).all()
        # fingertips farther from the wrist than their MCPs in an InterHand pose, thumb included
        tips, mcps = ref[:, [8, 12, 16, 20]], ref[:, [5, 9, 13, 17]]
        assert (np.linalg.norm(mcps - ref[:, :1], axis=-1) > 40).all()
        assert np.linalg.norm(tips - mcps, axis=-1).mean() > 30
        # the 2D is the 3D projected with the view's K
        proj = ref @ s.K[c].T
        assert np.allclose(s.uv_at(c), proj[..., :2] / proj[..., 2:])


def test_interhand_counts_and_sides():
    """6 hands, 3 left; each side's chirality agrees with its flag: the thumb's second joint lies
    on the side of the palm plane (index MCP, little MCP, wrist) that the project's right hands
    (the STB articulations, 97 % of them) put it on, by more than 15 mm."""
    s = _load("interhand26m")
    assert len(s.views) == 4 and sum(len(f) for f in s.frames.values()) == 6
    assert sum(int(s.left_at(c).sum()) for c in s.frames) == 3
    for c in s.frames:
        j = s.reference[c]
        w = j[:, 0]
        n = np.cross(j[:, 5] - w, j[:, 17] - w)
        side = np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=-1, keepdims=True), j[:, 2] - w)
        assert np.all(np.where(s.left_at(c), -side, side) > 15)


def test_2d_sets_have_no_3d(real_set):
    s = real_set
    if s.has_3d:
        pytest.skip("a 3D set")
    assert all(np.isnan(r).all() for r in s.reference.values())
    # 2D joint order: the wrist is the labelled point farthest from the fingertips' centre on
    # average (a reordered set would put a fingertip there)
    d_wrist, d_tip = [], []
    for c in s.frames:
        uv = s.uv[c]
        centre = np.nanmean(uv[:, [8, 12, 16]], axis=1, keepdims=True)
        d = np.linalg.norm(uv - centre, axis=-1)
        d_wrist.append(d[:, 0])
        d_tip.append(d[:, 12])
    assert np.nanmean(np.concatenate(d_wrist)) > 2 * np.nanmean(np.concatenate(d_tip))


def test_panoptic_and_coco_sides():
    s = _load("panoptic_hand")
    assert [bool(s.left_at(c)[0]) for c in s.frames] == [v.endswith("_l") for v in s.views]
    s = _load("coco_wholebody_hand")
    assert sum(len(f) for f in s.frames.values()) == 10
    assert 0 < sum(int(s.left_at(c).sum()) for c in s.frames) < 10


def test_build_set_and_defaults(tmp_path):
    """build_set on a synthetic image: the box rule, one view per image, NaN K where unknown;
    a RealSet built without the new fields keeps the capture's behaviour (all right hands,
    2D from projecting the reference)."""
    import cv2

    img = np.full((200, 300, 3), 90, np.uint8)
    cv2.circle(img, (150, 100), 30, (200, 150, 120), -1)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), img)
    uv = np.stack([np.linspace(130, 170, 21), np.linspace(80, 120, 21)], -1)
    uv[3] = np.nan
    s = build_set("t", [Hand(path, "a", uv, None, None, True), Hand(path, "a", uv + 5, None, None, False)], 1)
    assert s.views == ("a",) and list(s.frames[0]) == [0, 1] and not s.has_3d
    assert np.isnan(s.K).all() and list(s.left_at(0)) == [True, False]
    box = hand_box(uv)
    assert np.isclose(box[2] - box[0], 40 * 1.375) and np.isclose(box[3] - box[1], 40 * 1.375)
    K = np.array([[500.0, 0, 150], [0, 500, 100], [0, 0, 1]])
    ref = {0: np.tile(np.array([0.0, 0.0, 500.0]), (1, 21, 1)) + np.arange(21)[None, :, None]}
    plain = RealSet("p", ("a",), {0: np.array([3])}, {0: (s.crops[0][0][:1], s.crops[0][1][:1])}, ref,
                    K[None], {})
    assert plain.left is None and plain.uv is None and plain.has_3d
    assert not plain.left_at(0).any()
    proj = ref[0] @ K.T
    assert np.allclose(plain.uv_at(0), proj[..., :2] / proj[..., 2:])
