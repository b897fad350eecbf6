"""The refiner's last resort: the raw plan passed through a forward kinematic clamp.

Used only when the QP fails twice. A bicycle model (boxplan.kinematics.bicycle, rear axle) starts at
the ego state and chases the raw plan step by step with commands clipped to the limits: speed toward
the raw plan's speed with the acceleration and jerk bounds, heading toward the raw plan's heading with
the curvature, yaw-rate and steering-rate bounds. The result is drivable by construction (up to the
model's Euler steps), though it may leave the raw plan where the raw plan is not drivable.
"""

from __future__ import annotations

import numpy as np

from boxplan.kinematics import (
    center_from_rear_axle,
    rear_axle_from_center,
    trajectory_derivatives,
    wrap_angle,
)
from boxplan.kinematics.bicycle import step
from boxplan.kinematics.params import Limits, VehicleParams


def kinematic_clamp(
    raw: np.ndarray, ego_state: np.ndarray, dt: float, params: VehicleParams, limits: Limits, heading_gain: float = 0.5
) -> np.ndarray:
    """Clamp raw plans to the limits by forward simulation.

    raw: [B, T, 3] (x, y, yaw) centre poses at dt..T*dt; ego_state: [B, 5] (x, y, yaw, speed,
    lon_accel) at t0. heading_gain: fraction of the heading error corrected per step.
    Returns centre poses [B, T, 3].
    """
    import torch

    B, T, _ = raw.shape
    want = trajectory_derivatives(raw, dt, params.wheelbase, start=ego_state)
    v_want = np.clip(want.speed, 0.0, limits.max_speed)
    rear_raw = rear_axle_from_center(raw, params)
    ego_pose = rear_axle_from_center(ego_state[:, :3], params)
    state = np.zeros((B, 6))
    state[:, 0:3] = ego_pose
    state[:, 3] = np.clip(ego_state[:, 3], 0.0, limits.max_speed)
    state[:, 5] = np.clip(ego_state[:, 4], limits.min_lon_accel, limits.max_lon_accel)
    out = np.zeros((B, T, 3))
    k_max = params.kappa_max
    for k in range(T):
        v = state[:, 3]
        accel = np.clip((v_want[:, k] - v) / dt, limits.min_lon_accel, limits.max_lon_accel)
        jerk_step = limits.max_abs_lon_jerk * dt
        accel = np.clip(accel, state[:, 5] - jerk_step, state[:, 5] + jerk_step)
        # Heading toward the raw plan's, bounded by curvature and yaw rate at the current speed.
        err = wrap_angle(torch.from_numpy(rear_raw[:, k, 2] - state[:, 2])).numpy()
        v_mid = np.maximum(v + 0.5 * accel * dt, 0.0)
        yaw_rate = heading_gain * err / dt + want.yaw_rate[:, k]
        # yaw rate = v * curvature, so a lateral-acceleration bound is a yaw-rate bound a_lat / v
        rate_cap = np.minimum(limits.max_abs_yaw_rate, limits.max_abs_lat_accel / np.maximum(v_mid, 0.1))
        yaw_rate = np.clip(yaw_rate, -rate_cap, rate_cap)
        kappa = np.clip(yaw_rate / np.maximum(v_mid, 0.5), -k_max, k_max)
        steer_target = np.arctan(params.wheelbase * kappa)
        rate = np.clip((steer_target - state[:, 4]) / dt, -limits.max_steering_rate, limits.max_steering_rate)
        state = step(state, np.stack((accel, rate), axis=-1), dt, params)
        state[:, 3] = np.clip(state[:, 3], 0.0, limits.max_speed)
        out[:, k] = state[:, 0:3]
    out = center_from_rear_axle(out, params)
    out[..., 2] = np.angle(np.exp(1j * out[..., 2]))
    if not np.all(np.isfinite(out)):  # cannot happen for finite input; never hand back NaN
        out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    return out
