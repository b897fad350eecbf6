"""Tracking controllers turning a rear-axle reference into (acceleration, steering rate) commands.

LQRTracker follows nuPlan's two-stage controller: speed and curvature profiles are fitted to the whole
reference by regularised least squares, then a longitudinal and a lateral LQR are solved separately
over a 10-step (1 s) horizon at 0.1 s, with nuPlan's weights; near standstill nuPlan's proportional
stopping rule takes over. By default each LQR is a finite-horizon Riccati recursion on the error to
the fitted reference with feed-forward (tight tracking); method="nuplan" is the devkit's one-step law
with one input held over the horizon. PurePursuit (geometric steering toward a look-ahead point plus
a speed loop) is the simple alternative.

Both drive forward only and keep their commands physical: the acceleration is clipped to
[-max_braking, max_accel] (defaults 8 and 4 m/s^2, a hard stop and a brisk launch of a passenger car),
the steering rate to +-max_steering_rate where one is set, and braking is floored so that the speed
decays to zero rather than through it (see `_TrackerBase`). A reference that stops, or steps back
behind the ego (an ego that overshot a stop point), is read as one that stands still: the ego brakes,
stops past the point if it must, and stays stopped; it never reverses.

These are small per-vehicle problems solved in numpy/scipy; the plant is `boxplan.kinematics.bicycle`.
References are [T, 3] (x, y, yaw) rear-axle poses at the controller's dt, reference[0] at the current
time: either the reference's own pose then (`track` passes reference[k:] at step k) or the ego's
(a re-planner's plan starts at the ego, as in nuPlan: [ego pose, plan at t + dt, t + 2 dt, ...]).
Both trackers read the plan from reference[1] on and take it back one step to find where it wants
the ego now, so the two conventions track alike; reading speed and errors off reference[0] instead
made every re-planning loop unstable (an ego ahead of the plan saw a faster plan and no error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol

import numpy as np
import torch
from numba import njit
from scipy.linalg.lapack import dpbsv

from boxplan.kinematics.bicycle import ACCEL, ACCEL_TIME_CONSTANT, SPEED, STEER, YAW, X, Y, step
from boxplan.kinematics.derivatives import steering_of, time_derivative, trajectory_derivatives
from boxplan.kinematics.geometry import wrap_angle
from boxplan.kinematics.params import VehicleParams


def _check_state(state: np.ndarray) -> np.ndarray:
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (6,):
        raise ValueError(
            f"state must have shape [6] (x, y, yaw, speed, steering_angle, accel), got {state.shape}"
        )
    if not np.isfinite(state).all():
        raise ValueError(f"state must be finite, got {state}")
    return state


def _check_reference(reference: np.ndarray) -> np.ndarray:
    reference = np.asarray(reference, dtype=np.float64)
    if reference.ndim != 2 or reference.shape[1] != 3 or reference.shape[0] < 1:
        raise ValueError(f"reference must have shape [T, 3] (x, y, yaw) with T >= 1, got {reference.shape}")
    if not np.isfinite(reference).all():
        raise ValueError("reference must be finite")
    return reference


def extend_reference(reference: np.ndarray, extra: int) -> np.ndarray:
    """Append `extra` poses continuing the last step at constant speed and yaw rate.  [T, 3] -> [T+extra, 3].

    A single pose is repeated (a reference that ends standing still).
    """
    reference = _check_reference(reference)
    if extra <= 0:
        return reference
    if len(reference) == 1:
        return np.concatenate([reference, np.repeat(reference, extra, axis=0)])
    prev, last = reference[-2], reference[-1]
    dyaw = float(wrap_angle(last[2] - prev[2]))
    c, s = math.cos(prev[2]), math.sin(prev[2])
    dx, dy = last[0] - prev[0], last[1] - prev[1]
    local = np.array([c * dx + s * dy, -s * dx + c * dy])  # the last step in the frame of the pose before
    out, pose = [], last.copy()
    for _ in range(extra):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = np.array([pose[0] + c * local[0] - s * local[1], pose[1] + s * local[0] + c * local[1],
                         float(wrap_angle(pose[2] + dyaw))])
        out.append(pose)
    return np.concatenate([reference, np.stack(out)])


@lru_cache(maxsize=256)
def _difference_gram(order: int, m: int) -> np.ndarray:
    """D^T D for the `order`-th difference operator on m values, in solveh_banded's upper form [order+1, m]."""
    stencil = np.diff(np.eye(order + 1), n=order, axis=0)[0]  # e.g. [1, -2, 1]
    bands = np.zeros((order + 1, m))
    rows = m - order
    for offset in range(order + 1):
        for a in range(order + 1 - offset):
            # row r of D touches columns r + a and r + a + offset with weights stencil[a], stencil[a + offset]
            bands[order - offset, offset + a : offset + a + max(rows, 0)] += stencil[a] * stencil[a + offset]
    return bands


def _smooth_fit(weights_sq: np.ndarray, rhs: np.ndarray, order: int, penalty: float) -> np.ndarray:
    """argmin_z sum_k weights_sq[k] z_k^2 - 2 rhs_k z_k + penalty |D^order z|^2 (banded SPD solve).  [M]."""
    m = len(rhs)
    bands = penalty * _difference_gram(order, m)
    bands[-1] += weights_sq
    # LAPACK's banded Cholesky solve directly: scipy's solveh_banded wrapper doubled the cost (every step)
    _, z, info = dpbsv(bands, rhs, lower=0, overwrite_ab=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"profile fit: the banded system is not positive definite (LAPACK dpbsv info {info})")
    return z


CURVATURE_RIDGE = 1e-9
"""Keeps the curvature defined where the reference stands still (no heading change to explain)."""


def fit_speed_curvature_profiles(
    poses: np.ndarray, dt: float, jerk_penalty: float = 1e-4, curvature_rate_penalty: float = 1e-2,
    *, forward_only: bool = False, free_first_step: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smooth speed and curvature profiles explaining a pose sequence (nuPlan's tracker reference).

    poses: [N, 3] rear-axle (x, y, yaw) at `dt`, N >= 3. Least squares, in nuPlan's units:
      speed: each step's displacement projected on its mid-step heading, d_k, explained as
        speed_k * dt, plus jerk_penalty * |diff(accel)|^2 with accel_k = (speed_{k+1} - speed_k) / dt;
      curvature: each heading change dpsi_k explained as speed_k * curvature_k * dt, plus
        curvature_rate_penalty * |curvature_rate|^2 with rate_k = (curvature_{k+1} - curvature_k) / dt
        (and a 1e-9 ridge on the curvature, which only matters where the reference stands still).
    Both are banded linear systems (penta- and tridiagonal), solved in O(N).
    forward_only: read steps that go backwards as standing still (progress clamped at 0 before the
      fit, the fitted speed at 0 after it), as a tracker that never reverses must.
    free_first_step: leave step 0 -> 1 out of both data terms (N >= 4): the profiles are fitted to
      poses[1:] and step 0 is their smooth continuation back (speed extrapolated linearly, curvature
      held). For a reference whose first pose is a measurement (the ego's own pose, as a re-planning
      caller passes it) rather than the plan's: the ego's offset from the plan must not be read as a
      speed or a turn the plan asks for.
    Returns (speed [N-1], accel [N-1], curvature [N-1], curvature_rate [N-1]), value k on step k -> k+1
    (the rate profiles repeat their last value).
    """
    poses = _check_reference(poses)
    fewest = 4 if free_first_step else 3
    if len(poses) < fewest:
        raise ValueError(f"poses must have at least {fewest} steps to fit profiles, got {len(poses)}")
    m = len(poses) - 1
    fitted = np.ones(m)
    if free_first_step:
        fitted[0] = 0.0
    dyaw = wrap_angle(np.diff(poses[:, 2]))
    mid_yaw = poses[:-1, 2] + 0.5 * dyaw
    dxy = np.diff(poses[:, :2], axis=0)
    along = dxy[:, 0] * np.cos(mid_yaw) + dxy[:, 1] * np.sin(mid_yaw)
    if forward_only:
        along = np.maximum(along, 0.0)

    speed = _smooth_fit(fitted * dt * dt, fitted * along * dt, 2, jerk_penalty / dt**2)
    if forward_only:
        speed = np.maximum(speed, 0.0)  # the smoother may ring a little below a sudden stop
    accel = np.diff(speed) / dt
    curvature = _smooth_fit(
        fitted * (speed * dt) ** 2 + CURVATURE_RIDGE, fitted * speed * dt * dyaw, 1, curvature_rate_penalty / dt**2
    )
    curvature_rate = np.diff(curvature) / dt
    return speed, np.append(accel, accel[-1]), curvature, np.append(curvature_rate, curvature_rate[-1])


def _one_step_lqr(
    error_free: np.ndarray, q: np.ndarray, r: float, b: np.ndarray
) -> float:
    """Input u minimising e^T Q e + r u^2 with e = error_free + b u (one input held over the horizon)."""
    qb = q @ b
    return float(-(qb @ error_free) / (b @ qb + r))


@dataclass(frozen=True)
class ReferenceProfiles:
    """The fitted reference over the tracker's horizon H, step k at k * dt from now."""

    pose: np.ndarray
    """[3] (x, y, yaw), where the reference says the rear axle is now: reference[1] taken one step
    back along the fitted profile (`step_back`), not reference[0] (which a re-planner sets to the
    ego's own pose)."""
    speed: np.ndarray
    """[H + 1] m/s."""
    accel: np.ndarray
    """[H] m/s^2, speed[k + 1] = speed[k] + accel[k] * dt."""
    curvature: np.ndarray
    """[H + 1] 1/m."""


def step_back(pose: np.ndarray, speed: float, curvature: float, dt: float) -> np.ndarray:
    """The pose one step of dt before `pose` [3] on the fitted profile: [3] (x, y, yaw).

    The inverse of the fit's step model: the displacement, projected on the mid-step heading, is
    speed * dt and the heading turns by speed * curvature * dt (the lateral part of the chord is 0).
    """
    turn = speed * curvature * dt
    mid = pose[2] - 0.5 * turn
    return np.array([pose[0] - speed * dt * math.cos(mid), pose[1] - speed * dt * math.sin(mid),
                     float(wrap_angle(pose[2] - turn))])


def riccati_gain(a: np.ndarray | list[np.ndarray], b: np.ndarray | list[np.ndarray], q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """First feedback gain K_0 of the finite-horizon LQR x_{k+1} = A_k x_k + B_k u_k, u_k = -K_k x_k.

    a: H matrices [H, n, n]; b: H matrices [H, n, m]; stage and terminal cost x^T q x, input cost
    u^T r u. Returns K_0 [m, n] (backward Riccati recursion, compiled: the tracker runs it every step).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 3 or b.ndim != 3 or len(a) != len(b) or a.shape[1:] != (len(q), len(q)) or b.shape[1:] != (len(q), len(r)):
        raise ValueError(f"riccati_gain: a must be [H, n, n] and b [H, n, m] with n = {len(q)}, m = {len(r)}; got {a.shape}, {b.shape}")
    return _riccati(a, b, np.asarray(q, dtype=np.float64), np.asarray(r, dtype=np.float64))


@njit(cache=True)
def _riccati(a, b, q, r):  # noqa: ANN001, ANN202
    """`riccati_gain`'s recursion over a [H, n, n], b [H, n, m] -> K_0 [m, n]."""
    p = q.copy()
    gain = np.zeros((r.shape[0], q.shape[0]))
    for k in range(a.shape[0] - 1, -1, -1):
        a_k, b_k = a[k], b[k]
        a_t, b_t = np.ascontiguousarray(a_k.T), np.ascontiguousarray(b_k.T)  # '@' wants contiguous operands
        pb = p @ b_k
        lhs, rhs = r + b_t @ pb, np.ascontiguousarray(pb.T) @ a_k
        gain = rhs / lhs[0, 0] if lhs.shape[0] == 1 else np.ascontiguousarray(np.linalg.solve(lhs, rhs))
        p = q + a_t @ p @ (a_k - b_k @ gain)
        p = 0.5 * (p + p.T)
    return gain


class Tracker(Protocol):
    """What `track` needs: a dt, how far ahead the controller looks, and a control law."""

    dt: float
    horizon: int

    def control(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray: ...


MAX_ACCEL = 4.0
"""m/s^2, default acceleration cap: a brisk passenger-car launch (nuPlan's comfort bound is 2.40)."""
MAX_BRAKING = 8.0
"""m/s^2, default braking cap: an emergency stop on dry asphalt (nuPlan's comfort bound is 4.05)."""
STOP_TIME = 0.2
"""s, the braking floor's time constant (see `_TrackerBase.floor_braking`)."""


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


class _TrackerBase:
    """Shared input checks, command bounds, stopping rule and batching.

    Every command leaves through `_finish`, which
      floors the braking so the speed decays to zero instead of through it: the command is at least
        -v_release / stop_time, with v_release = v + min(a, 0) * accel_time_constant the speed left
        once the braking already in the actuator (the state's applied acceleration a, decaying with
        the actuator lag) has died away. A forward-only law that brakes for a point behind it (the
        station error of an ego past a stop) or under a lag would otherwise drive the speed negative
        and, with the reference then "ahead" again, oscillate or run away. With stop_time 0.2 s a
        full stop from 10 m/s dips at most about 0.01 m/s below zero under nuPlan's 0.2 s lag and not
        at all without it; the floor binds only at the end of a stop (below about 3 m/s when braking
        at 8 m/s^2, below about 0.4 m/s at 1 m/s^2). At v <= 0 it asks for >= 0.
        Braking for a reference that stops at once is full from the first step; no command sequence
        stops the plant in less than about v^2 / (2 max_braking) + v (tau + dt / 2) (the lag tau
        delays the braking by tau, forward Euler moves each step at its start speed: 14.6 m from
        13.5 m/s under nuPlan's lag, not 11.4). The floor's soft end adds about 0.3 m to that under
        the lag, and 0.7 to 1.1 m on a lag-free plant, whose applied braking it reads as lagged.
      clips the acceleration to [-max_braking, max_accel] and the steering rate to
        +-max_steering_rate. The rate cap defaults to None (nuPlan has none; the plant clips the
        angle): the lateral gains shrink to zero with the speed, so no cap is needed for stability,
        and a tight one (0.7 rad/s) makes the LQR oscillate after large initial errors.
    """

    def __init__(
        self,
        params: VehicleParams | None,
        dt: float,
        horizon: int,
        stopping_gain: float,
        stopping_speed: float,
        max_steering_rate: float | None,
        max_accel: float = MAX_ACCEL,
        max_braking: float = MAX_BRAKING,
        stop_time: float = STOP_TIME,
        accel_time_constant: float = ACCEL_TIME_CONSTANT,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1 step, got {horizon!r}")
        if not (math.isfinite(accel_time_constant) and accel_time_constant >= 0):
            raise ValueError(f"accel_time_constant must be >= 0 s, got {accel_time_constant!r}")
        self.params = params or VehicleParams()
        self.dt = float(dt)
        self.horizon = int(horizon)
        self.stopping_gain = float(stopping_gain)
        self.stopping_speed = float(stopping_speed)
        self.max_steering_rate = None if max_steering_rate is None else _positive(
            "max_steering_rate", max_steering_rate)
        self.max_accel = _positive("max_accel", max_accel)
        self.max_braking = _positive("max_braking", max_braking)
        self.stop_time = _positive("stop_time", stop_time)
        self.accel_time_constant = float(accel_time_constant)

    def _stopping(self, speed: float, reference_speed: float) -> np.ndarray | None:
        """nuPlan's stopping rule: both speeds at or below stopping_speed -> P control, no steering.

        Callers pass the forward-only reference speed (>= 0), so the rule creeps toward rest, never back.
        """
        if reference_speed <= self.stopping_speed and speed <= self.stopping_speed:
            return np.array([self._clip_accel(-self.stopping_gain * (speed - reference_speed)), 0.0])
        return None

    def floor_braking(self, accel: float, state: np.ndarray) -> float:
        """The acceleration command with its braking floored (see the class docstring).  m/s^2."""
        release = state[SPEED] + min(state[ACCEL], 0.0) * self.accel_time_constant
        return max(accel, -max(release, 0.0) / self.stop_time)

    def _clip_accel(self, accel: float) -> float:
        return float(np.clip(accel, -self.max_braking, self.max_accel))

    def _finish(self, accel: float, steering_rate: float, state: np.ndarray) -> np.ndarray:
        accel = self._clip_accel(self.floor_braking(accel, state))
        if self.max_steering_rate is not None:
            steering_rate = float(np.clip(steering_rate, -self.max_steering_rate, self.max_steering_rate))
        return np.array([accel, steering_rate])

    def control(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def control_batch(self, states: np.ndarray, references: np.ndarray) -> np.ndarray:
        """states [B, 6], references [B, T, 3] -> controls [B, 2] (accel, steering_rate)."""
        states = np.asarray(states, dtype=np.float64)
        references = np.asarray(references, dtype=np.float64)
        if states.ndim != 2 or references.ndim != 3 or len(states) != len(references):
            raise ValueError(
                f"states must be [B, 6] and references [B, T, 3] with the same B, got {states.shape} "
                f"and {references.shape}"
            )
        return np.stack([self.control(s, r) for s, r in zip(states, references, strict=True)])


class LQRTracker(_TrackerBase):
    """Two-stage LQR tracker at the rear axle, in the manner of nuPlan's.

    Each call fits smooth speed and curvature profiles to the reference from reference[1] on
    (regularised least squares, `fit_speed_curvature_profiles` with free_first_step), takes the
    reference one step back along them to where it wants the ego now (`ReferenceProfiles.pose`;
    reference[0] itself may be the ego's pose), then solves a longitudinal and a lateral LQR on the
    errors to that pose separately over `horizon` steps of dt; near standstill nuPlan's stopping
    rule takes over.

    The lateral-error weight is 5 where nuPlan's is 1 (weights (1, 10, 0)): with nuPlan's, the logged
    expert replayed through the tracker cuts a right turn at 7 m/s across the kerb.

    method="riccati" (default): finite-horizon LQR by Riccati recursion on the error to the fitted
        reference, with feed-forward of its acceleration and steering rate; receding horizon (the first
        input is applied). Longitudinal state (station error, speed error), stage weights
        diag(q_station, q_longitudinal), input r_longitudinal. Lateral state (lateral error, heading
        error, steering angle minus the reference's atan(L * curvature)), stage weights q_lateral,
        input r_lateral, linearised at the vehicle's speed shifted along the reference's profile.
    method="nuplan": the devkit's law as published: one input held over the whole horizon, only the
        horizon's final error weighted; longitudinal state speed only (no station error, no
        feed-forward); lateral reference curvature as an affine term. It lags by about 0.1 s per
        m/s^2 of reference acceleration, so position errors build up (kept for comparisons).

    Forward only: the speed profile is fitted with forward_only=True (a reference that steps back is
    one that stands), the braking floor keeps the speed from crossing zero, and the commands are
    bounded (see `_TrackerBase`): max_accel, max_braking (m/s^2, both positive), stop_time (s),
    accel_time_constant (s, the actuator lag the floor allows for), max_steering_rate (rad/s or None).
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        *,
        method: str = "riccati",
        horizon: int = 10,
        q_longitudinal: float = 10.0,
        r_longitudinal: float = 1.0,
        q_station: float = 10.0,
        q_lateral: tuple[float, float, float] = (5.0, 10.0, 0.0),
        r_lateral: float = 1.0,
        jerk_penalty: float = 1e-4,
        curvature_rate_penalty: float = 1e-2,
        stopping_gain: float = 0.5,
        stopping_speed: float = 0.2,
        max_steering_rate: float | None = None,
        max_accel: float = MAX_ACCEL,
        max_braking: float = MAX_BRAKING,
        stop_time: float = STOP_TIME,
        accel_time_constant: float = ACCEL_TIME_CONSTANT,
    ) -> None:
        super().__init__(params, dt, horizon, stopping_gain, stopping_speed, max_steering_rate,
                         max_accel, max_braking, stop_time, accel_time_constant)
        if method not in ("riccati", "nuplan"):
            raise ValueError(f"method must be 'riccati' or 'nuplan', got {method!r}")
        if len(q_lateral) != 3:
            raise ValueError(f"q_lateral must have 3 weights (lateral, heading, steering), got {q_lateral!r}")
        self.method = method
        self.q_longitudinal = float(q_longitudinal)
        self.r_longitudinal = float(r_longitudinal)
        self.q_station = float(q_station)
        self.q_lateral = np.diag(np.asarray(q_lateral, dtype=np.float64))
        self.r_lateral = float(r_lateral)
        self.jerk_penalty = float(jerk_penalty)
        self.curvature_rate_penalty = float(curvature_rate_penalty)
        self._lateral_b = np.zeros((self.horizon, 3, 1))
        self._lateral_b[:, 2, 0] = self.dt  # the steering rate drives the steering angle
        # the longitudinal error model is time-invariant: its gain is fixed
        a = np.array([[1.0, self.dt], [0.0, 1.0]])
        b = np.array([[0.0], [self.dt]])
        self._longitudinal_gain = riccati_gain(
            [a] * self.horizon, [b] * self.horizon, np.diag([self.q_station, self.q_longitudinal]),
            np.array([[self.r_longitudinal]]),
        )[0]

    def reference_profiles(self, reference: np.ndarray) -> ReferenceProfiles:
        """The fitted reference over the next `horizon` steps.  reference [T, 3] -> ReferenceProfiles.

        Fitted to reference[1:] (free_first_step): whether reference[0] is the reference's own pose
        now (`track`) or the ego's (a re-planner), the plan is what it asks from the next step on.
        Read from reference[0], an ego ahead of the plan by e sees a first step e shorter, a speed
        profile that accelerates and no station error: positive feedback (the speed ran away from 10
        to 17.5 m/s). Read from the plan, the same ego sees a station error e and the plan's speed.
        """
        reference = extend_reference(reference, self.horizon + 4 - len(reference))
        speed, accel, curvature, _ = fit_speed_curvature_profiles(
            reference, self.dt, self.jerk_penalty, self.curvature_rate_penalty, forward_only=True,
            free_first_step=True,
        )
        h = self.horizon
        pose = step_back(reference[1], float(speed[0]), float(curvature[0]), self.dt)
        return ReferenceProfiles(pose=pose, speed=speed[: h + 1], accel=accel[:h], curvature=curvature[: h + 1])

    def _errors(self, state: np.ndarray, pose: np.ndarray) -> tuple[float, float, float]:
        """(station, lateral, heading) error of the state against a reference pose, in its frame."""
        dx, dy = state[X] - pose[0], state[Y] - pose[1]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return dx * c + dy * s, -dx * s + dy * c, float(wrap_angle(state[YAW] - pose[2]))

    def control(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """state [6] (rear axle), reference [T, 3] rear-axle poses from now at dt -> [2] (accel, steering_rate)."""
        state, reference = _check_state(state), _check_reference(reference)
        ref = self.reference_profiles(reference)
        v = float(state[SPEED])
        stop = self._stopping(v, float(ref.speed[self.horizon]))
        if stop is not None:
            return stop
        station, lateral, heading = self._errors(state, ref.pose)
        if self.method == "nuplan":
            accel = self._nuplan_longitudinal(v, ref)
            speeds = v + accel * self.dt * np.arange(self.horizon)
            rate = self._nuplan_lateral(np.array([lateral, heading, state[STEER]]), speeds, ref.curvature[:-1])
            return self._finish(accel, rate, state)
        # speed[0] is the fitted speed over the first step (its mean, what moves the pose); the ego's v
        # is the speed now, so it is compared with the profile's speed now, half a step's change
        # earlier: against the mean, an ego exactly on a braking plan saw a speed error of -a dt / 2 and
        # braked 1.16x harder than the plan (a car braking at the limits then left them)
        speed_now = ref.speed[0] - 0.5 * self.dt * ref.accel[0]
        accel = ref.accel[0] - float(self._longitudinal_gain @ np.array([station, v - speed_now]))
        return self._finish(accel, self._riccati_lateral(state, lateral, heading, v, ref), state)

    def _riccati_lateral(
        self, state: np.ndarray, lateral: float, heading: float, v: float, ref: ReferenceProfiles
    ) -> float:
        dt, wheelbase = self.dt, self.params.wheelbase
        steer_ref = steering_of(ref.curvature, wheelbase)
        # the speeds the ego is predicted to drive at: the reference's changes from its own; never
        # below zero (the tracker stops, it does not reverse) unless the ego already rolls backwards,
        # where the signed speed keeps the error model, and so the gain, right (stable either sign)
        speeds = np.maximum(v + ref.speed[:-1] - ref.speed[0], min(v, 0.0))
        a = np.zeros((self.horizon, 3, 3))
        a[:, [0, 1, 2], [0, 1, 2]] = 1.0
        a[:, 0, 1] = speeds * dt
        a[:, 1, 2] = speeds * dt / wheelbase
        gain = riccati_gain(a, self._lateral_b, self.q_lateral, np.array([[self.r_lateral]]))[0]
        error = np.array([lateral, heading, float(wrap_angle(state[STEER] - steer_ref[0]))])
        return float((steer_ref[1] - steer_ref[0]) / dt - gain @ error)

    def _nuplan_longitudinal(self, v: float, ref: ReferenceProfiles) -> float:
        """One acceleration held for the horizon, weighting the speed error at its end."""
        hold = self.horizon * self.dt
        return _one_step_lqr(
            np.array([v - ref.speed[self.horizon]]), np.array([[self.q_longitudinal]]), self.r_longitudinal,
            np.array([hold]),
        )

    def _nuplan_lateral(self, error0: np.ndarray, speeds: np.ndarray, curvature: np.ndarray) -> float:
        """One steering rate held for the horizon: e_{k+1} = A_k e_k + B u + g_k, final error weighted."""
        dt, wheelbase = self.dt, self.params.wheelbase
        a_total, b_total, g_total = np.eye(3), np.zeros(3), np.zeros(3)
        b_step = np.array([0.0, 0.0, dt])
        for v, kappa in zip(speeds, curvature, strict=True):
            a_step = np.eye(3)
            a_step[0, 1] = v * dt
            a_step[1, 2] = v * dt / wheelbase
            g_step = np.array([0.0, -v * kappa * dt, 0.0])
            a_total = a_step @ a_total
            b_total = a_step @ b_total + b_step
            g_total = a_step @ g_total + g_step
        error_free = a_total @ error0 + g_total
        error_free[1:] = wrap_angle(error_free[1:])
        return _one_step_lqr(error_free, self.q_lateral, self.r_lateral, b_total)


class PurePursuit(_TrackerBase):
    """Pure pursuit steering toward a look-ahead point, with a speed loop plus acceleration feed-forward.

    Look-ahead distance max(min_lookahead, lookahead_time * speed) along the reference from its point
    nearest the rear axle; the steering angle that drives the arc through that point is reached with
    a proportional steering-rate loop (gain steering_gain, 1/s). Speed: accel = reference accel +
    speed_gain * (reference speed - speed), both from the signed speed (`trajectory_derivatives`)
    of the reference from reference[1] on, clamped at zero and taken back one step (reference[0] may
    be the ego's own pose): forward driving only, a reference that steps back is one that stands.
    There is no station feedback (an ego re-planned 1 m behind its log stays 1 m behind). A look-ahead point behind the rear axle (an ego past the end of the reference)
    is not pursued (that would be a U-turn): the steering returns to straight while the ego stops.
    Commands are bounded and the braking floored as in `_TrackerBase`.
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        *,
        lookahead_time: float = 1.0,
        min_lookahead: float = 3.0,
        speed_gain: float = 2.0,
        steering_gain: float = 5.0,
        horizon: int = 10,
        stopping_gain: float = 0.5,
        stopping_speed: float = 0.2,
        max_steering_rate: float | None = None,
        max_accel: float = MAX_ACCEL,
        max_braking: float = MAX_BRAKING,
        stop_time: float = STOP_TIME,
        accel_time_constant: float = ACCEL_TIME_CONSTANT,
    ) -> None:
        super().__init__(params, dt, horizon, stopping_gain, stopping_speed, max_steering_rate,
                         max_accel, max_braking, stop_time, accel_time_constant)
        self.lookahead_time = float(lookahead_time)
        self.min_lookahead = float(min_lookahead)
        self.speed_gain = float(speed_gain)
        self.steering_gain = float(steering_gain)

    def _target(self, state: np.ndarray, reference: np.ndarray, distance: float) -> np.ndarray:
        """The first reference point at least `distance` from the rear axle, after the nearest one."""
        gaps = np.hypot(reference[:, 0] - state[X], reference[:, 1] - state[Y])
        nearest = int(np.argmin(gaps))
        beyond = np.nonzero(gaps[nearest:] >= distance)[0]
        return reference[nearest + beyond[0]] if len(beyond) else reference[-1]

    def control(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """state [6] (rear axle), reference [T, 3] rear-axle poses from now at dt -> [2] (accel, steering_rate)."""
        state, reference = _check_state(state), _check_reference(reference)
        v = float(state[SPEED])
        lookahead = max(self.min_lookahead, self.lookahead_time * abs(v))
        # long enough to hold the look-ahead point and the reference's speed at the next step
        reach = self.horizon + 2 + int(lookahead / max(abs(v), 1.0) / self.dt)
        reference = extend_reference(reference, reach - len(reference))
        v_ref, a_ref, v_end = self._reference_speed(reference)
        stop = self._stopping(v, v_end)
        if stop is not None:
            return stop
        accel = a_ref + self.speed_gain * (v_ref - v)
        steer_target = self._steer_target(state, self._target(state, reference, lookahead))
        return self._finish(accel, self.steering_gain * (steer_target - state[STEER]), state)

    def _reference_speed(self, reference: np.ndarray) -> tuple[float, float, float]:
        """(speed now, acceleration now, speed `horizon` steps on) of the plan, forward only.

        From reference[1:], the plan from the next step on, with its speed taken back one step at its
        acceleration: reference[0] may be the ego's own pose (a re-planner's). Read as the plan, an
        ego ahead by e shortened the first step, and the end-point acceleration of that (+125 e m/s^2
        per m at 0.1 s) outweighed the speed loop (-30 e): positive feedback, the ego braked to a stop.
        """
        plan = reference[1:]
        speed = np.maximum(trajectory_derivatives(plan, self.dt, self.params.wheelbase).speed, 0.0)
        accel = float(time_derivative(torch.from_numpy(speed), self.dt)[0])
        v_ref = max(float(speed[0]) - accel * self.dt, 0.0)
        return v_ref, accel, float(speed[min(self.horizon, len(plan)) - 1])

    def _steer_target(self, state: np.ndarray, target: np.ndarray) -> float:
        """The steering angle whose arc runs through `target`; 0 when the target is behind the rear axle."""
        dx, dy = target[0] - state[X], target[1] - state[Y]
        c, s = math.cos(state[YAW]), math.sin(state[YAW])
        ahead, left = c * dx + s * dy, -s * dx + c * dy
        if ahead <= 0.0:
            return 0.0
        curvature = 2.0 * left / max(ahead * ahead + left * left, 1e-12)  # 2 sin(alpha) / distance
        max_steer = self.params.max_steering_angle
        return float(np.clip(steering_of(curvature, self.params.wheelbase), -max_steer, max_steer))


def track(
    tracker: Tracker,
    state0: np.ndarray,
    reference: np.ndarray,
    params: VehicleParams | None = None,
    dt: float | None = None,
    lags: bool = False,
) -> np.ndarray:
    """Closed loop: control, step the bicycle model once, repeat; the reference is not re-planned.

    state0: [6] rear-axle state at the time of reference[0]; reference: [T, 3] rear-axle poses at dt
    (default: the tracker's dt). At step k the tracker sees reference[k:] (continued at constant speed
    and yaw rate past its end). Returns states [T+1, 6]; states[k] belongs to the time of reference[k].
    """
    params = params or getattr(tracker, "params", None) or VehicleParams()
    dt = tracker.dt if dt is None else float(dt)
    state = _check_state(state0)
    reference = _check_reference(reference)
    extended = extend_reference(reference, tracker.horizon + 2)
    states = [state]
    for k in range(len(reference)):
        command = tracker.control(state, extended[k:])
        state = step(state, command, dt, params, lags)
        states.append(state)
    return np.stack(states)


__all__ = [
    "LQRTracker",
    "PurePursuit",
    "ReferenceProfiles",
    "Tracker",
    "extend_reference",
    "fit_speed_curvature_profiles",
    "riccati_gain",
    "step_back",
    "track",
]
