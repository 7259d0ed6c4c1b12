"""The HTTP API against a real uvicorn: answers, and every bad input's status and code."""

import base64
import json
import re

import numpy as np
import pytest

from handpose.crop import full_image_box, square_box
from tests.support.server import LIMITS, STB, assert_error, png, stb_crops, stb_request


@pytest.fixture(scope="module")
def client(service_server):
    with service_server.client() as c:
        yield c


def test_health_and_ready(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["bundle_id"] and ready["layout"] == "stb"


def test_stb_pair_answer(client):
    files, data = stb_request()
    r = client.post("/v1/pose", files=files, data=data)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["bundle_id"] == client.get("/readyz").json()["bundle_id"]
    assert body["hand"] == "left" and body["layout"] == "stb"
    for view in ("view1", "view2"):
        v = body[view]
        assert np.asarray(v["joints_mm"]).shape == (21, 3) and np.asarray(v["uv_px"]).shape == (21, 2)
        assert np.allclose(v["joints_mm"][0], 0.0, atol=1e-6)  # wrist-aligned
        c = np.asarray(v["confidence"])
        assert c.shape == (21,) and (c >= 0).all() and (c <= 1).all()
        assert v["box_source"] == "request"
    assert np.asarray(body["fused"]["view1_mm"]).shape == (21, 3)
    assert body["disagreement_deg"] >= 0
    t = body["timings"]
    assert t["batch_size"] >= 1 and t["total_ms"] >= t["inference_ms"] > 0


def test_no_box_is_the_whole_image(client):
    files, _ = stb_request()
    r = client.post("/v1/pose", files=files, data={"hand": "left"})
    assert r.status_code == 200, r.text
    v = r.json()["view1"]
    assert v["box_source"] == "full_image"
    assert np.allclose(v["box"], full_image_box(480, 640))


def test_json_equals_multipart(client):
    files, data = stb_request()
    multipart = client.post("/v1/pose", files=files, data=data).json()
    boxes = json.loads((STB / "boxes.json").read_text())
    body = {"view1": base64.b64encode(files["view1"][1]).decode(),
            "view2": base64.b64encode(files["view2"][1]).decode(),
            "box1": boxes["BB_left_0.png"], "box2": boxes["BB_right_0.png"], "hand": "left"}
    r = client.post("/v1/pose/json", json=body)
    assert r.status_code == 200, r.text
    for view in ("view1", "view2"):
        assert np.allclose(r.json()[view]["joints_mm"], multipart[view]["joints_mm"], atol=1e-4)


def test_batch_answers_each_pair(client):
    c1, c2 = stb_crops()
    pair = {"view1": base64.b64encode(c1).decode(), "view2": base64.b64encode(c2).decode(), "hand": "left"}
    r = client.post("/v1/pose/batch", json={"pairs": [pair] * 3})
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert len(results) == 3 and all(x["bundle_id"] == r.json()["bundle_id"] for x in results)
    assert np.allclose(results[0]["view1"]["joints_mm"], results[2]["view1"]["joints_mm"], atol=1e-4)
    assert [x["timings"]["batch_size"] for x in results] == [3, 3, 3]  # one engine call for the three


def test_stream_takes_boxes_from_the_last_answer(client):
    files, data = stb_request()
    first = client.post("/v1/pose", files=files, data={**data, "stream": "cam-A"}).json()
    second = client.post("/v1/pose", files=files, data={"hand": "left", "stream": "cam-A"})
    assert second.status_code == 200, second.text
    for view in ("view1", "view2"):
        v = second.json()[view]
        assert v["box_source"] == "stream"
        assert np.allclose(v["box"], square_box(np.asarray(first[view]["uv_px"]), 1.5), atol=1e-6)
    # Another stream id knows nothing of cam-A's boxes.
    other = client.post("/v1/pose", files=files, data={"hand": "left", "stream": "cam-B"}).json()
    assert other["view1"]["box_source"] == "full_image"


# ----- bad input: one test each, its status and code -----------------------------------

def test_undecodable_image(client):
    files, data = stb_request()
    files["view1"] = ("x.png", b"this is not an image", "image/png")
    assert_error(client.post("/v1/pose", files=files, data=data), 400, "image_undecodable", "view1")


def test_empty_image(client):
    files, data = stb_request()
    files["view2"] = ("x.png", b"", "image/png")
    assert_error(client.post("/v1/pose", files=files, data=data), 400, "image_empty", "view2")


def test_missing_view(client):
    files, data = stb_request()
    del files["view2"]
    assert_error(client.post("/v1/pose", files=files, data=data), 422, "field_missing", "view2")


def test_wrong_request_content_type(client):
    assert_error(client.post("/v1/pose", json={"view1": "a", "view2": "b"}), 415, "unsupported_media_type")
    files, _ = stb_request()
    assert_error(client.post("/v1/pose/json", files=files), 415, "unsupported_media_type")


def test_wrong_part_content_type(client):
    files, data = stb_request()
    files["view1"] = ("notes.txt", b"hello", "text/plain")
    assert_error(client.post("/v1/pose", files=files, data=data), 415, "unsupported_media_type", "view1")


def test_box_outside_image(client):
    files, data = stb_request()
    data["box1"] = "700,10,800,110"  # the image is 640 wide
    assert_error(client.post("/v1/pose", files=files, data=data), 422, "box_outside_image", "box1")


@pytest.mark.parametrize("box", ["1,2,3", "10,10,5,50", "a,b,c,d", "[1, 2, 3, Infinity]", "nan,0,10,10"])
def test_box_invalid(client, box):
    files, data = stb_request()
    data["box2"] = box
    assert_error(client.post("/v1/pose", files=files, data=data), 422, "box_invalid", "box2")


def test_image_over_pixel_limit(client):
    files, data = stb_request()
    big = np.zeros((1001, 1000, 3), np.uint8)  # 1 001 000 px > 1 000 000
    files["view1"] = ("big.png", png(big), "image/png")
    assert_error(client.post("/v1/pose", files=files, data={"hand": "left"}), 413, "image_too_large", "view1")


def test_image_over_byte_limit(client):
    files, data = stb_request()
    files["view2"] = ("big.png", np.random.default_rng(0).bytes(LIMITS["image_bytes"] + 10), "image/png")
    assert_error(client.post("/v1/pose", files=files, data=data), 413, "image_too_large", "view2")


def test_request_over_body_limit(client):
    files, data = stb_request()
    files["view1"] = ("big.png", b"\0" * (LIMITS["request_bytes"] + 1), "image/png")
    assert_error(client.post("/v1/pose", files=files, data=data), 413, "payload_too_large")


def test_chunked_request_over_body_limit(client):
    """No Content-Length: the limit is counted while the body streams in."""
    def body():
        for _ in range(LIMITS["request_bytes"] // (1 << 20) + 2):
            yield b"\0" * (1 << 20)

    r = client.post("/v1/pose/json", content=body(), headers={"content-type": "application/json"})
    assert_error(r, 413, "payload_too_large")


def test_bad_hand(client):
    files, data = stb_request()
    data["hand"] = "both"
    assert_error(client.post("/v1/pose", files=files, data=data), 422, "invalid_request", "hand")


def test_bad_hand_scale(client):
    files, data = stb_request()
    data["hand_scale_mm"] = "-3"
    assert_error(client.post("/v1/pose", files=files, data=data), 422, "invalid_request", "hand_scale_mm")


def test_bad_base64(client):
    r = client.post("/v1/pose/json", json={"view1": "%%% not base64 %%%", "view2": "AAAA"})
    assert_error(r, 400, "image_undecodable", "view1")


def test_batch_field_names_the_pair(client):
    c1, c2 = stb_crops()
    good = {"view1": base64.b64encode(c1).decode(), "view2": base64.b64encode(c2).decode()}
    bad = {**good, "view2": base64.b64encode(b"nope").decode()}
    r = client.post("/v1/pose/batch", json={"pairs": [good, bad]})
    assert_error(r, 400, "image_undecodable", "pairs.1.view2")


def test_full_queue_is_503_with_retry_after(client):
    c1, c2 = stb_crops()
    pair = {"view1": base64.b64encode(c1).decode(), "view2": base64.b64encode(c2).decode()}
    r = client.post("/v1/pose/batch", json={"pairs": [pair] * 25})  # the queue holds 24
    assert_error(r, 503, "overloaded")
    assert int(r.headers["retry-after"]) >= 1


def test_too_many_pairs(client):
    c1, c2 = stb_crops()
    pair = {"view1": base64.b64encode(c1).decode(), "view2": base64.b64encode(c2).decode()}
    assert_error(client.post("/v1/pose/batch", json={"pairs": [pair] * 33}), 413, "too_many_pairs", "pairs")


def test_unknown_route_and_method(client):
    assert_error(client.get("/v1/nothing"), 404, "not_found")
    assert_error(client.get("/v1/pose"), 405, "method_not_allowed")


def test_metrics(client):
    files, data = stb_request()
    assert client.post("/v1/pose", files=files, data=data).status_code == 200
    text = client.get("/metrics").text
    bundle = client.get("/readyz").json()["bundle_id"]
    assert 's2dhand_requests_total{method="POST",route="/v1/pose",status="200"}' in text
    assert re.search(r's2dhand_requests_total\{method="POST",route="/v1/pose",status="4\d\d"\}', text)
    assert "s2dhand_request_seconds_bucket" in text and "s2dhand_batch_size_count" in text
    assert "s2dhand_queue_depth" in text
    assert f's2dhand_active_bundle{{bundle_id="{bundle}"}} 1.0' in text


# ----- admin -----------------------------------------------------------------------------

def test_change_routes_need_the_token(client, service_server):
    bundle = client.get("/readyz").json()["bundle_id"]
    r = client.post(f"/v1/bundles/{bundle}/activate")
    assert_error(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert_error(client.post("/v1/bundles/rollback", headers={"Authorization": "Bearer wrong"}), 403, "forbidden")
    assert_error(client.delete(f"/v1/bundles/{bundle}", headers={"Authorization": "Basic abc"}), 401, "unauthorized")


def test_reads_are_open(client):
    listing = client.get("/v1/bundles").json()
    assert listing["active"] == client.get("/readyz").json()["bundle_id"]
    one = client.get(f"/v1/bundles/{listing['active']}").json()
    assert one["active"] and one["layout"] == "stb" and len(one["manifest_sha256"]) == 64
    assert_error(client.get("/v1/bundles/no-such-bundle"), 404, "bundle_not_found")
