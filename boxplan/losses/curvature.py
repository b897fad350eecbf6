"""Curvature: path curvature of the plan against the steering limit kappa_max = tan(delta_max) / wheelbase."""

from __future__ import annotations

import torch
from torch import Tensor

from boxplan.kinematics.derivatives import Derivatives
from boxplan.kinematics.params import VehicleParams
from boxplan.losses.common import Mode, check_plan, magnitude_penalty, plan_derivatives


def curvature_loss(
    plan: Tensor,
    ego_state: Tensor,
    dt: float = 0.1,
    mode: Mode = "squared",
    kappa_max: float = VehicleParams().kappa_max,
    wheelbase: float = VehicleParams().wheelbase,
    derivatives: Derivatives | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Penalty on the path curvature (1/m) of the planned centre poses.

    plan: [B, T, 3] centre poses at steps dt..T*dt; ego_state: [B, 4] at t0 (the start state of
    `trajectory_derivatives`, so the first step's heading change counts). Curvature is yaw rate over
    speed, regularised at standstill (see boxplan.kinematics.derivatives).
    mode 'squared': mean over B*T of curvature^2; 'hinge': mean of relu(|curvature| - kappa_max)^2
    with kappa_max = tan(max_steering_angle) / wheelbase (VehicleParams.kappa_max, 0.561 1/m).
    derivatives: the plan's `plan_derivatives`, when the caller already has them (PlanningLoss shares
    one computation between the jerk and curvature terms).
    Returns (value scalar, parts) with parts (detached) rms and max_abs (1/m).
    """
    check_plan(plan)
    kappa = (derivatives or plan_derivatives(plan, ego_state, dt, wheelbase)).curvature  # [B, T]
    value = magnitude_penalty(kappa, mode, kappa_max)
    with torch.no_grad():
        parts = {"rms": kappa.square().mean().sqrt(), "max_abs": kappa.abs().amax()}
    return value, parts
