"""Accuracy through HTTP equals the engine's on the same crops (a generated headset test
split, as PNG files), and the STB pair's answer equals the offline demo's per-view joints."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from handpose.bundle import MANIFEST
from handpose.crop import crop_image
from handpose.metrics import mono_m
from service.engine import Engine, PairInput, decode_image
from tests.support.server import ROOT, STB, stb_request


def active_bundle_dir(server) -> Path:
    with server.client() as c:
        bundle = c.get("/readyz").json()["bundle_id"]
    return server.data_dir / "bundles" / bundle


@pytest.fixture(scope="module")
def headset_split(tmp_path_factory) -> Path:
    """A tiny generated headset set, every frame in its test split."""
    out = tmp_path_factory.mktemp("headset") / "h1"
    subprocess.run([sys.executable, "-m", "adapter.data", "synth", "--domain", "headset", "--rig",
                    str(ROOT / "rigs" / "headset1.json"), "--frames", "6", "--test-frac", "1.0", "--train-frac", "0",
                    "--workers", "1", "--quiet", "--out", str(out)], cwd=ROOT, check=True,
                   env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    return out


def test_http_equals_engine_on_headset_crops(service_server, headset_split):
    with np.load(headset_split / "test" / "annotations.npz") as z:
        ann = {k: z[k] for k in ("image", "camera", "frame", "joints_cam")}
    cams = sorted(set(ann["camera"].tolist()))[:2]
    rows = {c: {int(f): i for i, (f, cc) in enumerate(zip(ann["frame"], ann["camera"])) if cc == c} for c in cams}
    frames = sorted(rows[cams[0]])
    engine = Engine.load(active_bundle_dir(service_server))
    http, direct, truth = [], [], []
    with service_server.client() as c:
        for f in frames:
            r1, r2 = rows[cams[0]][f], rows[cams[1]][f]
            data1 = (headset_split / str(ann["image"][r1])).read_bytes()
            data2 = (headset_split / str(ann["image"][r2])).read_bytes()
            r = c.post("/v1/pose", files={"view1": ("1.png", data1, "image/png"),
                                          "view2": ("2.png", data2, "image/png")})
            assert r.status_code == 200, r.text
            http.append([r.json()["view1"]["joints_mm"], r.json()["view2"]["joints_mm"]])
            out = engine.predict([PairInput(decode_image(data1), decode_image(data2))])[0]
            direct.append([out.view1.joints_mm, out.view2.joints_mm])
            truth.append([ann["joints_cam"][r1] - ann["joints_cam"][r1][0],
                          ann["joints_cam"][r2] - ann["joints_cam"][r2][0]])
    http, direct, truth = (np.asarray(x, dtype=np.float64) for x in (http, direct, truth))
    assert np.allclose(http, direct, atol=1e-3)
    m_http = mono_m(http[:, 0], http[:, 1], truth[:, 0], truth[:, 1])
    m_engine = mono_m(direct[:, 0], direct[:, 1], truth[:, 0], truth[:, 1])
    assert abs(float(m_http) - float(m_engine)) < 1e-3


def test_stb_pair_equals_the_offline_demo(service_server):
    """The demo's per-view joints (adapter.predict.predict_crops on the torch checkpoint the
    bundle was exported from, STB boxes from the labels) against the service's answer."""
    torch = pytest.importorskip("torch")
    from adapter.checkpoint import load_checkpoint
    from adapter.demo import stb_frame0
    from adapter.predict import predict_crops

    bundle_dir = active_bundle_dir(service_server)
    manifest = json.loads((bundle_dir / MANIFEST).read_text())
    checkpoint = bundle_dir / (manifest.get("checkpoint") or "checkpoint.pt")
    model, payload = load_checkpoint(checkpoint)
    boxes, _ = stb_frame0(STB)
    images = [cv2.cvtColor(cv2.imread(str(STB / n), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
              for n in ("BB_left_0.png", "BB_right_0.png")]
    crops = np.stack([crop_image(im, box)[0] for im, box in zip(images, boxes)])
    with torch.no_grad():
        demo = predict_crops(model, crops, left=True, bone_mm=float(manifest["reference_bone_mm"]))
    files, data = stb_request()
    with service_server.client() as c:
        body = c.post("/v1/pose", files=files, data=data).json()
    for v, view in enumerate(("view1", "view2")):
        assert np.allclose(body[view]["joints_mm"], demo.joints[v], atol=0.05), view
        assert np.allclose(body[view]["confidence"], demo.confidence[v], atol=1e-3), view
