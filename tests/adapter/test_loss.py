import numpy as np
import pytest
import torch

from adapter.detnet import build_detnet
from adapter.loss import bone_directions, detnet_loss, gaussian_heatmaps, location_targets, make_targets
from handpose.crop import crop_to_heatmap, heatmap_to_crop
from tests.support.hands import random_hand


def test_heatmap_peak_sits_on_the_2d_point():
    cells = torch.tensor([[[5.0, 7.0], [31.0, 0.0], [16.0, 20.0]]])  # (col, row)
    uv = torch.from_numpy(heatmap_to_crop(cells.numpy()))
    h = gaussian_heatmaps(uv)
    for j, (col, row) in enumerate(cells[0].long().tolist()):
        flat = int(h[0, j].argmax())
        assert (flat % 32, flat // 32) == (col, row)
        assert float(h[0, j, row, col]) == pytest.approx(1.0)
    np.testing.assert_allclose(crop_to_heatmap(uv.numpy()), cells.numpy(), atol=1e-9)


def test_location_target_of_root_is_zero_and_scale_free(rng):
    joints = torch.from_numpy(random_hand(rng, 4) + 300.0)
    loc = location_targets(joints)
    torch.testing.assert_close(loc[:, 0], torch.zeros(4, 3, dtype=loc.dtype))
    torch.testing.assert_close(loc[:, 9].norm(dim=-1), torch.ones(4, dtype=loc.dtype))
    d = bone_directions(joints)
    torch.testing.assert_close(d[:, 0], torch.zeros(4, 3, dtype=d.dtype))
    torch.testing.assert_close(d[:, 1:].norm(dim=-1), torch.ones(4, 20, dtype=d.dtype))


def test_heatmap_term_is_the_sum_of_per_joint_halves():
    torch.manual_seed(0)
    h = torch.rand(3, 21, 32, 32)
    joints = torch.randn(3, 21, 3)
    t = make_targets(joints, heatmaps=torch.rand(3, 21, 32, 32))
    zeros = torch.zeros(3, 21, 3, 32, 32)
    terms = detnet_loss(h, zeros, zeros, t)
    plain_mse = ((h - t.heatmaps) ** 2).mean()
    torch.testing.assert_close(terms.heatmap, 21 * 0.5 * plain_mse)
    # and the location term is 10x the masked Frobenius norm over the batch size
    expected_lm = torch.linalg.vector_norm((zeros - t.location[..., None, None]) * t.heatmaps[:, :, None]) / 3
    torch.testing.assert_close(terms.location, expected_lm)
    torch.testing.assert_close(terms.total, 100 * terms.heatmap + terms.delta + 10 * terms.location)


@pytest.mark.slow
def test_a_few_steps_lower_the_loss(rng):
    torch.manual_seed(0)
    model = build_detnet("light").train()
    x = torch.rand(4, 3, 128, 128) - 0.5
    joints = torch.from_numpy(random_hand(rng, 4)).float()
    uv = torch.rand(4, 21, 2) * 127
    targets = make_targets(joints, uv)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        out = model(x)
        loss = detnet_loss(out.heatmaps, out.delta, out.location, targets).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0]


def test_delta_and_location_terms_count_where_the_weight_says():
    torch.manual_seed(0)
    joints = torch.randn(2, 21, 3)
    hm = torch.rand(2, 21, 32, 32)
    zeros = torch.zeros(2, 21, 3, 32, 32)
    reference = detnet_loss(hm, zeros, zeros, make_targets(joints, heatmaps=hm))
    weight = torch.zeros(2, 21, 32, 32)
    weight[:, 9, 4, 7] = 1.0  # one cell of one joint
    weighted = detnet_loss(hm, zeros, zeros, make_targets(joints, heatmaps=hm, weight=weight))
    assert weighted.heatmap == reference.heatmap  # the heatmap term does not see the weight
    expected = torch.linalg.vector_norm(location_targets(joints)[:, 9]) / 2
    torch.testing.assert_close(weighted.location, expected)
    assert weighted.location < reference.location


def test_readout_term_scores_the_weighted_read_out_and_is_off_by_default():
    from adapter.detnet import read_weighted
    from adapter.loss import WEIGHTS, LossWeights

    torch.manual_seed(0)
    joints = torch.randn(3, 21, 3)
    hm = torch.rand(3, 21, 32, 32, requires_grad=True)
    loc = torch.randn(3, 21, 3, 32, 32, requires_grad=True)
    t = make_targets(joints, heatmaps=torch.rand(3, 21, 32, 32))
    off = detnet_loss(hm, loc, loc, t)
    assert float(off.readout) == 0.0 and WEIGHTS.readout == 0.0  # the reference's loss is unchanged
    on = detnet_loss(hm, loc, loc, t, LossWeights(100.0, 1.0, 10.0, 5.0))
    expected = torch.linalg.vector_norm(read_weighted(hm, loc) - t.location) / 3
    torch.testing.assert_close(on.readout, expected)
    torch.testing.assert_close(on.total, off.total + 5.0 * expected)
    # it trains the heatmap too (where to put the weight), not only the location maps
    grad_h, = torch.autograd.grad(on.readout, hm)
    assert float(grad_h.abs().sum()) > 0.0
