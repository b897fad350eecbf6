"""Trajectory derivatives from poses at a fixed time step, written once in torch.

Used by the losses (differentiable, batched), the refiner (violation checks) and the metrics (numpy in,
numpy out). Pure vectorised torch: no Python loop over time steps.

Speed is each step's displacement projected on its mid-step heading, moved to the steps by averaging
(linear extrapolation at the ends); every other derivative is a central difference inside and the
second-order three-point formula at the ends. So constant acceleration is differentiated exactly at
every step, and a circle at constant speed shows no spurious acceleration or jerk at the ends. No
square roots (repeated points have finite gradients); curvature is yaw rate over speed with a small
regulariser, finite and differentiable at standstill.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Generic, TypeVar, cast

import numpy as np
import torch

from boxplan.kinematics.geometry import as_tensor, to_numpy, wrap_angle
from boxplan.kinematics.params import VehicleParams

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

DEFAULT_SPEED_EPS = 0.1
"""m/s. Curvature is yaw_rate * v / (v^2 + eps^2): exact to 1 % above 1 m/s, smoothly 0 at standstill."""


@dataclass
class Derivatives(Generic[ArrayT]):
    """Per-step kinematic signals, each [..., T] with the poses' leading dims (torch or numpy)."""

    speed: ArrayT
    """m/s, signed: displacement projected on the heading (negative when reversing)."""
    accel_lon: ArrayT
    """m/s^2, time derivative of the signed speed."""
    accel_lat: ArrayT
    """m/s^2, speed^2 * curvature (positive to the left)."""
    jerk_lon: ArrayT
    """m/s^3, time derivative of accel_lon."""
    yaw_rate: ArrayT
    """rad/s, from wrapped heading differences."""
    yaw_accel: ArrayT
    """rad/s^2."""
    curvature: ArrayT
    """1/m, yaw_rate * speed / (speed^2 + eps^2) (positive to the left)."""
    steering_angle: ArrayT
    """rad, atan(wheelbase * curvature): the kinematic-bicycle angle that would drive this path."""
    steering_rate: ArrayT
    """rad/s, time derivative of steering_angle."""

    def as_dict(self) -> dict[str, ArrayT]:
        """Field name -> values, in declaration order (for logging and reports)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def numpy(self) -> Derivatives[np.ndarray]:
        """Every field as numpy (detached, moved to the CPU)."""
        return Derivatives(**{k: v if isinstance(v, np.ndarray) else to_numpy(v) for k, v in self.as_dict().items()})


def curvature_of(yaw_rate: ArrayT, speed: ArrayT, speed_eps: float = DEFAULT_SPEED_EPS) -> ArrayT:
    """1/m, yaw_rate * speed / (speed^2 + eps^2): yaw rate over speed, finite and 0 at standstill
    (numpy or torch, any matching shapes)."""
    return yaw_rate * speed / (speed * speed + speed_eps * speed_eps)


def steering_of(curvature: ArrayT, wheelbase: float) -> ArrayT:
    """rad, atan(wheelbase * curvature): the kinematic-bicycle steering angle that drives a curvature
    (numpy or torch; a float gives a numpy float)."""
    if isinstance(curvature, torch.Tensor):
        return torch.atan(wheelbase * curvature)
    return np.arctan(wheelbase * np.asarray(curvature, dtype=np.float64))


def curvature_of_steering(steering: ArrayT, wheelbase: float) -> ArrayT:
    """1/m, tan(steering) / wheelbase: the path curvature a kinematic-bicycle steering angle drives
    (the inverse of `steering_of`; numpy or torch; a float gives a numpy float)."""
    if isinstance(steering, torch.Tensor):
        return torch.tan(steering) / wheelbase
    return np.tan(np.asarray(steering, dtype=np.float64)) / wheelbase


def steering_from_yaw_rate(yaw_rate: ArrayT, speed: ArrayT, wheelbase: float, speed_eps: float = DEFAULT_SPEED_EPS) -> ArrayT:
    """rad, the steering angle of a yaw rate at a speed: `steering_of(curvature_of(...))`, 0 at standstill."""
    return steering_of(curvature_of(yaw_rate, speed, speed_eps), wheelbase)


def step_along(poses: ArrayT, yaw: ArrayT) -> ArrayT:
    """Each step's displacement projected on its mid-step heading, metres (numpy or torch).

    poses [..., T, 2+] (x, y first); yaw [..., T] continuous (unwrapped) -> [..., T-1]. A circle at
    constant speed gives every step the same value (the chord), so no spurious acceleration appears.
    """
    xp = torch if isinstance(poses, torch.Tensor) else np
    mid = 0.5 * (yaw[..., 1:] + yaw[..., :-1])
    dx, dy = poses[..., 1:, 0] - poses[..., :-1, 0], poses[..., 1:, 1] - poses[..., :-1, 1]
    return dx * xp.cos(mid) + dy * xp.sin(mid)


def to_steps(mid: torch.Tensor) -> torch.Tensor:
    """Values at the T - 1 midpoints between steps -> values at the T steps.  [..., T-1] -> [..., T].

    Inside: the mean of the two neighbouring midpoints; at the ends: linear extrapolation from the
    two nearest midpoints (exact for linear signals). One midpoint is copied to both steps.
    """
    n = mid.shape[-1]
    if n == 0:
        return torch.zeros(mid.shape[:-1] + (1,), dtype=mid.dtype, device=mid.device)
    if n == 1:
        return torch.cat((mid, mid), dim=-1)
    inner = 0.5 * (mid[..., 1:] + mid[..., :-1])
    first = 1.5 * mid[..., :1] - 0.5 * mid[..., 1:2]
    last = 1.5 * mid[..., -1:] - 0.5 * mid[..., -2:-1]
    return torch.cat((first, inner, last), dim=-1)


def time_derivative(x: torch.Tensor, dt: float) -> torch.Tensor:
    """d/dt along the last axis.  [..., T] -> [..., T].

    Central differences inside and the second-order three-point formula at the ends (both are
    `to_steps` of the step differences); T = 2 gives the two-point difference, T = 1 zeros.
    """
    if x.shape[-1] == 1:
        return x * 0.0  # zeros that stay in the autograd graph
    return to_steps((x[..., 1:] - x[..., :-1]) / dt)


def unwrap(yaw: torch.Tensor) -> torch.Tensor:
    """Continuous heading along the last axis from wrapped steps (offset so the first step is yaw[0])."""
    steps = wrap_angle(yaw[..., 1:] - yaw[..., :-1])
    return torch.cat((yaw[..., :1], yaw[..., :1] + torch.cumsum(steps, dim=-1)), dim=-1)


def _replace_first(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """x with x[..., 0] replaced by `first` [...] (differentiable; no in-place write)."""
    return torch.cat((first.unsqueeze(-1), x[..., 1:]), dim=-1)


def _validate(poses: torch.Tensor, dt: float, start: torch.Tensor | None) -> torch.Tensor | None:
    if poses.ndim < 2 or poses.shape[-1] != 3:
        raise ValueError(f"poses must have shape [..., T, 3] (x, y, yaw), got {tuple(poses.shape)}")
    if poses.shape[-2] < 1:
        raise ValueError(f"poses must have at least one step (T >= 1), got shape {tuple(poses.shape)}")
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if start is None:
        return None
    columns = start.shape[-1] if start.ndim else 0
    want = tuple(poses.shape[:-2]) + (columns if columns in (5, 6) else 5,)
    if columns not in (5, 6):
        raise ValueError(
            f"start must have shape {want} (x, y, yaw, speed, lon_accel[, curvature]), got {tuple(start.shape)}"
        )
    try:
        return torch.broadcast_to(start.to(poses.dtype), want)
    except RuntimeError as err:
        raise ValueError(
            f"start must have shape {want} (x, y, yaw, speed, lon_accel[, curvature]), got {tuple(start.shape)}"
        ) from err


def _derivatives_torch(
    poses: torch.Tensor, dt: float, wheelbase: float, start: torch.Tensor | None, speed_eps: float
) -> Derivatives[torch.Tensor]:
    if start is not None:  # the start pose becomes step -1 and is dropped at the end
        poses = torch.cat((start[..., None, :3], poses), dim=-2)
    yaw = unwrap(poses[..., 2])
    speed = to_steps(step_along(poses, yaw) / dt)
    if start is not None:
        speed = _replace_first(speed, start[..., 3])
    accel = time_derivative(speed, dt)
    if start is not None:
        accel = _replace_first(accel, start[..., 4])
    jerk = time_derivative(accel, dt)
    yaw_rate = time_derivative(yaw, dt)
    if start is not None and start.shape[-1] == 6:  # the car's own turn at t0: speed * curvature
        yaw_rate = _replace_first(yaw_rate, start[..., 3] * start[..., 5])
    yaw_accel = time_derivative(yaw_rate, dt)
    curvature = curvature_of(yaw_rate, speed, speed_eps)
    steering = steering_of(curvature, wheelbase)
    steering_rate = time_derivative(steering, dt)
    out = Derivatives(
        speed=speed,
        accel_lon=accel,
        accel_lat=speed * speed * curvature,
        jerk_lon=jerk,
        yaw_rate=yaw_rate,
        yaw_accel=yaw_accel,
        curvature=curvature,
        steering_angle=steering,
        steering_rate=steering_rate,
    )
    if start is None:
        return out
    return Derivatives(**{k: v[..., 1:] for k, v in out.as_dict().items()})


def trajectory_derivatives(
    poses: ArrayT,
    dt: float,
    wheelbase: float = VehicleParams().wheelbase,
    start: ArrayT | None = None,
    *,
    speed_eps: float = DEFAULT_SPEED_EPS,
) -> Derivatives[ArrayT]:
    """Speed, accelerations, jerk, yaw rate and acceleration, curvature and steering from poses.

    poses: [..., T, 3] (x, y, yaw) at a fixed step `dt` seconds; torch (differentiable, any device
        and float dtype) or numpy (then every field comes back as numpy).
    start: optional [..., 5] (x, y, yaw, speed, lon_accel), the state one step (dt) before
        poses[..., 0, :]. When given, the first steps' differences use it (a plan's acceleration and
        jerk include the step from the current ego state) instead of one-sided differences. A sixth
        column, the path curvature at the start (1/m, tan(steering) / wheelbase), sets its yaw rate
        too, so the first steps' yaw acceleration and steering rate include the car's own steering.
    wheelbase: metres, for the implied steering angle atan(wheelbase * curvature).
    speed_eps: m/s, the curvature regulariser (see DEFAULT_SPEED_EPS).
    Returns Derivatives with every field [..., T].
    """
    p, was_numpy = as_tensor(poses, "poses")
    s = None
    if start is not None:
        s, _ = as_tensor(start, "start")
    s = _validate(p, dt, s)
    out = _derivatives_torch(p, float(dt), float(wheelbase), s, float(speed_eps))
    return cast(Derivatives[ArrayT], out.numpy() if was_numpy else out)
