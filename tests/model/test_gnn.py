"""The learned-edge GNN (ModelConfig.gnn = "learned_edges"): equivariance over an element's points,
invariance of the readout, masks and padding, a hand-worked layer, and the network built on it."""

from __future__ import annotations

import pytest
import torch

from boxplan.model import ModelConfig, PlannerNet, random_batch
from boxplan.model.gnn import LearnedEdgeLayer, edge_weights, learned_edge_nodes
from boxplan.model.network import pool_points
from boxplan.scene.batch import Batch
from tests.model.helpers import pad_with_garbage, tiny_config
from tests.model.test_network import _batch, _overfit
from tests.model.test_network import _net as network_net

W = 8


def _layers(seed: int = 0, n: int = 3, d: int = 16) -> torch.nn.ModuleList:
    torch.manual_seed(seed)
    return torch.nn.ModuleList([LearnedEdgeLayer(d if i == 0 else W, W) for i in range(n)])


def _inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """x [2, 3, 7, 16], mask [2, 3, 7]: element (0, 1) has no valid point, (1, 2) one, gaps elsewhere."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 3, 7, 16, generator=g)
    mask = torch.rand(2, 3, 7, generator=g) > 0.3
    mask[0, 1] = False
    mask[1, 2] = False
    mask[1, 2, 4] = True
    mask[0, 0] = True
    return x, mask


def test_a_layer_is_permutation_equivariant_and_the_readout_invariant():
    layers = _layers()
    x, mask = _inputs()
    perm = torch.tensor([3, 6, 0, 5, 1, 4, 2])
    with torch.no_grad():
        h = learned_edge_nodes(layers, x, mask)
        hp = learned_edge_nodes(layers, x[:, :, perm], mask[:, :, perm])
        torch.testing.assert_close(hp, h[:, :, perm], atol=1e-6, rtol=1e-5)
        for readout in ("sum", "max", "mean"):
            torch.testing.assert_close(pool_points(hp, mask[:, :, perm], readout), pool_points(h, mask, readout), atol=1e-5, rtol=1e-5)


def test_invalid_points_are_no_edges_end_and_read_zero():
    layers = _layers()
    x, mask = _inputs()
    with torch.no_grad():
        a = edge_weights(layers[0], x, mask)
        h = learned_edge_nodes(layers, x, mask)
    has_points = mask.any(dim=-1)
    # Rows of elements with valid points weigh only valid points, and sum to one.
    weights_to_invalid = torch.where(~mask.unsqueeze(-2) & has_points[..., None, None], a, torch.zeros(()))
    assert torch.count_nonzero(weights_to_invalid) == 0
    torch.testing.assert_close(a.sum(dim=-1), torch.ones(a.shape[:-1]))
    assert torch.count_nonzero(h[~mask]) == 0
    assert torch.count_nonzero(pool_points(h, mask, "sum")[0, 1]) == 0  # no valid point: reads 0
    # The one valid point of element (1, 2) has one edge, to itself.
    assert a[1, 2, 4, 4] == 1.0


@pytest.mark.parametrize("garbage", [1e30, float("nan")])
def test_garbage_and_extra_padding_at_invalid_points_change_nothing(garbage):
    layers = _layers()
    x, mask = _inputs()
    dirty = torch.where(mask.unsqueeze(-1), x, torch.full((), garbage))
    wider = torch.cat([dirty, torch.full((2, 3, 4, 16), garbage)], dim=2)
    wider_mask = torch.cat([mask, torch.zeros(2, 3, 4, dtype=torch.bool)], dim=2)
    with torch.no_grad():
        h = learned_edge_nodes(layers, x, mask)
        assert torch.equal(learned_edge_nodes(layers, dirty, mask), h)
        hw = learned_edge_nodes(layers, wider, wider_mask)
    assert torch.isfinite(hw).all()
    torch.testing.assert_close(hw[:, :, :7], h, atol=1e-6, rtol=1e-6)
    assert torch.count_nonzero(hw[:, :, 7:]) == 0


def test_with_equal_scores_a_layer_adds_the_mean_message():
    # q = 0: every edge of an element weighs 1 / (its valid points), so the message is the mean of
    # v_j over the valid points: h_i' = ReLU(LayerNorm(W_n h_i + b + mean_j v_j)).
    torch.manual_seed(0)
    layer = LearnedEdgeLayer(4, W)
    with torch.no_grad():
        layer.linear.weight[W : 2 * W] = 0.0
        layer.linear.bias[W : 2 * W] = 0.0
    x = torch.randn(1, 1, 5, 4)
    mask = torch.tensor([[[True, False, True, True, False]]])
    weight, bias = layer.linear.weight, layer.linear.bias
    v = x @ weight[3 * W :].T + bias[3 * W :]
    mean_v = v[0, 0, mask[0, 0]].mean(dim=0)
    expected = torch.relu(layer.norm(x @ weight[:W].T + bias[:W] + mean_v))
    with torch.no_grad():
        out = layer(x, mask)
    torch.testing.assert_close(out[mask], expected[mask])
    assert torch.count_nonzero(out[~mask]) == 0


def test_edge_weights_are_learned():
    """The scores have a gradient: training moves the query and key weights (the edges' weights)."""
    layers = _layers()
    x, mask = _inputs()
    pool_points(learned_edge_nodes(layers, x, mask), mask, "sum").square().sum().backward()
    grad = layers[0].linear.weight.grad
    assert torch.isfinite(grad).all()
    assert grad[W : 2 * W].abs().sum() > 0 and grad[2 * W : 3 * W].abs().sum() > 0  # query and key rows


# The network on learned edges: the same guarantees as on the pooling GNN (tests/model/test_network.py).

def _net(**kw):
    return network_net(gnn="learned_edges", **kw)


@pytest.mark.parametrize("readout", ["sum", "max", "mean"])
@pytest.mark.parametrize("garbage", [1e30, float("nan")])
def test_network_padding_leaves_the_plan_bit_for_bit_unchanged(readout, garbage):
    net = _net(readout=readout)
    batch = _batch()
    with torch.no_grad():
        a, b = net(batch), net(pad_with_garbage(batch, value=garbage))
    assert torch.isfinite(a).all()
    assert torch.equal(a, b)


def test_network_element_order_does_not_matter_and_point_order_does():
    net = _net()
    batch = _batch()
    fields = {f: getattr(batch, f) for f in batch.__dataclass_fields__}
    perm_a, perm_m = torch.tensor([4, 2, 0, 3, 1]), torch.tensor([5, 0, 3, 1, 4, 2])
    permuted = Batch(**{
        **fields,
        **{f: fields[f][:, perm_a] for f in ("agents", "agents_mask", "agents_type", "agents_future", "agents_future_mask")},
        **{f: fields[f][:, perm_m] for f in ("map_points", "map_mask", "map_type")},
    })
    # A map polyline read backwards is another polyline: the positional embedding tells them apart.
    reversed_points = Batch(**{**fields, "map_points": fields["map_points"].flip(2), "map_mask": fields["map_mask"].flip(2)})
    with torch.no_grad():
        base = net(batch)
        torch.testing.assert_close(net(permuted), base, atol=1e-5, rtol=1e-5)
        assert (net(reversed_points) - base).abs().max() > 1e-4


def test_network_gnn_choice_is_in_the_config_and_learns():
    assert ModelConfig().gnn == "pool"  # the default is unchanged
    with pytest.raises(ValueError, match="ModelConfig.gnn"):
        ModelConfig(gnn="graph")
    cfg = tiny_config(gnn="learned_edges")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert isinstance(PlannerNet(cfg).gnn[0], LearnedEdgeLayer)
    old = {k: v for k, v in tiny_config().to_dict().items() if k != "gnn"}  # a checkpoint from before the field
    assert ModelConfig.from_dict(old).gnn == "pool"
    batch = random_batch(4, agents=4, map_elements=6, history=11, points=8, horizon=20, seed=1)
    first, last = _overfit(tiny_config(hidden=64, context=32, heads=4, gnn="learned_edges"), 150, 3e-3, batch)
    assert last < 0.02 * first
