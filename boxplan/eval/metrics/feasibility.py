"""Kinematic feasibility: every step's speed, acceleration, jerk, lateral acceleration, curvature and
steering rate against `Limits` and `VehicleParams` (unfiltered, unlike the comfort metrics).

Each violation is the amount by which a signal exceeds its limit at a step (0 where it is within):
speed |v| - max_speed; longitudinal acceleration above max_lon_accel or below min_lon_accel; |jerk|
- max_abs_lon_jerk; |speed^2 curvature| - max_abs_lat_accel; |curvature| - kappa_max (the tightest
turn the steering allows, tan(max_steering_angle) / wheelbase); |steering rate| - max_steering_rate.
Limits are inclusive: a signal exactly at its limit (within `tol`) is feasible. The families and
their bounds are declared in `boxplan.kinematics.limits`, which the refiner's measured violations use too;
plans flagged `hard_braking` are held to the vehicle's hard braking bounds instead of comfort's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import check_dt, poses_batch
from boxplan.kinematics import Derivatives, Limits, VehicleParams, trajectory_derivatives
from boxplan.kinematics.limits import limit_excess

SIGNALS = ("speed", "lon_accel", "lon_jerk", "lat_accel", "curvature", "steering_rate")
FAMILY_OF = dict(zip(SIGNALS, ("speed", "accel_lon", "jerk_lon", "accel_lat", "curvature", "steering_rate")))
"""Each signal's limit family (`boxplan.kinematics.limits`, which declares the bounds once)."""


@dataclass
class FeasibilityResult:
    """Per-step violations [B, T] (>= 0) per signal, and the verdict.

    feasible: [B, T] no violation at that step; passed: [B] feasible at every step; score: [B] 1.0 / 0.0;
    derivatives: the signals themselves ([B, T] each).
    """

    speed: np.ndarray
    lon_accel: np.ndarray
    lon_jerk: np.ndarray
    lat_accel: np.ndarray
    curvature: np.ndarray
    steering_rate: np.ndarray
    feasible: np.ndarray
    passed: np.ndarray
    score: np.ndarray
    derivatives: Derivatives

    @property
    def violations(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in SIGNALS}

    def max_violation(self) -> dict[str, np.ndarray]:
        """Signal name -> [B] the largest violation over the steps."""
        return {name: v.max(axis=-1) for name, v in self.violations.items()}


def feasibility_from_derivatives(
    d: Derivatives, params: VehicleParams | None = None, limits: Limits | None = None, tol: float = 1e-6,
    hard_braking: np.ndarray | None = None,
) -> FeasibilityResult:
    """Check already computed derivatives (numpy, fields [B, T]); hard_braking: optional [B] bool, the
    plans held to the vehicle's hard braking bounds instead of comfort's (`Limits.hard_braking`)."""
    params, limits = params or VehicleParams(), limits or Limits()
    excess = limit_excess(d.numpy(), params, limits, tuple(FAMILY_OF.values()), hard_braking)
    over = {signal: excess[family] for signal, family in FAMILY_OF.items()}
    feasible = np.logical_and.reduce([v <= tol for v in over.values()])
    passed = feasible.all(axis=-1)
    return FeasibilityResult(**over, feasible=feasible, passed=passed, score=passed.astype(np.float64), derivatives=d)


def kinematic_feasibility(
    poses: np.ndarray,
    dt: float,
    *,
    start: np.ndarray | None = None,
    params: VehicleParams | None = None,
    limits: Limits | None = None,
    tol: float = 1e-6,
    hard_braking: np.ndarray | None = None,
) -> FeasibilityResult:
    """Feasibility of centre poses [B, T, 3] (or [T, 3]) at step dt; start: optional [B, 5] state
    (x, y, yaw, speed, lon_accel) one step before the first pose, or [B, 6] with the path curvature
    there last (1/m, tan(steering) / wheelbase: the first step's steering rate then starts from the
    steering the car had, `trajectory_derivatives`). hard_braking: optional [B] bool, the plans that
    may brake down to the vehicle's hard bounds (the refiner's `RefinedTrajectory.hard_braking`);
    None holds every plan to the comfort bounds."""
    dt = check_dt(dt)
    poses = poses_batch(poses, "poses")
    params = params or VehicleParams()
    d = trajectory_derivatives(poses, dt, params.wheelbase, start=None if start is None else np.asarray(start, float))
    return feasibility_from_derivatives(d, params, limits, tol, hard_braking)
