"""Pieces shared by the smoothness terms: the ego's start state and the squared / hinge penalty."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from boxplan.kinematics.derivatives import Derivatives, trajectory_derivatives

Mode = Literal["squared", "hinge"]
MODES = ("squared", "hinge")


def check_plan(plan: Tensor) -> None:
    """Raise a clear error unless plan is [B, T, 3]."""
    if plan.ndim != 3 or plan.shape[-1] != 3:
        raise ValueError(f"plan must have shape [B, T, 3] (x, y, yaw), got {tuple(plan.shape)}")


def start_state(ego_state: Tensor, plan: Tensor) -> Tensor:
    """The ego at t0 as `trajectory_derivatives`' start: (0, 0, 0, speed, lon_accel).  [B, 4] -> [B, 5].

    ego_state: [B, 4] (speed, lon accel, yaw rate, curvature) at t0; the plan's frame puts the ego at
    the origin facing +x at t0.
    """
    b = plan.shape[0]
    if tuple(ego_state.shape) != (b, 4):
        raise ValueError(
            f"ego_state must have shape [B, 4] = [{b}, 4] (speed, lon accel, yaw rate, curvature), "
            f"got {tuple(ego_state.shape)}"
        )
    zeros = plan.new_zeros((b, 3))
    return torch.cat((zeros, ego_state[:, :2].to(plan.dtype)), dim=-1)


def plan_derivatives(plan: Tensor, ego_state: Tensor, dt: float, wheelbase: float) -> Derivatives:
    """The plan's derivatives from the current ego state (so its first step counts).  [B, T, 3] -> [B, T]."""
    return trajectory_derivatives(plan, dt, wheelbase, start=start_state(ego_state, plan))


def magnitude_penalty(x: Tensor, mode: Mode, bound: float) -> Tensor:
    """Mean penalty on the magnitude of x (any shape) -> scalar.

    'squared': mean(x^2); 'hinge': mean(relu(|x| - bound)^2), zero inside the bound and smooth at it.
    """
    if mode == "squared":
        return (x * x).mean()
    if mode == "hinge":
        excess = torch.relu(x.abs() - bound)
        return (excess * excess).mean()
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
