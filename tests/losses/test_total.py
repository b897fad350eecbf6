"""PlanningLoss: weighted sum of the terms, parts naming, skipped terms, config validation."""

from __future__ import annotations

import pytest
import torch

import boxplan.losses.total as total_module
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.losses import (
    LossWeights,
    PlanningLoss,
    collision_loss,
    curvature_loss,
    imitation_loss,
    jerk_loss,
)


def scene(make_batch, straight_plan):
    """Two samples, 12 steps: a wobbly plan near a parked car, the expert driving straight."""
    steps = 12
    target = straight_plan(steps, 8.0, batch=2)
    plan = target.clone()
    plan[..., 1] += 0.3 * torch.sin(torch.arange(steps, dtype=torch.float64))
    plan[..., 2] += 0.05 * torch.cos(torch.arange(steps, dtype=torch.float64))
    agents = torch.tensor([6.0, 1.5, 0.1, 4.5, 2.0], dtype=torch.float64).expand(2, 1, steps, 5).clone()
    ego_state = torch.tensor([[8.0, 0.0, 0.0, 0.0], [7.0, 0.5, 0.0, 0.0]], dtype=torch.float64)
    mask = torch.ones(2, steps, dtype=torch.bool)
    mask[1, -3:] = False
    batch = make_batch(target, target_mask=mask, ego_state=ego_state, agents_future=agents)
    return plan, batch


def test_default_is_imitation_only(make_batch, straight_plan):
    plan, batch = scene(make_batch, straight_plan)
    out = PlanningLoss()(plan, batch)
    expected, parts = imitation_loss(plan, batch.target, batch.target_mask)
    torch.testing.assert_close(out.total, expected)
    assert set(out.parts) == {"total", "imitation"} | {f"imitation/{k}" for k in parts}


def test_weighted_sum_of_every_term(make_batch, straight_plan):
    plan, batch = scene(make_batch, straight_plan)
    weights = LossWeights(
        imitation=1.5, jerk=0.01, curvature=2.0, collision=3.0, imitation_yaw_weight=0.5, time_decay=0.2,
        jerk_mode="hinge", curvature_mode="squared", collision_margin=1.5, ego_circles=4,
        collision_penalty="linear", collision_reduction="sum",
    )
    params, limits = VehicleParams(width=2.0), Limits(max_abs_lon_jerk=3.0)
    out = PlanningLoss(weights, params, limits, dt=0.1)(plan, batch)
    terms = {
        "imitation": imitation_loss(plan, batch.target, batch.target_mask, 1.0, 0.5, 0.2, 0.1)[0],
        "jerk": jerk_loss(plan, batch.ego_state, 0.1, "hinge", 3.0, params.wheelbase)[0],
        "curvature": curvature_loss(plan, batch.ego_state, 0.1, "squared", params.kappa_max, params.wheelbase)[0],
        "collision": collision_loss(
            plan, batch.agents_future, batch.agents_future_mask, params, 4, 1.5, "linear", "sum"
        )[0],
    }
    assert all(float(v) > 0 for v in terms.values())  # every term is exercised
    expected = sum(getattr(weights, k) * v for k, v in terms.items())
    torch.testing.assert_close(out.total, expected)
    for name, value in terms.items():
        torch.testing.assert_close(out.parts[name], value)
    assert {"collision/min_clearance", "jerk/max_abs", "curvature/rms", "imitation/ade"} <= set(out.parts)
    assert all(not v.requires_grad for v in out.parts.values())


def test_backward_through_every_term_is_finite(make_batch, straight_plan):
    plan, batch = scene(make_batch, straight_plan)
    plan = plan.float().requires_grad_(True)
    batch = type(batch)(**{k: (v.float() if v.is_floating_point() else v) for k, v in vars(batch).items()})
    weights = LossWeights(jerk=0.1, curvature=0.1, collision=1.0)
    out = PlanningLoss(weights)(plan, batch)
    out.total.backward()
    assert out.total.dtype == torch.float32
    assert torch.isfinite(plan.grad).all() and plan.grad.abs().sum() > 0


def test_zero_weights_skip_the_computation(make_batch, straight_plan, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a term with zero weight was computed")

    for name in ("jerk_loss", "curvature_loss", "collision_loss"):
        monkeypatch.setattr(total_module, name, refuse)
    plan, batch = scene(make_batch, straight_plan)
    out = PlanningLoss(LossWeights(imitation=1.0))(plan, batch)
    assert not any(key.startswith(("jerk", "curvature", "collision")) for key in out.parts)

    monkeypatch.setattr(total_module, "imitation_loss", refuse)
    monkeypatch.setattr(total_module, "jerk_loss", jerk_loss)
    out = PlanningLoss(LossWeights(imitation=0.0, jerk=1.0))(plan, batch)
    assert set(k.split("/")[0] for k in out.parts) == {"total", "jerk"}


def test_plan_shape_must_match_the_batch(make_batch, straight_plan):
    plan, batch = scene(make_batch, straight_plan)
    with pytest.raises(ValueError, match="batch.target"):
        PlanningLoss()(plan[:, :-1], batch)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"jerk": -1.0}, "jerk"),
        ({"collision": float("nan")}, "collision"),
        ({"jerk_mode": "cubic"}, "jerk_mode"),
        ({"collision_penalty": "huber"}, "collision_penalty"),
        ({"collision_reduction": "max"}, "collision_reduction"),
        ({"ego_circles": 0}, "ego_circles"),
        ({"collision_margin": -0.5}, "collision_margin"),
    ],
)
def test_bad_weights_are_refused_by_name(kwargs, field):
    with pytest.raises(ValueError, match=f"LossWeights.{field}"):
        LossWeights(**kwargs)


def test_from_dict_refuses_unknown_keys():
    assert LossWeights.from_dict({"jerk": 0.5, "ego_circles": 2}) == LossWeights(jerk=0.5, ego_circles=2)
    with pytest.raises(ValueError, match="jerkk"):
        LossWeights.from_dict({"jerkk": 0.5}, where="train.toml [loss]")
