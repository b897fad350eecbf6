"""Jerk: longitudinal jerk of the plan, including the step from the current ego state."""

from __future__ import annotations

import torch
from torch import Tensor

from boxplan.kinematics.derivatives import Derivatives
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.losses.common import Mode, check_plan, magnitude_penalty, plan_derivatives


def jerk_loss(
    plan: Tensor,
    ego_state: Tensor,
    dt: float = 0.1,
    mode: Mode = "squared",
    max_abs_jerk: float = Limits().max_abs_lon_jerk,
    wheelbase: float = VehicleParams().wheelbase,
    derivatives: Derivatives | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Penalty on the longitudinal jerk (m/s^3) of the planned centre poses.

    plan: [B, T, 3] centre poses at steps dt..T*dt; ego_state: [B, 4] (speed, lon accel, ...) at t0,
    with the ego at the origin facing +x. Jerk comes from `trajectory_derivatives` with that start
    state, so a plan that jumps away from the current speed or acceleration is penalised.
    mode 'squared': mean over B*T of jerk^2; 'hinge': mean of relu(|jerk| - max_abs_jerk)^2
    (zero for plans within the comfort bound, nuPlan's 4.13 m/s^3 by default).
    derivatives: the plan's `plan_derivatives`, when the caller already has them (PlanningLoss shares
    one computation between the jerk and curvature terms).
    Returns (value scalar, parts) with parts (detached) rms and max_abs (m/s^3).
    """
    check_plan(plan)
    jerk = (derivatives or plan_derivatives(plan, ego_state, dt, wheelbase)).jerk_lon  # [B, T]
    value = magnitude_penalty(jerk, mode, max_abs_jerk)
    with torch.no_grad():
        parts = {"rms": jerk.square().mean().sqrt(), "max_abs": jerk.abs().amax()}
    return value, parts
