"""The packed GNN (only valid points computed) against a plain padded computation of the same network,
and properties of padding: extra padding anywhere never changes a plan, bit for bit, and a sample plans
the same alone as in a lockstep batch."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.model import PlannerNet, random_batch
from boxplan.model.network import (
    AGENT_TYPE_OFFSET,
    MAP_TYPE_OFFSET,
    PackedPoints,
    pack_elements,
    sinusoidal_embedding,
)
from boxplan.model.prior import apply_prior
from boxplan.scene.batch import Batch
from tests.model.helpers import tiny_config


def _masked_pool(h: torch.Tensor, mask: torch.Tensor, pool: str) -> torch.Tensor:
    """h [B, E, L, W] over valid points, written the plain way (where, then sum / max / mean)."""
    kept = torch.where(mask.unsqueeze(-1), h, torch.zeros(()))
    if pool == "max":
        return kept.amax(dim=-2)
    total = kept.sum(dim=-2)
    return total / mask.sum(-1, keepdim=True).clamp(min=1) if pool == "mean" else total


def padded_plan(net: PlannerNet, batch: Batch) -> torch.Tensor:
    """The network as its docstring states it, computed on every padded slot: each kind's encoder on
    all its points, the GNN layers on the concatenation [node, aggregate] of every point, pools
    masked to valid points (`aggregate` inside, `readout` last), then attention and head."""
    cfg = net.config
    kinds = [(net.ego_encoder, batch.ego_history.unsqueeze(1), batch.ego_history_mask.unsqueeze(1)),
             (net.agent_encoder, batch.agents, batch.agents_mask),
             (net.map_encoder, batch.map_points, batch.map_mask)]
    length = max(p.shape[2] for _, p, _ in kinds)
    x = torch.cat([F.pad(enc(p), (0, 0, 0, length - p.shape[2])) for enc, p, _ in kinds], dim=1)
    mask = torch.cat([F.pad(m, (0, length - m.shape[2])) for _, _, m in kinds], dim=1)
    h = x + sinusoidal_embedding(length, cfg.hidden, x.device, x.dtype)
    agg = None
    for i, layer in enumerate(net.gnn):
        if agg is None:
            z = layer.node(h)
        else:
            joined = torch.cat([h, agg.unsqueeze(2).expand(-1, -1, length, -1)], dim=-1)
            z = F.linear(joined, torch.cat([layer.node.weight, layer.aggregate.weight], dim=1), layer.node.bias)
        h = torch.relu(layer.norm(z))
        agg = _masked_pool(h, mask, cfg.readout if i == len(net.gnn) - 1 else cfg.aggregate)
    valid = mask.any(-1)
    valid[:, 0] = True
    desc = torch.where(valid.unsqueeze(-1), net.descriptor(agg), torch.zeros(()))
    types = torch.cat([torch.zeros_like(batch.agents_type[:, :1]), batch.agents_type + AGENT_TYPE_OFFSET,
                       batch.map_type + MAP_TYPE_OFFSET], dim=1)
    types = torch.where(valid, types, torch.zeros((), dtype=types.dtype))
    out = net.head(net.attend(desc, types, valid)).view(-1, cfg.horizon, 3) * net.output_scale
    return apply_prior(out, batch.ego_state, cfg.dt, cfg.prior, batch.route_path, cfg.cruise_speed, cfg.max_lateral_accel)


def _gappy_batch(seed: int, batch_size: int = 3) -> Batch:
    """A random batch with invalid points inside elements too, and one sample with fewer elements."""
    b = random_batch(batch_size=batch_size, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    b.agents_mask &= torch.rand(b.agents_mask.shape, generator=gen) > 0.2
    b.map_mask &= torch.rand(b.map_mask.shape, generator=gen) > 0.2
    b.map_mask[0, 4:] = False
    b.agents_mask[-1, :3] = False
    b.ego_history_mask[0, :2] = False
    for data, mask in (("ego_history", "ego_history_mask"), ("agents", "agents_mask"), ("map_points", "map_mask")):
        setattr(b, data, torch.where(getattr(b, mask).unsqueeze(-1), getattr(b, data), torch.zeros(())))
    return b


def _net(seed: int = 0, **kw) -> PlannerNet:
    torch.manual_seed(seed)
    net = PlannerNet(tiny_config(**kw)).eval()
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)  # every input path reaches the plan
    return net


@pytest.mark.parametrize("readout, aggregate", [("sum", "max"), ("sum", "sum"), ("max", "mean"), ("mean", "sum")])
@pytest.mark.parametrize("seed", [0, 1])
def test_packed_network_equals_the_padded_computation(readout, aggregate, seed):
    net = _net(seed, readout=readout, aggregate=aggregate, prior="constant_velocity")
    batch = _gappy_batch(seed)
    want = padded_plan(net, batch).detach()
    recorded = net(batch).detach()  # the torch ops (gradient mode)
    with torch.inference_mode():
        fused = net(batch)  # the compiled tail
    assert float(want.abs().max()) > 0.5
    torch.testing.assert_close(recorded, want, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(fused, want, rtol=1e-5, atol=1e-4)


def test_packed_gradients_equal_the_padded_computations():
    net = _net(2, readout="sum", aggregate="max")
    batch = _gappy_batch(2)
    grads = []
    for plan in (padded_plan, PlannerNet.forward):
        net.zero_grad()
        plan(net, batch).square().sum().backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    for got, want in zip(grads[1], grads[0], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-4)  # sums of many float32 terms


def test_aggregate_is_the_layers_pool_and_readout_the_last():
    """Changing `aggregate` changes the plan; the element's readout follows `readout` alone."""
    batch = _gappy_batch(3)
    with torch.no_grad():
        plans = {a: _net(readout="sum", aggregate=a)(batch) for a in ("max", "sum", "mean")}
    assert not torch.allclose(plans["max"], plans["sum"]) and not torch.allclose(plans["max"], plans["mean"])
    with torch.no_grad():  # one layer: its pool is the readout, and `aggregate` is never used
        one = {a: _net(readout="sum", aggregate=a, gnn_layers=1)(batch) for a in ("max", "mean")}
    assert torch.equal(one["max"], one["mean"])


def test_packed_points_list_each_elements_valid_points_in_order():
    b = _gappy_batch(4, batch_size=2)
    rows, points, types, valid = pack_elements(b)
    assert isinstance(points, PackedPoints)
    e = valid.shape[1]
    assert int(points.counts.sum()) == sum(r.shape[0] for r in rows) == int(
        b.ego_history_mask.sum() + b.agents_mask.sum() + b.map_mask.sum())
    assert torch.all(points.element[1:] >= points.element[:-1])  # sorted by element
    same = points.element[1:] == points.element[:-1]
    assert torch.all(points.position[1:][same] > points.position[:-1][same])  # in point order
    source = points.order if points.order is not None else torch.arange(points.element.shape[0])
    for s in range(2):  # each agent's rows are its valid steps, the agents in their Batch order
        agents = b.agents[s][b.agents_mask[s].any(-1)]
        amask = b.agents_mask[s][b.agents_mask[s].any(-1)]
        for k in range(agents.shape[0]):
            sel = points.element == s * e + 1 + k
            assert torch.equal(rows[1][source[sel] - rows[0].shape[0]], agents[k][amask[k]])
            assert torch.equal(points.position[sel], amask[k].nonzero().squeeze(1))
        assert torch.equal(valid[s, 1 : 1 + agents.shape[0]], torch.ones(agents.shape[0], dtype=torch.bool))
        assert torch.equal(types[s, 1 : 1 + agents.shape[0]],
                           b.agents_type[s][b.agents_mask[s].any(-1)] + AGENT_TYPE_OFFSET)
    assert bool(valid[:, 0].all())  # the ego, with or without valid steps


def _insert_invalid(batch: Batch, agent_at: list[int], map_at: list[int], steps: int, points: int,
                    value: float) -> Batch:
    """The same samples with invalid agents / map elements inserted before the given indices, `steps`
    invalid history steps and `points` invalid map points appended, and `value` at every invalid entry."""
    f = {fld.name: getattr(batch, fld.name) for fld in fields(batch)}

    def insert(t: torch.Tensor, at: list[int], dim: int = 1) -> torch.Tensor:
        parts, last = [], 0
        for i in sorted(at):
            parts += [t.narrow(dim, last, i - last), torch.zeros_like(t.narrow(dim, 0, 1))]
            last = i
        return torch.cat(parts + [t.narrow(dim, last, t.shape[dim] - last)], dim=dim)

    for name in ("agents", "agents_mask", "agents_type", "agents_future", "agents_future_mask"):
        f[name] = insert(f[name], agent_at)
    for name in ("map_points", "map_mask", "map_type"):
        f[name] = insert(f[name], map_at)
    for name, dim, extra in (("agents", 2, steps), ("agents_mask", 2, steps), ("ego_history", 1, steps),
                             ("ego_history_mask", 1, steps), ("map_points", 2, points), ("map_mask", 2, points)):
        shape = list(f[name].shape)
        shape[dim] = extra
        f[name] = torch.cat([f[name], torch.zeros(shape, dtype=f[name].dtype)], dim=dim)
    for data, mask in (("ego_history", "ego_history_mask"), ("agents", "agents_mask"), ("map_points", "map_mask")):
        f[data] = torch.where(f[mask].unsqueeze(-1), f[data], torch.full((), value))
    for types, mask in (("agents_type", "agents_mask"), ("map_type", "map_mask")):
        f[types] = torch.where(f[mask].any(-1), f[types], torch.full((), -7, dtype=torch.long))
    return Batch(**f)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 50),
    agent_at=st.lists(st.integers(0, 5), max_size=4),
    map_at=st.lists(st.integers(0, 6), max_size=4),
    steps=st.integers(0, 3),
    points=st.integers(0, 4),
    value=st.sampled_from([0.0, 1e30, -3e7, float("nan")]),
    gnn=st.sampled_from(["pool", "learned_edges"]),
)
def test_extra_padding_never_changes_a_plan(seed, agent_at, map_at, steps, points, value, gnn):
    net = _net(readout="sum", aggregate="max", gnn=gnn)
    batch = _gappy_batch(seed)
    padded = _insert_invalid(batch, agent_at, map_at, steps, points, value)
    with torch.inference_mode():
        a, b = net(batch), net(padded)
    assert torch.isfinite(a).all()
    assert torch.equal(a, b)


def test_a_sample_plans_the_same_alone_and_in_a_lockstep_batch():
    net = _net(readout="sum", aggregate="max")
    batch = _gappy_batch(5, batch_size=4)
    with torch.inference_mode():
        together = net(batch)
        for i in range(4):
            alone = Batch(**{fld.name: getattr(batch, fld.name)[i : i + 1] for fld in fields(batch)})
            torch.testing.assert_close(net(alone), together[i : i + 1], rtol=1e-5, atol=1e-5)
