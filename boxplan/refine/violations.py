"""Limit violations of a plan as every metric measures them: from its poses, with boxplan.kinematics."""

from __future__ import annotations

import numpy as np

from boxplan.kinematics import trajectory_derivatives
from boxplan.kinematics.params import Limits, VehicleParams

MEASURED_FAMILIES: tuple[str, ...] = (
    "speed",
    "accel_lon",
    "jerk_lon",
    "accel_lat",
    "curvature",
    "yaw_rate",
    "steering_rate",
)
"""Families reported in RefinedTrajectory.violations."""


def measured_violations(
    poses: np.ndarray, ego_state: np.ndarray, dt: float, params: VehicleParams, limits: Limits
) -> dict[str, np.ndarray]:
    """Largest excess over each limit per plan (0 when held).

    poses: [B, T, 3] (x, y, yaw) at dt..T*dt; ego_state: [B, 5] at t0 (the derivatives' start).
    Returns family -> [B] in the limit's unit (m/s, m/s^2, m/s^3, 1/m, rad/s).
    """
    d = trajectory_derivatives(poses, dt, params.wheelbase, start=ego_state)

    def excess(value: np.ndarray, low: float, high: float) -> np.ndarray:
        return np.maximum(np.maximum(value - high, low - value), 0.0).max(axis=-1)

    return {
        "speed": excess(d.speed, 0.0, limits.max_speed),
        "accel_lon": excess(d.accel_lon, limits.min_lon_accel, limits.max_lon_accel),
        "jerk_lon": excess(d.jerk_lon, -limits.max_abs_lon_jerk, limits.max_abs_lon_jerk),
        "accel_lat": excess(d.accel_lat, -limits.max_abs_lat_accel, limits.max_abs_lat_accel),
        "curvature": excess(d.curvature, -params.kappa_max, params.kappa_max),
        "yaw_rate": excess(d.yaw_rate, -limits.max_abs_yaw_rate, limits.max_abs_yaw_rate),
        "steering_rate": excess(d.steering_rate, -limits.max_steering_rate, limits.max_steering_rate),
    }
