"""ego_is_comfortable: nuPlan's six comfort signals, Savitzky-Golay filtered, against strict bounds.

| signal | from | filter | bound |
|---|---|---|---|
| longitudinal acceleration | `accel_lon` | SG smoothing, window 8, poly 2 | -4.05 < a < 2.40 |
| lateral acceleration | `accel_lat` | same smoothing | abs < 4.89 |
| longitudinal jerk | smoothed longitudinal acceleration | SG 1st derivative, window 15, poly 2 | abs < 4.13 |
| jerk magnitude | smoothed hypot(accel_lon, accel_lat) | SG 1st derivative, window 15, poly 2 | abs < 8.37 |
| yaw rate | unwrapped heading | SG 1st derivative, window 5, poly 2 | abs < 0.95 |
| yaw acceleration | unwrapped heading | SG 2nd derivative, window 5, poly 3 | abs < 1.93 |

The raw accelerations come from `boxplan.kinematics.trajectory_derivatives` (the one definition of
speed and acceleration); the filtering on top is the devkit's own procedure: `scipy.signal.savgol_filter`
with delta = dt, mode 'interp', each window capped at the series length (`min(window, T)`, exactly as
the devkit does: scipy accepts the even window 8, whose fit is centred half a step late inside the
series), results rounded to 8 decimals as the devkit rounds them. Bounds come from `Limits`.

Difference from the devkit: its lateral acceleration is the simulated centre acceleration y of the
kinematic bicycle state, which is always zero there, so its lateral check never fails. Here lateral
acceleration is speed^2 * curvature (the kinematics module's `accel_lat`), so fast cornering fails.
The devkit's acceleration magnitude is also taken at the rear axle; here it is at the centre pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from boxplan.eval.metrics._inputs import check_dt, poses_batch, series_batch
from boxplan.kinematics import Limits, VehicleParams, trajectory_derivatives

ACCEL_WINDOW, ACCEL_POLY = 8, 2
JERK_WINDOW, JERK_POLY = 15, 2
YAW_RATE_WINDOW, YAW_RATE_POLY = 5, 2
YAW_ACCEL_WINDOW, YAW_ACCEL_POLY = 5, 3
MIN_STEPS = YAW_ACCEL_POLY + 1
DECIMALS = 8


@dataclass
class BoundCheck:
    """One filtered signal against its open interval (lower, upper).

    values: [B, T] the filtered signal per step. within: [B, T] lower < value < upper.
    passed: [B] within at every step.
    """

    values: np.ndarray
    lower: float
    upper: float
    within: np.ndarray
    passed: np.ndarray

    @classmethod
    def of(cls, values: np.ndarray, lower: float, upper: float) -> BoundCheck:
        within = (values > lower) & (values < upper)
        return cls(values, lower, upper, within, within.all(axis=-1))


@dataclass
class ComfortResult:
    """ego_is_comfortable for B trajectories: the six checks, their conjunction and the score.

    comfortable: [B] bool, every check passed; score: [B] 1.0 or 0.0; within: [B, T] all six
    signals within their bounds at that step.
    """

    lon_accel: BoundCheck
    lat_accel: BoundCheck
    lon_jerk: BoundCheck
    jerk: BoundCheck
    yaw_rate: BoundCheck
    yaw_accel: BoundCheck
    comfortable: np.ndarray
    score: np.ndarray
    within: np.ndarray

    @property
    def checks(self) -> dict[str, BoundCheck]:
        return {
            "lon_accel": self.lon_accel,
            "lat_accel": self.lat_accel,
            "lon_jerk": self.lon_jerk,
            "jerk": self.jerk,
            "yaw_rate": self.yaw_rate,
            "yaw_accel": self.yaw_accel,
        }


def savgol(x: np.ndarray, window: int, poly: int, dt: float, deriv: int = 0) -> np.ndarray:
    """The devkit's Savitzky-Golay step along the last axis: window capped at the length, delta = dt,
    rounded to 8 decimals.  [..., T] -> [..., T]."""
    window = min(window, x.shape[-1])
    if poly >= window:
        raise ValueError(f"Savitzky-Golay poly order {poly} needs more than {window} steps (series too short)")
    out = savgol_filter(x, window_length=window, polyorder=poly, deriv=deriv, delta=dt, axis=-1, mode="interp")
    return np.round(out, DECIMALS)


def comfort_from_signals(
    accel_lon: np.ndarray,
    accel_lat: np.ndarray,
    heading: np.ndarray,
    dt: float,
    limits: Limits | None = None,
) -> ComfortResult:
    """The six checks from raw per-step signals (e.g. a simulator's own accelerations).

    accel_lon, accel_lat: [B, T] m/s^2 (unfiltered); heading: [B, T] rad (wrapped or not); dt: s.
    """
    dt = check_dt(dt)
    heading = np.asarray(heading, dtype=np.float64)
    if heading.ndim == 1:
        heading = heading[None]
    if heading.ndim != 2 or heading.shape[1] < MIN_STEPS:
        raise ValueError(f"heading must have shape [B, T] with T >= {MIN_STEPS}, got {np.shape(heading)}")
    shape = heading.shape
    lon = series_batch(accel_lon, shape, "accel_lon")
    lat = series_batch(accel_lat, shape, "accel_lat")
    limits = limits or Limits()
    lon_s = savgol(lon, ACCEL_WINDOW, ACCEL_POLY, dt)
    lat_s = savgol(lat, ACCEL_WINDOW, ACCEL_POLY, dt)
    mag_s = savgol(np.hypot(lon, lat), ACCEL_WINDOW, ACCEL_POLY, dt)
    yaw = np.unwrap(heading, axis=-1)
    checks = dict(
        lon_accel=BoundCheck.of(lon_s, limits.min_lon_accel, limits.max_lon_accel),
        lat_accel=BoundCheck.of(lat_s, -limits.max_abs_lat_accel, limits.max_abs_lat_accel),
        lon_jerk=BoundCheck.of(
            savgol(lon_s, JERK_WINDOW, JERK_POLY, dt, deriv=1), -limits.max_abs_lon_jerk, limits.max_abs_lon_jerk
        ),
        jerk=BoundCheck.of(savgol(mag_s, JERK_WINDOW, JERK_POLY, dt, deriv=1), -limits.max_abs_jerk, limits.max_abs_jerk),
        yaw_rate=BoundCheck.of(
            savgol(yaw, YAW_RATE_WINDOW, YAW_RATE_POLY, dt, deriv=1), -limits.max_abs_yaw_rate, limits.max_abs_yaw_rate
        ),
        yaw_accel=BoundCheck.of(
            savgol(yaw, YAW_ACCEL_WINDOW, YAW_ACCEL_POLY, dt, deriv=2),
            -limits.max_abs_yaw_accel,
            limits.max_abs_yaw_accel,
        ),
    )
    comfortable = np.logical_and.reduce([c.passed for c in checks.values()])
    within = np.logical_and.reduce([c.within for c in checks.values()])
    return ComfortResult(**checks, comfortable=comfortable, score=comfortable.astype(np.float64), within=within)


def ego_is_comfortable(
    poses: np.ndarray,
    dt: float,
    *,
    start: np.ndarray | None = None,
    limits: Limits | None = None,
    params: VehicleParams | None = None,
) -> ComfortResult:
    """ego_is_comfortable for centre poses [B, T, 3] (or [T, 3]) at step dt.

    start: optional [B, 5] (x, y, yaw, speed, lon_accel) one step before poses[:, 0] (see
    `trajectory_derivatives`). T >= 4.
    """
    dt = check_dt(dt)
    poses = poses_batch(poses, "poses", MIN_STEPS)
    params = params or VehicleParams()
    d = trajectory_derivatives(poses, dt, params.wheelbase, start=None if start is None else np.asarray(start, float))
    return comfort_from_signals(d.accel_lon, d.accel_lat, poses[..., 2], dt, limits)
