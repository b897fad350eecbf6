"""Logged motion measured the way nuPlan measures it: pose jitter filtered before it is differentiated.

A logged ego track comes from a localisation system whose poses jitter by centimetres, and at 10 Hz the
second difference of a 2 cm jitter is 4 m/s^2: differentiated as they are, logged poses show
accelerations of tens to hundreds of m/s^2 that nobody drove. nuPlan never differentiates raw logged
poses: its logs carry velocities and accelerations from the vehicle's own state estimate, and its comfort
metrics then Savitzky-Golay filter them. boxplan's logs carry poses only, so `measured_poses` applies the
same family of filter one step earlier: a Savitzky-Golay fit of x, y and the unwrapped heading over
`MEASURED_WINDOW` steps, the widest window the devkit's comfort metrics use (their jerk filter, window
15, poly 2). Speed, acceleration, jerk and curvature are then measured on the filtered poses by the one
definition of each (`boxplan.kinematics.trajectory_derivatives`).

Use it for motion that was measured (logged ego tracks, the logged expert's plans), never for motion a
planner or a simulator produced: their poses carry no sensor noise, and filtering them would hide what
they really did.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from boxplan.kinematics import wrap_angle

MEASURED_WINDOW = 15
"""Steps of the Savitzky-Golay fit (1.5 s at 10 Hz)."""
MEASURED_POLY = 2
"""Its polynomial order."""


def measured_poses(poses: np.ndarray) -> np.ndarray:
    """Logged poses [..., T, 3] (x, y, yaw) with their jitter filtered, same shape.

    The window is capped at the series length (odd, as the filter needs); a series too short for a
    quadratic fit (T < 3) comes back unchanged.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim < 2 or poses.shape[-1] != 3:
        raise ValueError(f"poses must have shape [..., T, 3], got {poses.shape}")
    window = _window(poses.shape[-2])
    if window <= MEASURED_POLY:
        return poses.copy()
    out = np.empty_like(poses)
    for j in range(2):
        out[..., j] = savgol_filter(poses[..., j], window, MEASURED_POLY, axis=-1, mode="interp")
    yaw = savgol_filter(np.unwrap(poses[..., 2], axis=-1), window, MEASURED_POLY, axis=-1, mode="interp")
    out[..., 2] = wrap_angle(yaw)
    return out


def measured_track(track: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """A logged track [L, 5] (x, y, yaw, vx, vy) with its jitter filtered: every run of consecutive
    valid steps [L] on its own (a gap is not bridged), velocities from the filter's first derivative.
    Invalid steps are returned as they were."""
    track = np.asarray(track, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if track.ndim != 2 or track.shape[1] != 5 or valid.shape != track.shape[:1]:
        raise ValueError(f"track must be [L, 5] with valid [L], got {track.shape} and {valid.shape}")
    out = track.copy()
    for start, stop in _runs(valid):
        out[start:stop, :3] = measured_poses(track[start:stop, :3])
        window = _window(stop - start)
        if window > MEASURED_POLY:
            out[start:stop, 3:5] = savgol_filter(
                track[start:stop, :2], window, MEASURED_POLY, deriv=1, delta=dt, axis=0, mode="interp"
            )
    return out


def _window(steps: int) -> int:
    """The filter's window for a series of `steps`: MEASURED_WINDOW capped at the longest odd length."""
    return min(MEASURED_WINDOW, steps if steps % 2 else steps - 1)


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in `valid` [L]."""
    edges = np.diff(np.concatenate(([0], valid.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))
