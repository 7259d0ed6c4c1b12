"""No answer without a hand (issue 27, item 4): tiny images and boxes are refused with their
codes in every pose route; each view says whether its crop shows a hand (`hand_found`,
`quality`, handpose/presence.py) by the rule its bundle's manifest carries (schema 2), and a
schema-1 bundle without one still loads with the documented fallback. The rates the rule
reaches are measured by the export and bench/bench_presence.py, not asserted here."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from handpose.bundle import MANIFEST, SCHEMA_VERSION, BundleError, read_manifest, verify_bundle
from handpose.crop import crop_image
from handpose.presence import (
    FALLBACK,
    FEATURES,
    HandPresence,
    fit_presence,
    pick_threshold,
    presence_features,
    presence_rates,
)
from handpose.skeleton import PARENTS
from service.engine import MIN_BOX_SIDE, MIN_IMAGE_SIDE, Engine, ImageError, PairInput
from tests.support.jobs import shipped_bundle
from tests.support.server import STB, stb_request

BOXES = json.loads((STB / "boxes.json").read_text())


def png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def stb_images() -> list[np.ndarray]:
    return [cv2.cvtColor(cv2.imread(str(STB / n), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            for n in ("BB_left_0.png", "BB_right_0.png")]


def generator_background(seed: int = 5) -> np.ndarray:
    """One of the synthetic generator's backgrounds through its sensor model (no hand), RGB uint8."""
    from adapter.data.backgrounds import background
    from adapter.data.sensor import apply_sensor, sample_sensor

    rng = np.random.default_rng(seed)
    img = apply_sensor(background(rng, 128, "source", gray=False), sample_sensor(rng, "source"), 1.0, rng, gray=False)
    return np.ascontiguousarray(img)


# --------------------------------------------------------------------------- the statistic (numpy)

def test_features_read_confidence_and_bone_length_in_bone_units():
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(4, 21, 3))
    conf = rng.uniform(0.1, 0.9, size=(4, 21))
    f = presence_features(conf, joints)
    assert f.shape == (4, 2) and len(FEATURES) == 2
    bones = np.linalg.norm(joints[:, 1:] - joints[:, PARENTS[1:]], axis=-1)
    np.testing.assert_allclose(f[:, 0], np.log(conf.mean(-1)))
    np.testing.assert_allclose(f[:, 1], np.log(bones.mean(-1)))
    # Lengths only: mirroring (x negated) and moving the root change nothing.
    np.testing.assert_allclose(presence_features(conf, joints * [-1, 1, 1] + 3.0), f)
    # A flat heatmap (all zeros) and collapsed joints stay finite.
    assert np.isfinite(presence_features(np.zeros((1, 21)), np.zeros((1, 21, 3)))).all()


def test_fit_and_threshold_separate_two_groups_in_the_middle_of_the_gap():
    rng = np.random.default_rng(1)
    hand = np.c_[rng.normal(-2.0, 0.1, 50), rng.normal(-1.0, 0.05, 50)]
    bg = np.c_[rng.normal(-4.0, 0.3, 80), rng.normal(-1.4, 0.05, 80)]
    w, b = fit_presence(hand, bg)
    qh, qb = hand @ np.array(w) + b, bg @ np.array(w) + b
    t = pick_threshold(qh, qb)
    assert qb.max() < t < qh.min()
    assert abs(t - (qb.max() + qh.min()) / 2) < 1e-9  # the gap's middle, not its edge
    r = presence_rates(qh, qb, t)
    assert r == {"hand": 50, "background": 80, "hand_found": 1.0, "background_rejected": 1.0}
    assert HandPresence(w, b, t).found(np.array([t - 1e-9, t])).tolist() == [False, True]


def test_threshold_on_overlapping_groups_balances_the_two_rates():
    hand = np.arange(50, 150, dtype=float)     # 50 .. 149
    bg = np.arange(0, 100, dtype=float)        # 0 .. 99: half of each overlaps the other
    t = pick_threshold(hand, bg)
    r = presence_rates(hand, bg, t)
    assert r["hand_found"] == r["background_rejected"] == 0.75 and 74 < t <= 75


def test_a_rule_round_trips_through_the_manifest_and_a_bad_one_is_refused():
    rule = HandPresence((2.0, 8.0), 15.0, 0.1, figures={"held_out": {"hand": 3}})
    back = HandPresence.from_manifest(rule.to_manifest())
    assert back == HandPresence((2.0, 8.0), 15.0, 0.1, "manifest", {"held_out": {"hand": 3}})
    for bad in ({**rule.to_manifest(), "weights": [1.0]}, {**rule.to_manifest(), "threshold": float("nan")},
                {**rule.to_manifest(), "features": ["mean_confidence"]}, {**rule.to_manifest(), "bias": "1"}):
        with pytest.raises(ValueError):
            HandPresence.from_manifest(bad)


# --------------------------------------------------------------------------- bundles: schema 2 and schema 1

def test_the_shipped_manifest_carries_its_own_rule():
    m = verify_bundle(shipped_bundle())
    assert m.schema_version == SCHEMA_VERSION == 2 and m.hand_presence is not None
    rule = m.presence()
    assert rule.source == "manifest" and np.isfinite(rule.threshold)
    # What export measured is recorded beside the rule: both folds, per source.
    for fold in ("calibration", "held_out"):
        assert {"hand", "background", "hand_found", "background_rejected", "stb"} <= set(m.hand_presence[fold])


def _copy_shipped(tmp_path: Path, **changes) -> Path:
    dst = tmp_path / shipped_bundle().name
    shutil.copytree(shipped_bundle(), dst)
    data = json.loads((dst / MANIFEST).read_text())
    data.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del data[key]
    (dst / MANIFEST).write_text(json.dumps(data))
    return dst


def test_a_schema_1_bundle_without_the_rule_loads_with_the_fallback(tmp_path: Path):
    old = _copy_shipped(tmp_path, schema_version=1, hand_presence=None)
    m = verify_bundle(old)
    assert m.schema_version == 1 and m.hand_presence is None and m.presence() is FALLBACK
    assert "hand_presence" not in m.to_dict()  # written back as it was read
    engine = Engine.load(old)
    assert engine.presence.source == "fallback"
    left, right = stb_images()
    [out] = engine.predict([PairInput(left, right, np.array(BOXES["BB_left_0.png"]),
                                      np.array(BOXES["BB_right_0.png"]), left=True)])
    assert out.view1.hand_found and out.view2.hand_found and np.isfinite(out.view1.quality)


def test_a_schema_2_manifest_without_the_rule_or_with_a_bad_one_is_refused(tmp_path: Path):
    with pytest.raises(BundleError, match="hand_presence"):
        read_manifest(_copy_shipped(tmp_path / "a", hand_presence=None))
    bad = dict(read_manifest(shipped_bundle()).hand_presence, weights=[1.0, "x"])
    with pytest.raises(BundleError, match="hand_presence.weights"):
        read_manifest(_copy_shipped(tmp_path / "b", hand_presence=bad))


def test_the_rule_is_measured_on_a_clone_without_shared_data(tmp_path: Path, monkeypatch):
    """Export's measurement with no ../shared: the STB pair, synthetic renders and the
    generator's backgrounds, blank crops; both folds have hand and background crops."""
    import onnxruntime as ort

    from adapter.presence import default_presence_crops, measure_presence

    monkeypatch.setenv("S2DHAND_SHARED", str(tmp_path / "no-shared"))
    crops = default_presence_crops(synthetic_frames=2)
    assert set(crops.source) == {"stb", "synthetic", "blank"}
    session = ort.InferenceSession(str(shipped_bundle() / "model.onnx"), providers=["CPUExecutionProvider"])
    rule = measure_presence(session, crops)
    assert rule.source == "manifest" and np.isfinite([*rule.weights, rule.bias, rule.threshold]).all()
    assert rule.figures["sources"] == ["blank", "stb", "synthetic"]
    for fold in ("calibration", "held_out"):
        assert rule.figures[fold]["hand"] > 0 and rule.figures[fold]["background"] > 0
    assert HandPresence.from_manifest(rule.to_manifest()).threshold == rule.threshold


@pytest.mark.slow
def test_a_retrained_model_brings_its_own_rule(synthetic_bundles: Path):
    """The synthetic-only model exported by the command (tests/support/jobs.py) carries a
    rule of its own, measured on its own outputs, and the engine uses it."""
    other = synthetic_bundles / (synthetic_bundles / "DEFAULT").read_text().strip()
    mine, shipped = verify_bundle(other).presence(), verify_bundle(shipped_bundle()).presence()
    assert mine.source == shipped.source == "manifest"
    assert mine.weights != shipped.weights and mine.threshold != shipped.threshold
    assert Engine.load(other).presence == mine


# --------------------------------------------------------------------------- the engine (ONNX Runtime)

@pytest.fixture(scope="module")
def engine() -> Engine:
    return Engine.load(shipped_bundle())


def test_real_hand_crops_are_found_and_background_crops_are_not(engine: Engine):
    left, right = stb_images()
    boxes = [np.array(BOXES["BB_left_0.png"]), np.array(BOXES["BB_right_0.png"])]
    hand_crops = [crop_image(im, b)[0] for im, b in zip((left, right), boxes)]
    blank = np.full((128, 128, 3), 128, np.uint8)
    black = np.zeros((64, 96, 3), np.uint8)
    outs = engine.predict([PairInput(hand_crops[0], hand_crops[1], left=True),            # STB's real hand crops
                           PairInput(blank, generator_background(), left=False),          # blank, generator background
                           PairInput(black, hand_crops[1], left=True)])                   # one view without a hand
    assert outs[0].view1.hand_found and outs[0].view2.hand_found and outs[0].hand_found
    assert not outs[1].view1.hand_found and not outs[1].view2.hand_found and not outs[1].hand_found
    assert not outs[2].view1.hand_found and outs[2].view2.hand_found and not outs[2].hand_found
    for out in outs:
        for v in (out.view1, out.view2):
            assert v.hand_found == (v.quality >= engine.presence.threshold)
    # The fused joints and the disagreement are still computed for a pair without a hand.
    assert outs[2].fused1.shape == (21, 3) and np.isfinite(outs[2].disagreement_deg)
    # The same crop, the same quality, whatever the hand scale (quality reads bone units).
    [scaled] = engine.predict([PairInput(hand_crops[0], hand_crops[1], left=True, hand_scale_mm=60.0)])
    assert scaled.view1.quality == pytest.approx(outs[0].view1.quality, abs=1e-9)


def test_the_engine_refuses_tiny_images_and_boxes(engine: Engine):
    left, right = stb_images()
    with pytest.raises(ImageError) as e:
        engine.predict([PairInput(np.zeros((MIN_IMAGE_SIDE - 1, 200, 3), np.uint8), right)])
    assert e.value.code == "image_too_small" and e.value.field == "view1"
    with pytest.raises(ImageError) as e:
        engine.predict([PairInput(left, right, None, np.array([100.0, 100.0, 100 + MIN_BOX_SIDE - 0.5, 110.0]))])
    assert e.value.code == "box_too_small" and e.value.field == "box2"
    # At the limits: accepted.
    engine.predict([PairInput(np.zeros((MIN_IMAGE_SIDE, MIN_IMAGE_SIDE, 3), np.uint8), right,
                              None, np.array([100.0, 100.0, 100.0 + MIN_BOX_SIDE, 101.0]))])


# --------------------------------------------------------------------------- the HTTP API (a real server)

@pytest.fixture(scope="module")
def client(service_server):
    with service_server.client() as c:
        yield c


def _error(r, status: int, code: str, field: str) -> None:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}, body
    assert body["error"]["code"] == code and body["error"]["field"] == field and body["error"]["message"], body


ONE_PIXEL = png(np.full((1, 1, 3), 200, np.uint8))


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _json_pair() -> dict:
    files, data = stb_request()
    return {"view1": _b64(files["view1"][1]), "view2": _b64(files["view2"][1]), "hand": "left",
            "box1": [float(v) for v in data["box1"].split(",")], "box2": [float(v) for v in data["box2"].split(",")]}


def test_a_1x1_image_is_refused_in_every_route(client):
    files, data = stb_request()
    files["view1"] = ("one.png", ONE_PIXEL, "image/png")
    _error(client.post("/v1/pose", files=files, data={**data, "box1": ""}), 422, "image_too_small", "view1")
    pair = {**_json_pair(), "view2": _b64(ONE_PIXEL), "box2": None}
    _error(client.post("/v1/pose/json", json=pair), 422, "image_too_small", "view2")
    _error(client.post("/v1/pose/batch", json={"pairs": [_json_pair(), pair]}), 422, "image_too_small",
           "pairs.1.view2")


def test_a_box_under_16_px_is_refused_in_every_route(client):
    files, data = stb_request()
    tiny = [400.0, 200.0, 410.0, 212.0]
    _error(client.post("/v1/pose", files=files, data={**data, "box2": ",".join(map(str, tiny))}), 422,
           "box_too_small", "box2")
    _error(client.post("/v1/pose/json", json={**_json_pair(), "box1": tiny}), 422, "box_too_small", "box1")
    _error(client.post("/v1/pose/batch", json={"pairs": [{**_json_pair(), "box1": tiny}]}), 422, "box_too_small",
           "pairs.0.box1")


def test_the_answer_says_which_view_shows_a_hand(client):
    files, data = stb_request()
    r = client.post("/v1/pose", files=files, data=data)
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["hand_found"] and a["view1"]["hand_found"] and a["view2"]["hand_found"]
    assert isinstance(a["view1"]["quality"], float)
    files["view2"] = ("blank.png", png(np.full((120, 160, 3), 90, np.uint8)), "image/png")
    r = client.post("/v1/pose", files=files, data={**data, "box2": ""})
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["view1"]["hand_found"] and not b["view2"]["hand_found"] and not b["hand_found"]
    assert b["view2"]["quality"] < b["view1"]["quality"]
    assert len(b["fused"]["view1_mm"]) == 21  # still computed, flagged by hand_found


def test_a_stream_that_loses_the_hand_forgets_its_boxes(client):
    files, data = stb_request()
    assert client.post("/v1/pose", files=files, data={**data, "stream": "lost"}).json()["hand_found"]
    blank = ("blank.png", png(np.full((480, 640, 3), 30, np.uint8)), "image/png")
    gone = client.post("/v1/pose", files={"view1": blank, "view2": blank}, data={"hand": "left", "stream": "lost"})
    assert gone.status_code == 200 and gone.json()["view1"]["box_source"] == "stream"
    assert not gone.json()["hand_found"]
    after = client.post("/v1/pose", files=files, data={"hand": "left", "stream": "lost"}).json()
    assert after["view1"]["box_source"] == "full_image" and after["view2"]["box_source"] == "full_image"
