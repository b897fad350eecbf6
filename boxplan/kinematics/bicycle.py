"""Kinematic bicycle model at the rear axle, integrated as nuPlan's simulator does (forward Euler).

    x' = v cos(psi),  y' = v sin(psi),  psi' = v tan(delta) / L,  v' = a,  delta' = steering rate

State [..., 6]: (x, y, yaw, speed, steering_angle, accel) at the rear axle; controls [..., 2]:
(accel command, steering-rate command). Optional first-order actuator lags as in nuPlan's
KinematicBicycleModel: the applied acceleration moves toward its command by dt / (dt + tau_a) of the
gap per step; the steering angle moves toward its one-step target (angle + rate * dt) by
dt / (dt + tau_d), i.e. the rate is scaled by that factor. The steering angle is clipped to
+-params.max_steering_angle after every step. Speed is not clipped (the model can reverse).

Written once in torch and batched over any leading dims; numpy in -> numpy out.
"""

from __future__ import annotations

from typing import TypeVar, cast

import numpy as np
import torch

from boxplan.kinematics.geometry import as_tensor, to_numpy, wrap_angle
from boxplan.kinematics.params import VehicleParams

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

ACCEL_TIME_CONSTANT = 0.2
"""s, nuPlan's acceleration lag."""
STEERING_TIME_CONSTANT = 0.05
"""s, nuPlan's steering-angle lag."""

X, Y, YAW, SPEED, STEER, ACCEL = range(6)
"""Indices into a bicycle state vector."""


def _validate(state0: torch.Tensor, controls: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    if state0.ndim < 1 or state0.shape[-1] != 6:
        raise ValueError(
            "state0 must have shape [..., 6] (x, y, yaw, speed, steering_angle, accel), "
            f"got {tuple(state0.shape)}"
        )
    if controls.ndim < 2 or controls.shape[-1] != 2:
        raise ValueError(
            f"controls must have shape [..., T, 2] (accel, steering_rate), got {tuple(controls.shape)}"
        )
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    try:
        lead = torch.broadcast_shapes(state0.shape[:-1], controls.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"state0 leading dims {tuple(state0.shape[:-1])} and controls leading dims "
            f"{tuple(controls.shape[:-2])} do not broadcast"
        ) from err
    dtype = torch.promote_types(state0.dtype, controls.dtype)
    state0 = torch.broadcast_to(state0.to(dtype), lead + (6,))
    controls = torch.broadcast_to(controls.to(dtype), lead + tuple(controls.shape[-2:]))
    return state0, controls


def _actuators(
    state0: torch.Tensor,
    controls: torch.Tensor,
    dt: float,
    max_steer: float,
    accel_gain: float,
    steer_gain: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Applied accel a_k [..., T] and steering angles delta_0..delta_T [..., T+1].

    The only sequential part: the accel lag and the steering clip are recurrences over T (two
    scalars per rollout), everything else is integrated with cumulative sums.
    """
    if accel_gain == 1.0:
        accel = controls[..., 0]
    else:
        a, applied = state0[..., ACCEL], []
        for u in controls[..., 0].unbind(-1):
            a = a + accel_gain * (u - a)
            applied.append(a)
        accel = torch.stack(applied, dim=-1)
    delta, angles = state0[..., STEER].clamp(-max_steer, max_steer), []
    angles.append(delta)
    for rate in controls[..., 1].unbind(-1):
        delta = (delta + steer_gain * rate * dt).clamp(-max_steer, max_steer)
        angles.append(delta)
    return accel, torch.stack(angles, dim=-1)


def _cumulative(x0: torch.Tensor, increments: torch.Tensor) -> torch.Tensor:
    """[x0, x0 + i0, x0 + i0 + i1, ...]: [...] and [..., T] -> [..., T+1]."""
    return torch.cat((x0.unsqueeze(-1), x0.unsqueeze(-1) + torch.cumsum(increments, dim=-1)), dim=-1)


def _rollout_torch(
    state0: torch.Tensor, controls: torch.Tensor, dt: float, params: VehicleParams, lags: bool,
    accel_tau: float, steering_tau: float,
) -> torch.Tensor:
    accel_gain = dt / (dt + accel_tau) if lags else 1.0
    steer_gain = dt / (dt + steering_tau) if lags else 1.0
    accel, steer = _actuators(state0, controls, dt, params.max_steering_angle, accel_gain, steer_gain)
    speed = _cumulative(state0[..., SPEED], accel * dt)
    v, d = speed[..., :-1], steer[..., :-1]  # forward Euler: rates from the state at the step's start
    yaw = _cumulative(state0[..., YAW], v * torch.tan(d) / params.wheelbase * dt)
    x = _cumulative(state0[..., X], v * torch.cos(yaw[..., :-1]) * dt)
    y = _cumulative(state0[..., Y], v * torch.sin(yaw[..., :-1]) * dt)
    accel_state = torch.cat((state0[..., ACCEL].unsqueeze(-1), accel), dim=-1)
    return torch.stack((x, y, wrap_angle(yaw), speed, steer, accel_state), dim=-1)


def rollout(
    state0: ArrayT,
    controls: ArrayT,
    dt: float,
    params: VehicleParams | None = None,
    lags: bool = False,
    *,
    accel_tau: float = ACCEL_TIME_CONSTANT,
    steering_tau: float = STEERING_TIME_CONSTANT,
) -> ArrayT:
    """Roll the kinematic bicycle model forward under a control sequence.

    state0: [..., 6] (x, y, yaw, speed, steering_angle, accel) at the rear axle.
    controls: [..., T, 2] (accel command m/s^2, steering-rate command rad/s), one per step of `dt` s.
    lags: apply nuPlan's first-order actuator lags (time constants accel_tau, steering_tau).
    Returns states [..., T+1, 6]; states[..., 0, :] is state0 (steering clipped), states[..., k+1, ACCEL]
    is the acceleration applied during step k. Differentiable in torch; numpy in -> numpy out.
    """
    params = params or VehicleParams()
    s, s_numpy = as_tensor(state0, "state0")
    c, _ = as_tensor(controls, "controls")
    s, c = _validate(s, c, dt)
    out = _rollout_torch(s, c, float(dt), params, lags, accel_tau, steering_tau)
    return cast(ArrayT, to_numpy(out) if s_numpy else out)


def step(
    state: ArrayT, control: ArrayT, dt: float, params: VehicleParams | None = None, lags: bool = False,
    **lag_constants: float,
) -> ArrayT:
    """One step of `rollout`: state [..., 6], control [..., 2] -> next state [..., 6]."""
    if isinstance(control, np.ndarray):
        states = rollout(state, control[..., None, :], dt, params, lags, **lag_constants)
    else:
        states = rollout(state, control.unsqueeze(-2), dt, params, lags, **lag_constants)
    return states[..., 1, :]
