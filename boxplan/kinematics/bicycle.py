"""Kinematic bicycle model at the rear axle, integrated as nuPlan's simulator does (forward Euler).

    x' = v cos(psi),  y' = v sin(psi),  psi' = v tan(delta) / L,  v' = a,  delta' = steering rate

State [..., 6]: (x, y, yaw, speed, steering_angle, accel) at the rear axle; controls [..., 2]:
(accel command, steering-rate command). Optional first-order actuator lags as in nuPlan's
KinematicBicycleModel: the applied acceleration moves toward its command by dt / (dt + tau_a) of the
gap per step; the steering angle moves toward its one-step target (angle + rate * dt) by
dt / (dt + tau_d), i.e. the rate is scaled by that factor. The steering angle is clipped to
+-params.max_steering_angle after every step. Speed is not clipped (the model can reverse).

Written once over an array namespace `xp`, torch or numpy (torch takes numpy's names: `axis=`,
`concatenate`, `clip`), batched over any leading dims: numpy in -> numpy out, computed in numpy (a
closed loop steps one state at a time, where torch's per-op overhead was most of the cost); torch in
-> torch out, differentiable.
"""

from __future__ import annotations

from typing import TypeVar, cast

import numpy as np
import torch

from boxplan.kinematics.geometry import as_float_array, as_tensor, to_numpy, wrap_angle
from boxplan.kinematics.params import VehicleParams

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

ACCEL_TIME_CONSTANT = 0.2
"""s, nuPlan's acceleration lag."""
STEERING_TIME_CONSTANT = 0.05
"""s, nuPlan's steering-angle lag."""

X, Y, YAW, SPEED, STEER, ACCEL = range(6)
"""Indices into a bicycle state vector."""


def _validate(state0: ArrayT, controls: ArrayT, dt: float, xp) -> tuple[ArrayT, ArrayT]:  # noqa: ANN001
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
        lead = np.broadcast_shapes(tuple(state0.shape[:-1]), tuple(controls.shape[:-2]))
    except ValueError as err:
        raise ValueError(
            f"state0 leading dims {tuple(state0.shape[:-1])} and controls leading dims "
            f"{tuple(controls.shape[:-2])} do not broadcast"
        ) from err
    if xp is torch:
        dtype = torch.promote_types(state0.dtype, controls.dtype)
        state0, controls = state0.to(dtype), controls.to(dtype)
    else:
        dtype = np.result_type(state0.dtype, controls.dtype)
        state0, controls = state0.astype(dtype, copy=False), controls.astype(dtype, copy=False)
    state0 = xp.broadcast_to(state0, lead + (6,))
    controls = xp.broadcast_to(controls, lead + tuple(controls.shape[-2:]))
    return state0, controls


def _actuators(
    state0: ArrayT,
    controls: ArrayT,
    dt: float,
    max_steer: float,
    accel_gain: float,
    steer_gain: float,
    xp,  # noqa: ANN001
) -> tuple[ArrayT, ArrayT]:
    """Applied accel a_k [..., T] and steering angles delta_0..delta_T [..., T+1].

    The only sequential part: the accel lag and the steering clip are recurrences over T (two
    scalars per rollout), everything else is integrated with cumulative sums.
    """
    steps = controls.shape[-2]
    if accel_gain == 1.0:
        accel = controls[..., 0]
    else:
        a, applied = state0[..., ACCEL], []
        for k in range(steps):
            a = a + accel_gain * (controls[..., k, 0] - a)
            applied.append(a)
        accel = xp.stack(applied, axis=-1)
    delta = xp.clip(state0[..., STEER], -max_steer, max_steer)
    angles = [delta]
    for k in range(steps):
        delta = xp.clip(delta + steer_gain * controls[..., k, 1] * dt, -max_steer, max_steer)
        angles.append(delta)
    return accel, xp.stack(angles, axis=-1)


def _cumulative(x0: ArrayT, increments: ArrayT, xp) -> ArrayT:  # noqa: ANN001
    """[x0, x0 + i0, x0 + i0 + i1, ...]: [...] and [..., T] -> [..., T+1]."""
    return xp.concatenate((x0[..., None], x0[..., None] + xp.cumsum(increments, axis=-1)), axis=-1)


def _rollout(
    state0: ArrayT, controls: ArrayT, dt: float, params: VehicleParams, lags: bool,
    accel_tau: float, steering_tau: float, xp,  # noqa: ANN001
) -> ArrayT:
    accel_gain = dt / (dt + accel_tau) if lags else 1.0
    steer_gain = dt / (dt + steering_tau) if lags else 1.0
    accel, steer = _actuators(state0, controls, dt, params.max_steering_angle, accel_gain, steer_gain, xp)
    speed = _cumulative(state0[..., SPEED], accel * dt, xp)
    v, d = speed[..., :-1], steer[..., :-1]  # forward Euler: rates from the state at the step's start
    yaw = _cumulative(state0[..., YAW], v * xp.tan(d) / params.wheelbase * dt, xp)
    x = _cumulative(state0[..., X], v * xp.cos(yaw[..., :-1]) * dt, xp)
    y = _cumulative(state0[..., Y], v * xp.sin(yaw[..., :-1]) * dt, xp)
    accel_state = xp.concatenate((state0[..., ACCEL][..., None], accel), axis=-1)
    return xp.stack((x, y, wrap_angle(yaw), speed, steer, accel_state), axis=-1)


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
    if isinstance(state0, np.ndarray) and isinstance(controls, np.ndarray):
        s, c, xp = as_float_array(state0), as_float_array(controls), np
    else:  # any tensor: torch throughout (numpy in -> numpy out, as `state0` came)
        (s, _), (c, _), xp = as_tensor(state0, "state0"), as_tensor(controls, "controls"), torch
    s, c = _validate(s, c, dt, xp)
    out = _rollout(s, c, float(dt), params, lags, accel_tau, steering_tau, xp)
    return cast(ArrayT, to_numpy(out) if xp is torch and isinstance(state0, np.ndarray) else out)


def step(
    state: ArrayT, control: ArrayT, dt: float, params: VehicleParams | None = None, lags: bool = False,
    **lag_constants: float,
) -> ArrayT:
    """One step of `rollout`: state [..., 6], control [..., 2] -> next state [..., 6]."""
    return rollout(state, control[..., None, :], dt, params, lags, **lag_constants)[..., 1, :]
