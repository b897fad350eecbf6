"""The no-grad inference chain (boxplan.model.inference) against the gradient-recording forward, on random
batches with random padding; its compiled head and route prior against the torch ops; the weights it
keeps following every change of the parameters."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.model import PlannerNet, random_batch
from boxplan.model.fused import route_plans
from boxplan.model.inference import inference_weights
from boxplan.model.prior import CRUISE_ACCEL, apply_prior
from boxplan.scene.batch import Batch
from tests.model.helpers import tiny_config


def _curved_path(batch: int, points: int, gen: torch.Generator) -> torch.Tensor:
    """[B, R, 2] float32: 1 m steps from the origin, turning by a random small angle at each point."""
    turn = (torch.rand(batch, points - 1, generator=gen) - 0.5) * 0.2
    heading = turn.cumsum(dim=1)
    steps = torch.stack([heading.cos(), heading.sin()], dim=-1)
    return torch.cat([torch.zeros(batch, 1, 2), steps.cumsum(dim=1)], dim=1).float()


def _random_padding(batch: Batch, gen: torch.Generator, keep: float) -> Batch:
    """Each point kept with probability `keep` (at least one agent and map point stay), garbage where not."""
    for data, mask in (("agents", "agents_mask"), ("map_points", "map_mask"), ("ego_history", "ego_history_mask")):
        m = getattr(batch, mask) & (torch.rand(getattr(batch, mask).shape, generator=gen) < keep)
        m.view(m.shape[0], -1)[:, 0] = True
        setattr(batch, mask, m)
        garbage = torch.full_like(getattr(batch, data), 1e30)
        setattr(batch, data, torch.where(m.unsqueeze(-1), getattr(batch, data), garbage))
    return batch


def _net(seed: int, **kw) -> PlannerNet:
    torch.manual_seed(seed)
    net = PlannerNet(tiny_config(**kw)).eval()
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)  # every input path reaches the plan
    return net


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    batch_size=st.integers(1, 3),
    keep=st.sampled_from([0.3, 0.7, 1.0]),
    prior=st.sampled_from(["none", "constant_velocity", "route"]),
    cruise=st.sampled_from([0.0, 9.0]),
    pools=st.sampled_from([("sum", "max"), ("max", "mean"), ("mean", "sum")]),
    agent_repr=st.sampled_from(["bev", "image_boxes"]),
    heads=st.sampled_from([1, 2, 4]),
)
def test_the_inference_chain_plans_what_the_recorded_forward_plans(
        seed, batch_size, keep, prior, cruise, pools, agent_repr, heads):
    extra = dict(agent_repr="image_boxes", agent_features=5, box_classes=4) if agent_repr == "image_boxes" else {}
    net = _net(seed % 5, prior=prior, cruise_speed=cruise, readout=pools[0], aggregate=pools[1], heads=heads, **extra)
    gen = torch.Generator().manual_seed(seed)
    batch = random_batch(batch_size=batch_size, agents=6, map_elements=7, history=9, points=8, horizon=20,
                         agent_repr=agent_repr, seed=seed)
    batch = _random_padding(batch, gen, keep)
    batch.route_path = _curved_path(batch_size, 30, gen)
    recorded = net(batch).detach()  # gradient mode: the torch ops throughout
    with torch.inference_mode():
        assert net.packed_inference(batch)
        chained = net(batch)
    assert torch.isfinite(chained).all()
    torch.testing.assert_close(chained, recorded, rtol=1e-5, atol=2e-5 * (1.0 + float(recorded.abs().max())))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    batch_size=st.integers(1, 4),
    points=st.integers(2, 40),
    cruise=st.sampled_from([0.0, 4.0, 12.0]),
    speed_range=st.sampled_from([(-1.0, 0.5), (0.0, 15.0)]),
)
def test_the_compiled_route_prior_equals_the_torch_prior(seed, batch_size, points, cruise, speed_range):
    """Speeds below 0 clamp to 0, plans past the path's ends go straight on, the residual moves the plan
    along, across and in heading: all as apply_prior does."""
    gen = torch.Generator().manual_seed(seed)
    path = _curved_path(batch_size, points, gen)
    low, high = speed_range
    state = torch.zeros(batch_size, 4)
    state[:, 0] = low + (high - low) * torch.rand(batch_size, generator=gen)
    residual = torch.randn(batch_size, 80, 3, generator=gen) * torch.tensor([3.0, 1.0, 0.1])
    want = apply_prior(residual, state, 0.1, "route", path, cruise)
    got = route_plans(residual.numpy(), state.numpy(), path.numpy(), 0.1, cruise, CRUISE_ACCEL)
    torch.testing.assert_close(torch.from_numpy(got), want, rtol=1e-5, atol=1e-4)


def test_the_compiled_route_prior_on_a_hand_worked_corner():
    """An L-shaped path: 10 m east, then north. At 4 m/s for 3 s with 1 m along, the plan is 3 m up
    the north leg; 0.5 m across moves it left of the path (west), heading north plus the residual."""
    path = np.array([[[float(x), 0.0] for x in range(11)] + [[10.0, float(y)] for y in range(1, 11)]], np.float32)
    residual = np.zeros((1, 30, 3), np.float32)
    residual[0, -1] = (1.0, 0.5, 0.1)
    state = np.array([[4.0, 0.0, 0.0, 0.0]], np.float32)
    out = route_plans(residual, state, path, 0.1, 0.0, CRUISE_ACCEL)
    np.testing.assert_allclose(out[0, -1], [10.0 - 0.5, 3.0, np.pi / 2 + 0.1], atol=1e-5)
    np.testing.assert_allclose(out[0, 9], [4.0, 0.0, 0.0], atol=1e-5)  # 1 s: 4 m east


def test_a_bad_type_at_a_valid_element_is_refused_and_garbage_at_an_invalid_one_is_not():
    net = _net(0)
    batch = random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=2)
    batch.agents_mask[1, 4] = False
    batch.agents_type[1, 4] = 999  # invalid element: never read
    batch.map_mask[0, 5] = False
    batch.map_type[0, 5] = -7
    with torch.inference_mode():
        assert torch.isfinite(net(batch)).all()
        for field, mask in (("agents_type", "agents_mask"), ("map_type", "map_mask")):
            bad = Batch(**{**batch.__dict__, field: getattr(batch, field).clone()})
            getattr(bad, mask)[0, 0] = True
            getattr(bad, field)[0, 0] = -1
            with pytest.raises(ValueError, match=f"'{field}'"):
                net(bad)


def test_the_kept_weights_follow_a_replaced_parameter_or_module():
    net = _net(0)
    batch = random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=1)
    with torch.inference_mode():
        net(batch)
    kept = inference_weights(net)
    assert inference_weights(net) is kept  # nothing changed: prepared once
    net.gnn[1].norm.weight = torch.nn.Parameter(torch.rand(net.gnn[1].norm.weight.shape) + 0.5)
    net.head[0] = torch.nn.Linear(net.head[0].in_features, net.head[0].out_features)
    net.key = torch.nn.Linear(net.key.in_features, net.key.out_features, bias=False)
    with torch.inference_mode():
        chained = net(batch)
    assert inference_weights(net) is not kept
    torch.testing.assert_close(chained, net(batch).detach(), rtol=1e-5, atol=1e-4)


def test_a_network_made_under_inference_mode_plans_alike():
    """Its parameters are inference tensors, which have no version counter: weights prepared each call."""
    batch = random_batch(batch_size=1, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=3)
    reference = _net(3)
    with torch.inference_mode():
        made = _net(3)
        made.load_state_dict(reference.state_dict())
        torch.testing.assert_close(made(batch), reference(batch), rtol=0, atol=0)
        assert made.__dict__.get("_inference_weights") is None


@pytest.mark.parametrize("prior", ["none", "route"])
def test_an_empty_batch_plans_no_plans_in_both_paths(prior):
    from dataclasses import fields

    net = _net(0, prior=prior)
    full = random_batch(batch_size=2, agents=5, map_elements=6, history=9, points=7, horizon=20, seed=0)
    empty = Batch(**{f.name: getattr(full, f.name)[:0] for f in fields(full)})
    assert net(empty).shape == (0, 20, 3)
    with torch.inference_mode():
        assert net(empty).shape == (0, 20, 3)
