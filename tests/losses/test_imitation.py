"""Imitation L1: known answers, yaw wrapping, availability mask, time decay, ADE/FDE."""

from __future__ import annotations

import math

import pytest
import torch

from boxplan.losses.imitation import imitation_loss


def poses(*rows: tuple[float, float, float]) -> torch.Tensor:
    return torch.tensor([rows], dtype=torch.float64)  # [1, T, 3]


def all_steps(plan: torch.Tensor) -> torch.Tensor:
    return torch.ones(plan.shape[:2], dtype=torch.bool)


def test_yaw_difference_is_wrapped():
    plan = poses((1.0, 2.0, -math.pi + 0.1))
    target = poses((1.0, 2.0, math.pi - 0.1))
    value, parts = imitation_loss(plan, target, all_steps(plan))
    assert float(value) == pytest.approx(0.2)
    assert float(parts["yaw"]) == pytest.approx(0.2) and float(parts["xy"]) == 0.0


def test_yaw_gradient_across_the_cut_points_toward_the_target():
    plan = poses((0.0, 0.0, -math.pi + 0.1)).requires_grad_(True)
    target = poses((0.0, 0.0, math.pi - 0.1))
    value, _ = imitation_loss(plan, target, all_steps(plan))
    value.backward()
    # Lowering the plan's yaw (toward -pi, i.e. toward pi - 0.1 the short way) lowers the loss.
    assert float(plan.grad[0, 0, 2]) == pytest.approx(1.0)


def test_known_weighted_l1():
    plan = poses((1.0, -2.0, 0.5), (0.0, 0.0, 0.0))
    target = poses((0.0, 0.0, 0.0), (3.0, 4.0, -0.5))
    # Step errors: |dx| + |dy| = 3 and 7, |dyaw| = 0.5 and 0.5.
    value, parts = imitation_loss(plan, target, all_steps(plan), xy_weight=0.5, yaw_weight=2.0)
    assert float(parts["xy"]) == pytest.approx(5.0)
    assert float(parts["yaw"]) == pytest.approx(0.5)
    assert float(value) == pytest.approx(0.5 * 5.0 + 2.0 * 0.5)
    assert float(parts["ade"]) == pytest.approx((math.hypot(1, 2) + 5.0) / 2)
    assert float(parts["fde"]) == pytest.approx(5.0)


def test_unavailable_steps_are_ignored():
    plan = poses((1.0, 0.0, 0.0), (100.0, -50.0, 3.0), (0.0, 2.0, 0.0))
    target = torch.zeros_like(plan)
    mask = torch.tensor([[True, False, True]])
    value, parts = imitation_loss(plan, target, mask)
    assert float(value) == pytest.approx((1.0 + 2.0) / 2)
    assert float(parts["fde"]) == pytest.approx(2.0)
    # The masked step gets no gradient.
    plan.requires_grad_(True)
    imitation_loss(plan, target, mask)[0].backward()
    assert torch.equal(plan.grad[0, 1], torch.zeros(3, dtype=torch.float64))


def test_fde_uses_each_samples_last_available_step_and_skips_empty_samples():
    plan = torch.zeros(3, 3, 3, dtype=torch.float64)
    plan[0, 1, 0] = 3.0  # sample 0: last available step is 1, error 3
    plan[1, 2, 1] = 4.0  # sample 1: last step 2, error 4
    plan[2] = 9.0  # sample 2: nothing available
    mask = torch.tensor([[True, True, False], [True, True, True], [False, False, False]])
    value, parts = imitation_loss(plan, torch.zeros_like(plan), mask)
    assert float(parts["fde"]) == pytest.approx(3.5)
    assert float(value) == pytest.approx((3.0 + 4.0) / 5)


def test_time_decay_weights_early_steps_more():
    plan = poses((1.0, 0.0, 0.0), (4.0, 0.0, 0.0))
    target = torch.zeros_like(plan)
    dt = 0.1
    decay = math.log(2.0) / dt  # weights exp(-decay * t): 1/2 at t = dt, 1/4 at t = 2 dt
    value, _ = imitation_loss(plan, target, all_steps(plan), time_decay=decay, dt=dt)
    assert float(value) == pytest.approx((0.5 * 1.0 + 0.25 * 4.0) / 0.75)
    plain, _ = imitation_loss(plan, target, all_steps(plan))
    assert float(plain) == pytest.approx(2.5)


def test_no_available_step_gives_zero_and_finite_gradient():
    plan = torch.ones(2, 3, 3, dtype=torch.float64, requires_grad=True)
    value, _ = imitation_loss(plan, torch.zeros_like(plan), torch.zeros(2, 3, dtype=torch.bool))
    value.backward()
    assert float(value.detach()) == 0.0 and torch.isfinite(plan.grad).all()


def test_bad_shapes_name_the_field():
    plan = torch.zeros(2, 4, 3)
    with pytest.raises(ValueError, match="target must"):
        imitation_loss(plan, torch.zeros(2, 5, 3), torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="target_mask"):
        imitation_loss(plan, torch.zeros(2, 4, 3), torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="time_decay"):
        imitation_loss(plan, torch.zeros(2, 4, 3), torch.ones(2, 4, dtype=torch.bool), time_decay=-1.0)
