"""Jerk and curvature terms: known answers on simple motions and descent on a fixed plan."""

from __future__ import annotations

import math

import pytest
import torch

from boxplan.kinematics.derivatives import trajectory_derivatives
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.losses.curvature import curvature_loss
from boxplan.losses.jerk import jerk_loss

DT = 0.1


def ego(speed: float, accel: float = 0.0, batch: int = 1) -> torch.Tensor:
    return torch.tensor([[speed, accel, 0.0, 0.0]] * batch, dtype=torch.float64)


def circle(radius: float, speed: float, steps: int) -> torch.Tensor:
    """A left turn at constant speed from the origin facing +x.  -> [1, T, 3]."""
    yaw = speed * torch.arange(1, steps + 1, dtype=torch.float64) * DT / radius
    return torch.stack((radius * torch.sin(yaw), radius * (1 - torch.cos(yaw)), yaw), dim=-1)[None]


def test_steady_motion_has_no_jerk(straight_plan):
    value, parts = jerk_loss(straight_plan(40, 10.0), ego(10.0))
    assert float(value) == pytest.approx(0.0, abs=1e-18) and float(parts["max_abs"]) < 1e-9
    accelerating, _ = jerk_loss(straight_plan(40, 5.0, accel=2.0), ego(5.0, 2.0))
    assert float(accelerating) == pytest.approx(0.0, abs=1e-18)


def test_jerk_counts_the_step_from_the_current_state(straight_plan):
    # The plan accelerates at 1 m/s^2 but the ego is not accelerating now: accel goes 0 -> 1 over one
    # step, a central-difference jerk of 1 / (2 dt) = 5 m/s^3 at the first step and none after.
    steps = 10
    plan = straight_plan(steps, 3.0, accel=1.0)
    value, parts = jerk_loss(plan, ego(3.0, 0.0))
    assert float(parts["max_abs"]) == pytest.approx(5.0)
    assert float(value) == pytest.approx(25.0 / steps)
    hinge, _ = jerk_loss(plan, ego(3.0, 0.0), mode="hinge")
    assert float(hinge) == pytest.approx((5.0 - Limits().max_abs_lon_jerk) ** 2 / steps)
    assert float(jerk_loss(plan, ego(3.0, 0.0), mode="hinge", max_abs_jerk=5.5)[0]) == 0.0
    # Starting from the state the plan continues has no jerk at all.
    assert float(jerk_loss(plan, ego(3.0, 1.0))[0]) == pytest.approx(0.0, abs=1e-18)


def test_curvature_of_a_circle():
    radius, speed = 20.0, 10.0
    value, parts = curvature_loss(circle(radius, speed, 30), ego(speed))
    assert float(parts["max_abs"]) == pytest.approx(1.0 / radius, rel=1e-3)
    assert float(value) == pytest.approx(1.0 / radius**2, rel=2e-3)
    # Well inside the steering limit: the hinge is zero.
    assert float(curvature_loss(circle(radius, speed, 30), ego(speed), mode="hinge")[0]) == 0.0


def test_curvature_hinge_above_kappa_max():
    kappa_max = VehicleParams().kappa_max
    assert kappa_max == pytest.approx(math.tan(math.pi / 3) / 3.089)
    value, parts = curvature_loss(circle(1.0, 2.0, 20), ego(2.0), mode="hinge")
    kappa = float(parts["max_abs"])
    assert kappa == pytest.approx(1.0, rel=1e-2)
    assert float(value) == pytest.approx((kappa - kappa_max) ** 2, rel=1e-6)


def zigzag_plan(steps: int = 30) -> torch.Tensor:
    """Straight along +x at about 10 m/s with alternating step lengths and a lateral wiggle."""
    k = torch.arange(steps, dtype=torch.float64)
    dx = 1.0 + 0.15 * (-1.0) ** k
    x = torch.cumsum(dx, dim=0)
    y = 0.2 * torch.sin(0.9 * k)
    yaw = torch.atan2(torch.diff(y, prepend=y.new_zeros(1)), dx)
    return torch.stack((x, y, yaw), dim=-1)[None]


def descend(plan: torch.Tensor, loss, steps: int = 40, lr: float = 0.01) -> torch.Tensor:
    plan = plan.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([plan], lr=lr)
    for _ in range(steps):
        optimizer.zero_grad()
        loss(plan).backward()
        optimizer.step()
    return plan.detach()


@pytest.mark.parametrize("mode", ["squared", "hinge"])
def test_jerk_term_lowers_jerk(mode):
    plan = zigzag_plan()
    state = ego(10.0)
    before = trajectory_derivatives(plan, DT, start=torch.tensor([0, 0, 0, 10.0, 0], dtype=torch.float64)).jerk_lon
    after_plan = descend(plan, lambda p: jerk_loss(p, state, mode=mode)[0])
    after = trajectory_derivatives(after_plan, DT, start=torch.tensor([0, 0, 0, 10.0, 0], dtype=torch.float64)).jerk_lon
    assert float(after.abs().max()) < 0.7 * float(before.abs().max())
    assert float(after.square().mean()) < 0.5 * float(before.square().mean())


@pytest.mark.parametrize("mode", ["squared", "hinge"])
def test_curvature_term_lowers_max_curvature(mode):
    plan = zigzag_plan()
    state = ego(10.0)
    # Tighten the limit so the hinge is active on this gentle wiggle.
    kappa_max = 0.02
    _, before = curvature_loss(plan, state)
    after_plan = descend(plan, lambda p: curvature_loss(p, state, mode=mode, kappa_max=kappa_max)[0])
    _, after = curvature_loss(after_plan, state)
    assert float(before["max_abs"]) > 2 * kappa_max
    assert float(after["max_abs"]) < 0.7 * float(before["max_abs"])


def test_gradients_are_finite_at_standstill():
    plan = torch.zeros(2, 10, 3, dtype=torch.float64, requires_grad=True)
    state = ego(0.0, batch=2)
    total = jerk_loss(plan, state)[0] + curvature_loss(plan, state)[0]
    total.backward()
    assert float(total.detach()) == 0.0 and torch.isfinite(plan.grad).all()


def test_bad_inputs_name_the_field(straight_plan):
    plan = straight_plan(5, 1.0, batch=2)
    with pytest.raises(ValueError, match="ego_state"):
        jerk_loss(plan, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="plan must"):
        curvature_loss(plan[..., :2], torch.zeros(2, 4))
    with pytest.raises(ValueError, match="mode"):
        curvature_loss(plan, torch.zeros(2, 4, dtype=torch.float64), mode="cubic")
