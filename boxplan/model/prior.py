"""Kinematic priors: the rollout a plan is a residual to (ModelConfig.prior).

From the ego state at t0 (Batch.ego_state: speed, longitudinal acceleration, ...) the ego goes straight
on along its heading, x = s(t), y = 0, yaw = 0 in the ego frame. The network then predicts only how the
expert departs from that rollout, which starts every plan at the ego's own speed (an untrained network
with a zero head drives on instead of stopping at the origin).
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_PRIOR_ACCEL = 3.0
"""|m/s^2| the constant-acceleration prior uses at most: the history's fitted acceleration is noisy, and
8 s magnify it (64 m per m/s^2 of error)."""


def kinematic_prior(ego_state: Tensor, horizon: int, dt: float, kind: str) -> Tensor:
    """ego_state [B, >= 2] (speed m/s, acceleration m/s^2, ...) -> rollout [B, T, 3] (x, y, yaw) at
    steps dt..T*dt. kind: "none" (zeros), "constant_velocity" or "constant_acceleration" (the speed
    changes at the state's acceleration, clipped to MAX_PRIOR_ACCEL, and stops at 0: no reversing)."""
    b = ego_state.shape[0]
    out = ego_state.new_zeros(b, horizon, 3)
    if kind == "none":
        return out
    t = torch.arange(1, horizon + 1, dtype=ego_state.dtype, device=ego_state.device) * dt  # [T]
    speed = ego_state[:, :1].clamp(min=0.0)  # [B, 1]
    if kind == "constant_velocity":
        out[..., 0] = speed * t
        return out
    if kind != "constant_acceleration":
        raise ValueError(f"unknown prior {kind!r}")
    accel = ego_state[:, 1:2].clamp(-MAX_PRIOR_ACCEL, MAX_PRIOR_ACCEL)
    braking = accel < 0
    t_stop = torch.where(braking, speed / (-accel).clamp(min=1e-9), torch.full_like(speed, float("inf")))
    te = torch.minimum(t[None, :], t_stop)  # time moved, [B, T]
    out[..., 0] = speed * te + 0.5 * accel * te**2
    return out
