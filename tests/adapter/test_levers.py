"""The lever study's parts: the orientation / articulation split, the true-cell read-out, the
pooled-features probe (diagnostics.levers)."""

import numpy as np
import pytest
import torch

from adapter.detnet import build_detnet, read_at_cells, read_joints, read_weighted
from adapter.probe import PooledProbe, probe_loss, trunk_features
from handpose.geometry import axis_angle_to_matrix
from handpose.metrics import joint_errors, orientation_split


def _hands(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gt = rng.normal(0.0, 40.0, (n, 21, 3))
    gt[:, 0] = 0.0
    return gt + rng.normal(0.0, 100.0, (n, 1, 3))  # anywhere in the camera frame


def test_a_rotated_copy_has_no_articulation_error_and_its_angle_as_orientation():
    gt = _hands(5)
    angles = np.array([0.0, 10.0, 45.0, 120.0, 179.0])
    r = axis_angle_to_matrix(np.array([[1.0, 2.0, -0.5]] * 5), angles)
    root = gt[:, :1]
    pred = np.einsum("nij,nkj->nki", r, gt - root) / 80.0  # rotated about the wrist, network scale
    orientation, articulation = orientation_split(pred, gt)
    np.testing.assert_allclose(orientation, angles, atol=1e-6)
    np.testing.assert_allclose(articulation, 0.0, atol=1e-9)
    assert joint_errors(pred, gt)[2:].mean() > 10.0  # yet plainly wrong before the alignment


def test_articulation_never_exceeds_the_plain_error():
    gt = _hands(20, seed=1)
    pred = gt + np.random.default_rng(2).normal(0.0, 15.0, gt.shape)
    orientation, articulation = orientation_split(pred, gt)
    assert orientation.shape == (20,) and articulation.shape == (20, 21)
    plain = joint_errors(pred, gt)
    # the identity is one of the rotations Kabsch chooses among: the fitted one is no worse
    assert np.all((articulation ** 2).sum(-1) <= (plain ** 2).sum(-1) + 1e-9)


def test_a_rotated_noisy_copy_keeps_only_the_noise_as_articulation():
    gt = _hands(50, seed=3)
    r = axis_angle_to_matrix(np.array([0.0, 1.0, 1.0]), 30.0)
    noise = np.random.default_rng(4).normal(0.0, 3.0, gt.shape)
    noise[:, 0] = 0.0
    pred = (gt - gt[:, :1]) @ r.T + noise
    orientation, articulation = orientation_split(pred, gt, scale_align=False)
    assert abs(np.median(orientation) - 30.0) < 2.0
    assert articulation.mean() < 1.1 * np.linalg.norm(noise, axis=-1).mean()
    assert joint_errors(pred, gt, scale_align=False).mean() > 3 * articulation.mean()


def test_read_at_cells_reads_the_given_cell_and_matches_the_argmax_read_out():
    b, j, s = 2, 21, 32
    location = torch.randn(b, j, 3, s, s)
    heatmaps = torch.rand(b, j, s, s)
    joints, _, peaks = read_joints(heatmaps, location)
    assert torch.equal(read_at_cells(location, peaks), joints)
    cells = torch.tensor([[5, 7]]).expand(b, j, 2)
    np.testing.assert_array_equal(read_at_cells(location, cells).numpy(), location[:, :, :, 7, 5].numpy())
    outside = torch.tensor([[-3, 40]]).expand(b, j, 2)  # joints off the crop: clamped to the border
    np.testing.assert_array_equal(read_at_cells(location, outside).numpy(), location[:, :, :, 31, 0].numpy())


def test_read_weighted_is_the_heatmap_weighted_mean_of_the_maps():
    location = torch.randn(2, 21, 3, 32, 32)
    one_hot = torch.zeros(2, 21, 32, 32)
    one_hot[:, :, 7, 5] = 0.8
    np.testing.assert_allclose(read_weighted(one_hot, location).numpy(), location[:, :, :, 7, 5].numpy(), atol=1e-6)
    flat = torch.full((2, 21, 32, 32), 0.3)
    np.testing.assert_allclose(read_weighted(flat, location).numpy(), location.mean((-2, -1)).numpy(), atol=1e-5)


def test_probe_shapes_and_the_trunk_hook():
    model = build_detnet("light").eval()
    probe = PooledProbe.for_model(model)
    with torch.no_grad(), trunk_features(model) as features:
        model(torch.zeros(2, 3, 128, 128))
    assert len(features) == 1 and features[0].shape == (2, model.cfg.squeeze, 32, 32)
    assert probe(features[0]).shape == (2, 21, 3)
    with torch.no_grad():
        model(torch.zeros(1, 3, 128, 128))
    assert len(features) == 1  # the hook is gone after the block


def test_probe_trains():
    torch.manual_seed(0)
    features = torch.randn(64, 16, 8, 8)
    target = torch.einsum("bc,cjk->bjk", features.mean((2, 3)), torch.randn(16, 21, 3))
    probe = PooledProbe(16, grid=2, hidden=64)
    opt = torch.optim.Adam(probe.parameters(), lr=3e-3)
    first = float(probe_loss(probe(features), target))
    for _ in range(150):
        loss = probe_loss(probe(features), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.3 * first


@pytest.mark.slow  # 4 DetNet training steps of 4 crops: about a minute on the 2 shared cores
def test_pretrain_trains_and_resumes_the_probe(tmp_path):
    from adapter.checkpoint import load_checkpoint
    from adapter.pretrain import PretrainConfig, pretrain
    from tests.support.tiny import dot_crops

    crops = dot_crops(8)
    cfg = PretrainConfig(out=str(tmp_path / "a"), epochs=2, batch_size=4, warmup_steps=1, precision="fp32", seed=1,
                         probe_weight=10.0, loss_location=30.0)
    full = pretrain(cfg, crops=crops)
    _, payload = load_checkpoint(full["checkpoint"])
    assert set(payload["probe"]) == set(PooledProbe(96).state_dict())
    assert all("probe" in h for h in full["history"])
    part = pretrain(PretrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "b"), "stop_after": 3}), crops=crops)
    assert not part["finished"]
    resumed = pretrain(PretrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "b")}), resume=True, crops=crops)
    _, again = load_checkpoint(resumed["checkpoint"])
    for key, value in payload["probe"].items():
        assert torch.equal(value, again["probe"][key]), key
    assert [h["loss"] for h in full["history"]] == [h["loss"] for h in resumed["history"]]
