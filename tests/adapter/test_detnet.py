import json
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from adapter.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint, set_readout
from adapter.detnet import (
    FAITHFUL,
    LIGHT,
    DetNet,
    DetNetConfig,
    build_detnet,
    count_macs,
    load_reference_checkpoint,
    load_reference_state_dict,
    read_joints,
    read_local,
    read_weighted,
)

# The published S2DHand checkpoints' layout (name -> shape of each of their 288 state-dict
# entries), a copy of ../shared/data/reference_checkpoint/detnet_state_dict_shapes.json (whose
# README describes the files) carried here so that these contract tests run in every clone.
SHAPES = Path(__file__).resolve().parents[1] / "fixtures" / "detnet_state_dict_shapes.json"


def _reference_state(generator: torch.Generator) -> "OrderedDict[str, torch.Tensor]":
    shapes = json.loads(SHAPES.read_text())
    state = OrderedDict()
    for key, shape in shapes.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7, dtype=torch.long)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[key] = torch.randn(shape, generator=generator) * 0.05
    return state


@pytest.mark.parametrize("trunk", ["light", "faithful"])
def test_output_shapes(trunk):
    torch.manual_seed(0)
    model = build_detnet(trunk).eval()
    with torch.no_grad():
        out = model(torch.zeros(2, 3, 128, 128))
    assert out.heatmaps.shape == (2, 21, 32, 32)
    assert out.delta.shape == (2, 21, 3, 32, 32)
    assert out.location.shape == (2, 21, 3, 32, 32)
    assert out.joints.shape == (2, 21, 3)
    assert out.confidence.shape == (2, 21)
    assert out.peaks.shape == (2, 21, 2)
    assert float(out.heatmaps.min()) >= 0.0 and float(out.heatmaps.max()) <= 1.0


def test_sizes_match_the_reference_measurements():
    faithful = DetNet(FAITHFUL)
    n = sum(p.numel() for p in faithful.parameters())
    assert n == pytest.approx(12.97e6, rel=0.002)
    assert count_macs(faithful) == pytest.approx(13.77e9, rel=0.002)
    light_macs = count_macs(DetNet(LIGHT))
    assert 1.2e9 < light_macs < 1.8e9


def test_read_joints_takes_location_at_heatmap_argmax():
    h = torch.zeros(1, 21, 32, 32)
    loc = torch.zeros(1, 21, 3, 32, 32)
    for j in range(21):
        row, col = (3 * j) % 32, (5 * j + 1) % 32
        h[0, j, row, col] = 0.9
        loc[0, j, :, row, col] = torch.tensor([j, -j, 2.0 * j])
    joints, conf, peaks = read_joints(h, loc)
    np.testing.assert_allclose(joints[0, :, 0].numpy(), np.arange(21))
    np.testing.assert_allclose(joints[0, :, 2].numpy(), 2 * np.arange(21))
    np.testing.assert_allclose(conf.numpy(), 0.9, rtol=1e-6)
    assert peaks[0, 4].tolist() == [(5 * 4 + 1) % 32, 12]


def test_read_local_keeps_a_second_blob_out_and_spans_argmax_to_weighted():
    location = torch.randn(1, 21, 3, 32, 32)
    h = torch.zeros(1, 21, 32, 32)
    h[:, :, 10, 10], h[:, :, 10, 11] = 0.9, 0.3  # the peak and a neighbour
    h[:, :, 30, 2] = 0.5  # a second blob far away
    near = (0.9 * location[..., 10, 10] + 0.3 * location[..., 10, 11]) / 1.2
    np.testing.assert_allclose(read_local(h, location, 1).numpy(), near.numpy(), atol=1e-6)
    np.testing.assert_allclose(read_local(h, location, 0).numpy(), read_joints(h, location)[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(read_local(h, location, 31).numpy(), read_weighted(h, location).numpy(), atol=1e-6)


def test_readout_setting_picks_how_joints_are_read_and_keeps_confidence_and_peaks():
    torch.manual_seed(0)
    weighted = build_detnet("light").eval()
    assert weighted.cfg.readout == "weighted"  # the default for a new model
    argmax = DetNet(DetNetConfig.from_dict({**weighted.cfg.to_dict(), "readout": "argmax"}))
    argmax.load_state_dict(weighted.state_dict())
    argmax.eval()
    with torch.no_grad():
        x = torch.rand(2, 3, 128, 128) - 0.5
        a, w = argmax(x), weighted(x)
    torch.testing.assert_close(a.joints, read_joints(a.heatmaps, a.location)[0])
    torch.testing.assert_close(w.joints, read_weighted(w.heatmaps, w.location))
    assert not torch.allclose(a.joints, w.joints)
    torch.testing.assert_close(a.confidence, w.confidence)
    torch.testing.assert_close(a.peaks, w.peaks)
    with pytest.raises(ValueError, match="read-out"):
        DetNetConfig(readout="soft")


def test_a_checkpoint_from_before_the_readout_setting_keeps_argmax_and_set_readout_rewrites_it(tmp_path):
    torch.manual_seed(0)
    model = build_detnet("light")
    path = save_checkpoint(tmp_path / "old.pt", model, reference_bone_mm=81.0, history=[{"loss": 1.0}])
    payload = read_checkpoint(path)
    del payload["config"]["readout"]  # as every checkpoint written before the setting existed
    torch.save(payload, path)
    assert load_checkpoint(path)[0].cfg.readout == "argmax"
    out = set_readout(path, "weighted", tmp_path / "new.pt")
    new_model, new_payload = load_checkpoint(out)
    assert new_model.cfg.readout == "weighted"
    assert new_payload["reference_bone_mm"] == 81.0 and new_payload["history"] == [{"loss": 1.0}]
    for key, tensor in model.state_dict().items():
        torch.testing.assert_close(new_model.state_dict()[key], tensor)
    assert load_checkpoint(path)[0].cfg.readout == "argmax"  # the source is left as it was
    with pytest.raises(CheckpointError, match="read-out"):
        set_readout(path, "soft")


@pytest.mark.parametrize("prefix", ["", "module."])
def test_reference_state_dict_loads_strictly(prefix):
    state = _reference_state(torch.Generator().manual_seed(0))
    model = load_reference_state_dict(OrderedDict((prefix + k, v) for k, v in state.items()))
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    for key in ("resnet50.conv1.weight", "lmap_0.prediction.bias", "resnet50.block3.5.bn3.running_var"):
        torch.testing.assert_close(loaded[key], state[key])


def test_reference_file_round_trip(tmp_path):
    state = _reference_state(torch.Generator().manual_seed(1))
    path = tmp_path / "ckp_detnet_37.pth"
    torch.save(OrderedDict(("module." + k, v) for k, v in state.items()), path)
    model = load_reference_checkpoint(path).eval()
    with torch.no_grad():
        out = model(torch.zeros(1, 3, 128, 128))
    assert torch.isfinite(out.joints).all()


def test_wrong_shape_is_refused_naming_the_first_bad_key():
    state = _reference_state(torch.Generator().manual_seed(0))
    state["resnet50.block2.1.conv2.weight"] = torch.zeros(128, 128, 1, 1)
    state["hmap_0.prediction.bias"] = torch.zeros(22)
    with pytest.raises(ValueError, match=r"resnet50\.block2\.1\.conv2\.weight"):
        load_reference_state_dict(state)


def test_missing_and_unexpected_keys_are_refused():
    state = _reference_state(torch.Generator().manual_seed(0))
    del state["dmap_0.project.1.bias"]
    with pytest.raises(ValueError, match="missing 'dmap_0.project.1.bias'"):
        load_reference_state_dict(state)
    state = _reference_state(torch.Generator().manual_seed(0))
    state["extra.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match="unexpected entry 'extra.weight'"):
        load_reference_state_dict(state)


def test_own_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(0)
    model = build_detnet("light")
    path = save_checkpoint(tmp_path / "light.pt", model, reference_bone_mm=85.0)
    loaded, payload = load_checkpoint(path, trunk="light")
    assert payload["reference_bone_mm"] == 85.0
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    with pytest.raises(CheckpointError, match="holds a 'light' trunk, expected 'faithful'"):
        load_checkpoint(path, trunk="faithful")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(corrupt)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": 1}, foreign)
    with pytest.raises(CheckpointError, match="not a s2dhand-detnet"):
        load_checkpoint(foreign)
