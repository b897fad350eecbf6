"""Limit violations of a plan as every metric measures them: from its poses, with boxplan.kinematics
(the families and their bounds: `boxplan.kinematics.limits`)."""

from __future__ import annotations

import numpy as np

from boxplan.kinematics import Derivatives, trajectory_derivatives
from boxplan.kinematics.limits import LIMIT_FAMILIES, limit_excess
from boxplan.kinematics.params import Limits, VehicleParams

MEASURED_FAMILIES: tuple[str, ...] = LIMIT_FAMILIES
"""Families reported in RefinedTrajectory.violations."""


def measured_derivatives(poses: np.ndarray, ego_state: np.ndarray, dt: float, params: VehicleParams) -> Derivatives:
    """The signals every metric reads from poses [B, T, 3] at dt..T*dt, from ego_state [B, 5] at t0."""
    return trajectory_derivatives(poses, dt, params.wheelbase, start=ego_state)


def violations_of(
    d: Derivatives, params: VehicleParams, limits: Limits, hard_braking: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Family -> [B] the largest excess of the signals d ([B, T] each) over each limit (0 when held);
    hard_braking [B] bool: the plans held to the hard braking bounds."""
    excess = limit_excess(d, params, limits, LIMIT_FAMILIES, hard_braking)
    return {name: e.max(axis=-1) for name, e in excess.items()}


def measured_violations(
    poses: np.ndarray, ego_state: np.ndarray, dt: float, params: VehicleParams, limits: Limits,
    hard_braking: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Largest excess over each limit per plan (0 when held).

    poses: [B, T, 3] (x, y, yaw) at dt..T*dt; ego_state: [B, 5] at t0 (the derivatives' start);
    hard_braking: optional [B] bool, the plans held to the hard braking bounds.
    Returns family -> [B] in the limit's unit (m/s, m/s^2, m/s^3, 1/m, rad/s).
    """
    return violations_of(measured_derivatives(poses, ego_state, dt, params), params, limits, hard_braking)
