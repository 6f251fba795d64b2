"""Each loss against a hand-computed small case."""
import math

import numpy as np
import torch

from proxytta_edge.adapters.sparse import remove_outliers
from proxytta_edge.export.losses import combine, edge_weights, loss_proxy, loss_smooth, loss_z, sparse_validity, supervised_loss


def test_loss_z_hand_computed():
    d = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    z = torch.tensor([[[[1.5, 0.0], [2.0, 0.0]]]])
    v = (z > 0).float()
    assert math.isclose(float(loss_z(d, z, v)), (0.5 + 1.0) / 2, rel_tol=1e-6)


def test_sparse_validity_drops_points_behind_a_nearer_one():
    z = torch.zeros(1, 1, 9, 9)
    z[0, 0, 4, 4] = 1.0
    z[0, 0, 4, 6] = 3.0  # 2 m behind a neighbour within 7×7: an outlier
    z[0, 0, 0, 0] = 9.0  # isolated: kept
    v = sparse_validity(z)
    assert v[0, 0, 4, 4] == 1 and v[0, 0, 4, 6] == 0 and v[0, 0, 0, 0] == 1
    assert float(v.sum()) == 2.0
    # the torch port agrees with the numpy reference in adapters.sparse
    ref = remove_outliers(z[0, 0].numpy())
    assert np.array_equal(ref, v[0, 0].numpy().astype(bool))


def test_smoothness_hand_computed():
    d = torch.tensor([[[[0.0, 1.0], [0.0, 3.0]]]])
    rgb = torch.zeros(1, 3, 2, 2)
    rgb[..., :, 1] = 0.5  # a step of 0.5 between the columns
    wx, wy = edge_weights(rgb)
    assert torch.allclose(wx, torch.full_like(wx, math.exp(-0.5)))
    assert torch.allclose(wy, torch.ones_like(wy))
    # x: |1-0|, |3-0| weighted by e^-0.5, mean; y: |0-0|, |3-1|, mean
    expected = math.exp(-0.5) * (1 + 3) / 2 + (0 + 2) / 2
    assert math.isclose(float(loss_smooth(d, wx, wy)), expected, rel_tol=1e-6)


def test_proxy_loss_is_two_minus_two_cos():
    p = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    q = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    assert math.isclose(float(loss_proxy(p, q)), ((2 - 2) + (2 - 0)) / 2, rel_tol=1e-6)


def test_combine_gates_the_proxy_term_below_cutoff():
    lz, lsm = torch.tensor(1.0), torch.tensor(0.5)
    assert math.isclose(float(combine(lz, lsm, torch.tensor(0.2), 1.0, 2.0, 10.0, 0.3)), 2.0)
    assert math.isclose(float(combine(lz, lsm, torch.tensor(0.4), 1.0, 2.0, 10.0, 0.3)), 6.0)


def test_supervised_loss_l1_plus_l2_on_valid_gt():
    d = torch.tensor([[[[1.0, 2.0, 5.0]]]])
    gt = torch.tensor([[[[2.0, 0.0, 3.0]]]])
    assert math.isclose(float(supervised_loss(d, gt)), (1 + 2) / 2 + (1 + 4) / 2, rel_tol=1e-6)
