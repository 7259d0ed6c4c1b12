"""Model bundles: the shipped one passes parity, a changed one is refused, export writes
complete folders only (handpose/bundle.py, adapter/export/)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from adapter.checkpoint import load_checkpoint
from adapter.detnet import FAITHFUL, DetNet
from adapter.export.crops import ParityCrops, data_parity_crops, default_parity_crops, generated_headset
from adapter.export.parity import cpu_session, parity_report, run_session, torch_reference
from adapter.export.sources import project_source, published_source
from adapter.export.write import write_bundle
from adapter.paths import BUNDLES_DIR, DEFAULT_CHECKPOINT
from handpose.bundle import (
    CHECK,
    MANIFEST,
    SCHEMA_VERSION,
    BundleError,
    Manifest,
    manifest_sha256,
    read_check,
    read_manifest,
    verify_bundle,
    write_check,
)
from handpose.geometry import axis_angle_to_matrix
from service.engine import Engine
from tests.support.jobs import shipped_bundle


@pytest.fixture
def bundle(tmp_path: Path) -> Path:
    dst = tmp_path / shipped_bundle().name
    shutil.copytree(shipped_bundle(), dst)
    return dst


def _rewrite_manifest(path: Path, **changes) -> None:
    data = json.loads((path / MANIFEST).read_text())
    data.update(changes)
    (path / MANIFEST).write_text(json.dumps(data))


def test_shipped_bundle_is_the_single_folder_and_verifies():
    folders = [p for p in BUNDLES_DIR.iterdir() if p.is_dir()]
    assert folders == [shipped_bundle()]
    m = verify_bundle(shipped_bundle())
    assert m.bundle_id == shipped_bundle().name and m.layout == "stb" and m.precision == "fp32"
    np.testing.assert_allclose(m.rotation, np.eye(3))
    assert m.schema_version == SCHEMA_VERSION and m.parity["fp32"]["ok"]
    from adapter.checkpoint import file_sha256
    assert m.provenance["source_sha256"] == file_sha256(DEFAULT_CHECKPOINT)
    assert m.files["checkpoint.pt"] == file_sha256(DEFAULT_CHECKPOINT)  # the checkpoint it came from


def test_shipped_bundle_parity_against_torch():
    """ORT on the shipped graph against torch on its own checkpoint: STB + a headset split made now."""
    model, _ = load_checkpoint(shipped_bundle() / "checkpoint.pt")
    m = read_manifest(shipped_bundle())
    crops = default_parity_crops(frames=2)
    got = run_session(cpu_session(shipped_bundle() / "model.onnx"), crops)
    rep = parity_report(torch_reference(model, m.rotation, crops), got)
    assert rep["ok"], rep
    assert rep["max_abs"] < 1e-3 and rep["unexplained_flips"] == 0
    assert rep["fused_pairs_compared"] >= len(crops) // 2


def test_parity_report_catches_a_difference_and_an_unexplained_flip():
    rng = np.random.default_rng(0)
    n = 3
    ref = {f"joints{k}": rng.normal(size=(n, 21, 3)) for k in "12"}
    ref |= {f"confidence{k}": rng.uniform(size=(n, 21)) for k in "12"}
    ref |= {f"peaks{k}": rng.integers(0, 32, size=(n, 21, 2)).astype(float) for k in "12"}
    ref |= {f"fused{k}": rng.normal(size=(n, 21, 3)) for k in "12"}
    ref |= {f"gap{k}": np.full((n, 21), 0.1) for k in "12"}
    got = {k: v.copy() for k, v in ref.items() if not k.startswith("gap")}
    assert parity_report(ref, got)["ok"]
    bad = {**got, "fused1": got["fused1"] + 2e-3}
    assert not parity_report(ref, bad)["ok"]
    flipped = {**got, "peaks1": got["peaks1"].copy()}
    flipped["peaks1"][0, 3, 0] += 4
    rep = parity_report(ref, flipped)
    assert not rep["ok"] and rep["unexplained_flips"] == 1
    tie = {**ref, "gap1": ref["gap1"].copy()}
    tie["gap1"][0, 3] = 0.0  # a near-tie: the flip is counted, not a failure
    rep = parity_report(tie, flipped)
    assert rep["ok"] and rep["view1"]["argmax_flips"] == 1 and rep["pairs_with_flips"] == 1


@pytest.mark.parametrize("damage", ["flipped_byte", "wrong_hash", "missing_file", "schema_version", "not_rotation"])
def test_a_changed_bundle_is_refused(bundle: Path, damage: str):
    if damage == "flipped_byte":
        data = bytearray((bundle / "model.onnx").read_bytes())
        data[len(data) // 2] ^= 0x01
        (bundle / "model.onnx").write_bytes(bytes(data))
        expect = "model.onnx"
    elif damage == "wrong_hash":
        files = json.loads((bundle / MANIFEST).read_text())["files"]
        files["checkpoint.pt"] = "0" * 64
        _rewrite_manifest(bundle, files=files)
        expect = "checkpoint.pt"
    elif damage == "missing_file":
        (bundle / "checkpoint.pt").unlink()
        expect = "checkpoint.pt: missing"
    elif damage == "schema_version":
        _rewrite_manifest(bundle, schema_version=SCHEMA_VERSION + 1)
        expect = "schema_version"
    else:
        _rewrite_manifest(bundle, rotation=[[1, 0, 0], [0, 1, 0], [0, 0, 2]])
        expect = "rotation"
    with pytest.raises(BundleError, match=expect) as err:
        Engine.load(bundle)
    assert err.value.path is not None and str(bundle) in str(err.value)
    assert "\n" not in str(err.value)


def test_a_graph_with_a_wrong_input_name_is_refused(bundle: Path):
    import onnx

    from adapter.checkpoint import file_sha256

    proto = onnx.load(str(bundle / "model.onnx"))
    old = proto.graph.input[0].name
    proto.graph.input[0].name = "image1"
    for node in proto.graph.node:
        node.input[:] = ["image1" if i == old else i for i in node.input]
    onnx.save(proto, str(bundle / "model.onnx"))
    files = json.loads((bundle / MANIFEST).read_text())["files"]
    files["model.onnx"] = file_sha256(bundle / "model.onnx")  # hashes agree: only the name is wrong
    _rewrite_manifest(bundle, files=files)
    verify_bundle(bundle)
    with pytest.raises(BundleError, match="graph inputs .*image1"):
        Engine.load(bundle)


def test_manifest_round_trip_check_file_and_manifest_hash(bundle: Path):
    m = read_manifest(bundle)
    again = Manifest.from_dict(json.loads(json.dumps(m.to_dict())))
    assert again.to_dict() == m.to_dict()
    before = manifest_sha256(bundle)
    assert read_check(bundle) is None
    write_check(bundle, {"agreement_deg": 3.5})
    assert read_check(bundle) == {"agreement_deg": 3.5}
    verify_bundle(bundle)  # check.json is outside the hashed set
    assert manifest_sha256(bundle) == before
    _rewrite_manifest(bundle, layout="edited")
    assert manifest_sha256(bundle) != before  # what a registry's recorded hash catches
    (bundle / CHECK).write_text("{not json")
    with pytest.raises(BundleError, match="check.json"):
        read_check(bundle)


def test_not_a_bundle_folder(tmp_path: Path):
    with pytest.raises(BundleError, match="manifest.json: missing"):
        verify_bundle(tmp_path)
    (tmp_path / MANIFEST).write_text("[1, 2")
    with pytest.raises(BundleError, match="not readable JSON"):
        read_manifest(tmp_path)


# --------------------------------------------------------------------------- export paths (real exports)

def _tiny_adapted(tmp_path: Path) -> Path:
    """A real, tiny S2DHand adaptation of the shipped model (4 pairs, 2 steps)."""
    from adapter.adapt import AdaptConfig, adapt

    data = generated_headset(tmp_path / "h", frames=4, split="adapt")
    cfg = AdaptConfig(checkpoint=str(DEFAULT_CHECKPOINT), data=str(data), split="adapt", out=str(tmp_path / "run"),
                      epochs=1, batch_size=2, n_init=4, rgr_iters=2, precision="fp32")
    summary = adapt(cfg)
    return Path(summary["checkpoint"])


@pytest.mark.slow
def test_export_of_an_adapted_checkpoint_carries_its_rotation_and_passes_parity(tmp_path: Path):
    ckpt = _tiny_adapted(tmp_path)
    src = project_source(ckpt, None, None)
    _, payload = load_checkpoint(ckpt)
    np.testing.assert_allclose(src.rotation, payload["rotation"].double().numpy())
    assert src.layout == "top_left-top_right" and src.provenance["kind"] == "adapted"
    crops = data_parity_crops(*src.parity_data)  # the adaptation's own pairs
    path = write_bundle(src, tmp_path / "bundles", parity_crops=crops)
    m = verify_bundle(path)
    assert m.parity["fp32"]["ok"] and "4 pairs" in m.parity["crops"]
    np.testing.assert_allclose(m.rotation, src.rotation)
    assert m.provenance["pairs_fingerprint"] == payload["pairs_fingerprint"] and m.provenance["steps"] == 2
    # the fused output uses the learned R (not identity): compare with numpy fusion
    eng = Engine.load(path)
    out = eng.run(crops.view1, crops.view2, crops.mirrored)
    ref = torch_reference(load_checkpoint(path / "checkpoint.pt")[0], m.rotation, crops)
    np.testing.assert_allclose(out["fused2"], ref["fused2"], atol=1e-3)
    assert [p.name for p in (tmp_path / "bundles").iterdir()] == [m.bundle_id]  # no temporary left


@pytest.mark.slow
def test_export_refuses_a_failing_parity_and_writes_nothing(tmp_path: Path, monkeypatch):
    import adapter.export.write as export

    real = export.torch_reference

    def off(*args, **kw):  # torch says something else than the graph: parity must fail
        ref = real(*args, **kw)
        return {**ref, "fused1": ref["fused1"] + 0.01}

    monkeypatch.setattr(export, "torch_reference", off)
    src = project_source(DEFAULT_CHECKPOINT, "stb", "identity")
    s = data_crops_small()
    with pytest.raises(BundleError, match="does not match torch"):
        write_bundle(src, tmp_path / "bundles", parity_crops=s)
    assert list((tmp_path / "bundles").iterdir()) == []


def data_crops_small() -> ParityCrops:
    rng = np.random.default_rng(0)
    v = (rng.uniform(size=(4, 3, 128, 128)) - 0.5).astype(np.float32)
    w = (rng.uniform(size=(4, 3, 128, 128)) - 0.5).astype(np.float32)
    return ParityCrops(v, w, np.array([0, 1, 0, 1], np.float32), "random crops")


@pytest.mark.slow
def test_export_of_a_published_checkpoint_with_estimated_rotation(tmp_path: Path):
    """A randomly initialised faithful DetNet saved as a published (plain, module.-prefixed) state dict."""
    torch.manual_seed(0)
    net = DetNet(FAITHFUL).eval()
    path = tmp_path / "ckp_detnet_random.pth"
    torch.save({"module." + k: v for k, v in net.state_dict().items()}, path)
    data = generated_headset(tmp_path / "h", frames=3, split="adapt")
    src = published_source(path, "h1", None, 0, (str(data), "adapt", ("top_left", "top_right")), 80.0)
    assert src.provenance["rotation_source"] == "estimate_rotation"
    r_file = tmp_path / "r.json"
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 30.0)
    r_file.write_text(json.dumps({"rotation": r.tolist()}))
    src = published_source(path, "h1", str(r_file), 0, None, 80.0)
    crops = data_parity_crops(data, "adapt", ("top_left", "top_right"), limit=2)
    out = write_bundle(src, tmp_path / "bundles", parity_crops=crops)
    m = verify_bundle(out)
    assert m.trunk == "faithful" and m.parity["fp32"]["ok"] and m.provenance["kind"] == "published"
    np.testing.assert_allclose(m.rotation, r, atol=1e-12)
    model, _ = load_checkpoint(out / "checkpoint.pt")  # re-adaptation can start from it
    assert model.cfg.trunk == "faithful"
    with pytest.raises(BundleError, match="exactly one"):
        published_source(path, "h1", None, 0, None, 80.0)


@pytest.mark.slow
def test_int8_export_is_calibrated_on_headset_crops_and_states_its_change(tmp_path: Path):
    from adapter.export.int8 import calibration_crops

    data = generated_headset(tmp_path / "h", frames=4, split="adapt")
    src = project_source(DEFAULT_CHECKPOINT, "stb", "identity")
    crops = data_parity_crops(data, "adapt", ("top_left", "top_right"), limit=4)
    path = write_bundle(src, tmp_path / "bundles", "int8", crops, calibration_crops(data, "adapt", 8))
    m = verify_bundle(path)
    assert m.precision == "int8" and m.bundle_id.startswith("stb-light-int8-")
    assert m.parity["fp32"]["ok"]  # the fp32 graph it was quantised from passed parity first
    change = m.parity["int8"]
    assert 0.0 < change["joint_change_mean_mm"] < 5.0 and change["fp32_convs"] == 4
    assert sorted(p.name for p in path.iterdir()) == ["checkpoint.pt", "manifest.json", "model.onnx"]
    import onnx
    ops = {n.op_type for n in onnx.load(str(path / "model.onnx")).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    out = Engine.load(path).run(crops.view1, crops.view2, crops.mirrored)
    assert np.isfinite(out["fused1"]).all()


@pytest.mark.parametrize("args,expect", [
    (["--checkpoint", "no/such.pt", "--layout", "stb", "--rotation", "identity"], "does not exist"),
    (["--checkpoint", str(DEFAULT_CHECKPOINT), "--layout", "stb"], "without a learned R"),
    (["--checkpoint", str(DEFAULT_CHECKPOINT), "--layout", "stb", "--rotation", "no/r.json"],
     "rotation file not found"),
])
def test_export_command_errors_are_one_line(tmp_path: Path, args, expect):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    res = subprocess.run([sys.executable, "-m", "adapter", "export", *args, "--out", str(tmp_path / "b")], cwd=root,
                         capture_output=True, text=True)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], res.stderr
    assert not (tmp_path / "b").exists()
