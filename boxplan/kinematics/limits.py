"""The kinematic limits a plan must hold, declared once: each family's signal (a `Derivatives` field)
and its bounds from `VehicleParams` and `Limits`, and the excess of a plan's signals over them.

The refiner's measured violations (`boxplan.refine.violations`) and the feasibility metric
(`boxplan.eval.metrics.feasibility`) both measure with `limit_excess`, so the two speak of the same
families with the same semantics. Speed is bounded in magnitude (|v| <= max_speed): the limit is the
vehicle's, and reversing slowly is within it (the refiner's QP plans forward only, a modelling choice
of its own, not a limit).
"""

from __future__ import annotations

import numpy as np

from boxplan.kinematics.derivatives import Derivatives
from boxplan.kinematics.params import Limits, VehicleParams

LIMIT_FAMILIES: tuple[str, ...] = ("speed", "accel_lon", "jerk_lon", "accel_lat", "curvature", "yaw_rate", "steering_rate")
"""The limit families, each named as the `Derivatives` signal it bounds."""


def limit_bounds(params: VehicleParams, limits: Limits) -> dict[str, tuple[float, float]]:
    """Family -> (low, high), inclusive, in the signal's unit (m/s, m/s^2, m/s^3, 1/m, rad/s).

    Speed's bounds apply to |v|; curvature's are the steering lock's (`VehicleParams.kappa_max`).
    """
    return {
        "speed": (0.0, limits.max_speed),
        "accel_lon": (limits.min_lon_accel, limits.max_lon_accel),
        "jerk_lon": (-limits.max_abs_lon_jerk, limits.max_abs_lon_jerk),
        "accel_lat": (-limits.max_abs_lat_accel, limits.max_abs_lat_accel),
        "curvature": (-params.kappa_max, params.kappa_max),
        "yaw_rate": (-limits.max_abs_yaw_rate, limits.max_abs_yaw_rate),
        "steering_rate": (-limits.max_steering_rate, limits.max_steering_rate),
    }


def limit_excess(
    d: Derivatives, params: VehicleParams, limits: Limits, families: tuple[str, ...] = LIMIT_FAMILIES,
    hard_braking: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Family -> per-step excess [..., T] (>= 0, 0 where held) of the numpy signals `d` over the bounds.

    hard_braking: optional [...] bool, the plans held to the hard braking bounds (`Limits.hard_braking`:
    their raw plans asked to brake harder than comfort allows); None: every plan to `limits`."""
    bounds = limit_bounds(params, limits)
    hard = limit_bounds(params, limits.hard_braking()) if hard_braking is not None else bounds
    out = {}
    for name in families:
        if name not in bounds:
            raise ValueError(f"unknown limit family {name!r}; expected one of {LIMIT_FAMILIES}")
        low, high = bounds[name]
        if hard[name] != bounds[name]:
            flag = np.asarray(hard_braking, dtype=bool)[..., None]
            low, high = np.where(flag, hard[name][0], low), np.where(flag, hard[name][1], high)
        value = np.asarray(getattr(d, name))
        if name == "speed":
            value = np.abs(value)
        out[name] = np.maximum(np.maximum(value - high, low - value), 0.0)
    return out
