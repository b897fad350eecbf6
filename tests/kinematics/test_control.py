"""Tracking controllers: reference fitting, Riccati gains, closed-loop tracking on the bicycle model."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from hypothesis import example, given, settings
from hypothesis import strategies as st

from boxplan.kinematics import LQRTracker, PurePursuit, VehicleParams, fit_speed_curvature_profiles, track
from boxplan.kinematics.bicycle import ACCEL, ACCEL_TIME_CONSTANT, SPEED, STEER, YAW, step
from boxplan.kinematics.control import extend_reference, riccati_gain, step_back

P = VehicleParams()
DT = 0.1
T = 80  # 8 s
t = np.arange(T) * DT


def straight_reference(v: float = 10.0, heading: float = 0.3) -> np.ndarray:
    return np.stack([v * t * math.cos(heading), v * t * math.sin(heading), np.full(T, heading)], axis=-1)


def arc_reference(radius: float = 40.0, v: float = 10.0) -> np.ndarray:
    yaw = v / radius * t
    return np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), yaw], axis=-1)


def accel_brake_reference(v0: float = 5.0, amp: float = 1.5, period: float = 8.0) -> np.ndarray:
    """a(t) = amp sin(2 pi t / period): speeds up for half the period, then brakes back to v0."""
    w = 2 * math.pi / period
    s = v0 * t + amp / w * (t - np.sin(w * t) / w)
    return np.stack([s, np.zeros(T), np.zeros(T)], axis=-1)


def s_curve_reference(v: float = 8.0) -> np.ndarray:
    """Smoothly varying curvature kappa(s) = 0.03 sin(2 pi s / 60), integrated finely."""
    fine = 20
    s = np.arange(T * fine) * v * DT / fine
    yaw = np.cumsum(0.03 * np.sin(2 * math.pi * s / 60)) * v * DT / fine
    x = np.cumsum(np.cos(yaw)) * v * DT / fine
    y = np.cumsum(np.sin(yaw)) * v * DT / fine
    return np.stack([x, y, yaw], axis=-1)[::fine]


def initial_state(reference: np.ndarray, speed: float, curvature: float = 0.0) -> np.ndarray:
    return np.array([*reference[0], speed, math.atan(P.wheelbase * curvature), 0.0])


REFERENCES = {
    "straight": (straight_reference(), 10.0, 0.0),
    "arc": (arc_reference(), 10.0, 1 / 40.0),
    "s_curve": (s_curve_reference(), 8.0, 0.0),
    "accel_brake": (accel_brake_reference(), 5.0, 0.0),
}


def tracking_error(states: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return np.hypot(*(states[: len(reference), :2] - reference[:, :2]).T)


# --- reference fitting ----------------------------------------------------------------------------


def test_fit_constant_acceleration_is_exact() -> None:
    a, v0 = 1.2, 3.0
    s = v0 * t + 0.5 * a * t**2
    speed, accel, curvature, rate = fit_speed_curvature_profiles(np.stack([s, 0 * s, 0 * s], -1), DT)
    # step k's displacement over dt is the speed at its midpoint; linear speed costs no jerk
    np.testing.assert_allclose(speed, v0 + a * (np.arange(T - 1) + 0.5) * DT, atol=1e-9)
    np.testing.assert_allclose(accel, a, atol=1e-8)
    np.testing.assert_allclose(curvature, 0.0, atol=1e-12)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)


def test_fit_circle() -> None:
    radius, v = 25.0, 10.0
    speed, accel, curvature, _ = fit_speed_curvature_profiles(arc_reference(radius, v), DT)
    chord_speed = 2 * radius * math.sin(v / radius * DT / 2) / DT
    np.testing.assert_allclose(speed, chord_speed, rtol=1e-9)
    np.testing.assert_allclose(accel, 0.0, atol=1e-8)
    # heading change per step v dt / R explained by chord_speed * kappa * dt
    np.testing.assert_allclose(curvature, (v / radius) / chord_speed, rtol=1e-6)


def test_fit_standing_still_is_finite_and_zero() -> None:
    poses = np.tile([[3.0, 4.0, 1.0]], (20, 1))
    for profile in fit_speed_curvature_profiles(poses, DT):
        np.testing.assert_allclose(profile, 0.0, atol=1e-12)


def test_fit_matches_dense_integrator_least_squares() -> None:
    """The banded solve equals nuPlan's form: unknowns (v0, accelerations), (kappa0, curvature rates)."""
    rng = np.random.default_rng(3)
    poses = s_curve_reference()[:30].copy()
    poses += rng.normal(scale=[0.05, 0.05, 0.005], size=poses.shape)
    jerk_penalty, rate_penalty = 1e-4, 1e-2
    speed, accel, curvature, _ = fit_speed_curvature_profiles(poses, DT, jerk_penalty, rate_penalty)

    m = len(poses) - 1
    dyaw = np.angle(np.exp(1j * np.diff(poses[:, 2])))
    mid = poses[:-1, 2] + dyaw / 2
    along = np.diff(poses[:, 0]) * np.cos(mid) + np.diff(poses[:, 1]) * np.sin(mid)
    integrate = np.concatenate([np.ones((m, 1)), np.tril(np.ones((m, m - 1)), -1) * DT], axis=1)
    jerk = np.zeros((m - 2, m))
    jerk[:, 1:] = np.diff(np.eye(m - 1), axis=0) * math.sqrt(jerk_penalty)
    z = np.linalg.lstsq(np.vstack([DT * integrate, jerk]), np.concatenate([along, np.zeros(m - 2)]), rcond=None)[0]
    np.testing.assert_allclose(speed, integrate @ z, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(accel[:-1], z[1:], rtol=1e-6, atol=1e-6)

    rate = np.zeros((m, m))
    rate[1:, 1:] = math.sqrt(rate_penalty) * np.eye(m - 1)
    design = (speed * DT)[:, None] * integrate
    z = np.linalg.lstsq(np.vstack([design, rate]), np.concatenate([dyaw, np.zeros(m)]), rcond=None)[0]
    np.testing.assert_allclose(curvature, integrate @ z, rtol=1e-5, atol=1e-6)


def test_riccati_gain_converges_to_the_infinite_horizon_gain() -> None:
    a = np.array([[1.0, DT], [0.0, 1.0]])
    b = np.array([[0.0], [DT]])
    q, r = np.diag([10.0, 10.0]), np.array([[1.0]])
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k_inf = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    np.testing.assert_allclose(riccati_gain([a] * 2000, [b] * 2000, q, r), k_inf, rtol=1e-8)
    # one step by hand: K = (r + b' q b)^-1 b' q a
    np.testing.assert_allclose(riccati_gain([a], [b], q, r), np.linalg.solve(r + b.T @ q @ b, b.T @ q @ a))
    # two inputs (the matrix solve, not the scalar division)
    b2, r2 = np.array([[DT, 0.0], [0.0, DT]]), np.diag([1.0, 2.0])
    p2 = scipy.linalg.solve_discrete_are(a, b2, q, r2)
    k2 = np.linalg.solve(r2 + b2.T @ p2 @ b2, b2.T @ p2 @ a)
    np.testing.assert_allclose(riccati_gain(np.stack([a] * 2000), np.stack([b2] * 2000), q, r2), k2, rtol=1e-8)


def test_riccati_gain_refuses_mismatched_shapes() -> None:
    q, r = np.eye(2), np.eye(1)
    with pytest.raises(ValueError, match=r"a must be \[H, n, n\]"):
        riccati_gain(np.zeros((3, 3, 3)), np.zeros((3, 2, 1)), q, r)
    with pytest.raises(ValueError, match="n = 2, m = 1"):
        riccati_gain(np.zeros((3, 2, 2)), np.zeros((4, 2, 1)), q, r)

def test_extend_reference_continues_at_constant_speed_and_yaw_rate() -> None:
    arc = arc_reference(30.0, 8.0)
    extended = extend_reference(arc[:50], 30)
    np.testing.assert_allclose(extended[50:], arc[50:], atol=1e-9)
    single = extend_reference(arc[:1], 3)
    np.testing.assert_array_equal(single, np.repeat(arc[:1], 4, axis=0))


# --- closed loop ----------------------------------------------------------------------------------


@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_lqr_tracks_smooth_references_within_30cm(name: str, lags: bool) -> None:
    reference, speed, curvature = REFERENCES[name]
    states = track(LQRTracker(P), initial_state(reference, speed, curvature), reference, P, DT, lags=lags)
    assert states.shape == (T + 1, 6)
    error = tracking_error(states, reference)
    assert error.max() < 0.3, f"{name}: max error {error.max():.3f} m"


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_pure_pursuit_tracks_smooth_references_within_1m(name: str) -> None:
    reference, speed, curvature = REFERENCES[name]
    for lags in (False, True):
        states = track(PurePursuit(P), initial_state(reference, speed, curvature), reference, P, DT, lags=lags)
        error = tracking_error(states, reference)
        assert error.max() < 1.0, f"{name} lags={lags}: max error {error.max():.3f} m"


def test_nuplan_one_step_law_tracks_constant_speed_and_lags_under_acceleration() -> None:
    tracker = LQRTracker(P, method="nuplan")
    straight = REFERENCES["straight"][0]
    assert tracking_error(track(tracker, initial_state(straight, 10.0), straight, P, DT), straight).max() < 1e-6
    arc = REFERENCES["arc"][0]
    assert tracking_error(track(tracker, initial_state(arc, 10.0, 1 / 40), arc, P, DT), arc).max() < 0.5
    # no station feedback: speed lags the accelerating reference, so the position falls behind
    accel = REFERENCES["accel_brake"][0]
    nuplan = tracking_error(track(tracker, initial_state(accel, 5.0), accel, P, DT), accel).max()
    riccati = tracking_error(track(LQRTracker(P), initial_state(accel, 5.0), accel, P, DT), accel).max()
    assert riccati < nuplan


@pytest.mark.parametrize("tracker_cls", [LQRTracker, PurePursuit])
def test_converges_from_a_lateral_offset(tracker_cls: type) -> None:
    reference = straight_reference(8.0, 0.0)
    state0 = np.array([0.0, 1.0, 0.0, 8.0, 0.0, 0.0])  # 1 m to the left
    states = track(tracker_cls(P), state0, reference, P, DT)
    assert abs(states[50:T, 1]).max() < 0.15
    assert abs(states[:, STEER]).max() < P.max_steering_angle


def stop_reference(v0: float = 5.0, decel: float = 1.0) -> tuple[np.ndarray, float]:
    """Braking at `decel` to standstill after v0 / decel seconds, then standing; returns the stop point."""
    speed = np.maximum(v0 - decel * t, 0.0)
    moving = t < v0 / decel
    s = np.where(moving, v0 * t - 0.5 * decel * t**2, v0**2 / (2 * decel))
    assert speed[-1] == 0.0
    return np.stack([s, np.zeros(T), np.zeros(T)], axis=-1), v0**2 / (2 * decel)


@pytest.mark.parametrize(("tracker_cls", "bound"), [(LQRTracker, 0.4), (PurePursuit, 1.0)])
@pytest.mark.parametrize("lags", [False, True])
def test_stops_at_the_end_of_a_braking_reference(tracker_cls: type, bound: float, lags: bool) -> None:
    reference, stop_at = stop_reference()
    states = track(tracker_cls(P), initial_state(reference, 5.0), reference, P, DT, lags=lags)
    assert abs(states[-1, SPEED]) < 0.05
    assert abs(states[-1, 0] - stop_at) < bound  # the P stopping rule creeps on a little
    # (it takes over below 0.2 m/s at gain 0.5 1/s: at most 0.2 / 0.5 = 0.4 m of creep past the stop)
    assert abs(states[:, 1]).max() < 1e-9  # no steering on a straight stop


@pytest.mark.parametrize("accel", [-4.0, -1.0, 1.5])
def test_an_ego_on_a_constant_acceleration_reference_is_commanded_that_acceleration(accel: float) -> None:
    """The ego exactly where the reference is now, at its speed now: no error, so the command is the
    reference's own acceleration (compared with the first step's mean speed, the ego saw a speed error
    of -a dt / 2 and braked 1.16x harder than its plan)."""
    t = np.arange(0, 40) * DT
    s = 20.0 * t + 0.5 * accel * t**2
    reference = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=-1)
    command = LQRTracker(P).control(np.array([0.0, 0.0, 0.0, 20.0, 0.0, accel]), reference)
    assert command[0] == pytest.approx(accel, abs=1e-6)


@pytest.mark.parametrize("tracker_cls", [LQRTracker, PurePursuit])
def test_stopping_rule_near_standstill(tracker_cls: type) -> None:
    tracker = tracker_cls(P)
    still = np.tile([[2.0, 1.0, 0.5]], (T, 1))
    # at rest on a standing reference: nothing to do
    np.testing.assert_allclose(tracker.control(np.array([2.0, 1.0, 0.5, 0.0, 0.0, 0.0]), still), [0.0, 0.0])
    # creeping at 0.1 m/s: P braking -0.5 * (v - 0), no steering, even with a steering angle set
    np.testing.assert_allclose(tracker.control(np.array([2.0, 1.0, 0.5, 0.1, 0.2, 0.0]), still), [-0.05, 0.0])
    states = track(tracker, np.array([2.0, 1.0, 0.5, 0.0, 0.0, 0.0]), still, P, DT)
    np.testing.assert_allclose(states[:, :4], np.tile([2.0, 1.0, 0.5, 0.0], (T + 1, 1)), atol=1e-12)


def test_control_batch_matches_single_calls() -> None:
    tracker = LQRTracker(P)
    references = np.stack([REFERENCES[n][0] for n in sorted(REFERENCES)])
    rng = np.random.default_rng(4)
    states = np.concatenate([references[:, 0] + rng.normal(scale=0.3, size=(4, 3)),
                             rng.uniform(3, 10, (4, 1)), rng.uniform(-0.1, 0.1, (4, 1)), np.zeros((4, 1))], axis=1)
    batch = tracker.control_batch(states, references)
    assert batch.shape == (4, 2)
    for i in range(4):
        np.testing.assert_array_equal(batch[i], tracker.control(states[i], references[i]))


def test_steering_rate_cap() -> None:
    tracker = LQRTracker(P, max_steering_rate=0.1)
    reference = straight_reference(8.0, 0.0)
    command = tracker.control(np.array([0.0, 3.0, 0.0, 8.0, 0.0, 0.0]), reference)  # far off: big rate wanted
    assert command[1] == pytest.approx(-0.1)


@pytest.mark.parametrize("tracker_cls", [LQRTracker, PurePursuit])
def test_short_and_random_references_give_finite_commands(tracker_cls: type) -> None:
    tracker = tracker_cls(P)
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 12, 40):
        reference = np.cumsum(rng.normal(size=(n, 3)), axis=0)
        state = np.array([*reference[0], rng.uniform(0, 10), 0.0, 0.0])
        assert np.isfinite(tracker.control(state, reference)).all()


def test_bad_input_raises() -> None:
    tracker = LQRTracker(P)
    with pytest.raises(ValueError, match=r"state must have shape \[6\]"):
        tracker.control(np.zeros(5), np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"reference must have shape \[T, 3\]"):
        tracker.control(np.zeros(6), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="reference must be finite"):
        tracker.control(np.zeros(6), np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="method must be"):
        LQRTracker(P, method="mpc")
    with pytest.raises(ValueError, match=r"states must be \[B, 6\]"):
        tracker.control_batch(np.zeros((2, 6)), np.zeros((3, 10, 3)))


# --- physical commands: bounds, braking floor, forward only -------------------------------------

TRACKERS = [LQRTracker, PurePursuit]
MAX_ACCEL, MAX_BRAKING = 4.0, 8.0  # the documented defaults


Feed = Callable[[np.ndarray], np.ndarray]
"""The reference a tracker sees at one step, given the state then: [6] -> [T, 3]."""


def closed_loop(
    tracker: LQRTracker | PurePursuit, state: np.ndarray, references: list[Feed], lags: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Step by step with references[k](state) at step k; returns states [K+1, 6] and commands [K, 2]."""
    states, commands = [state], []
    for k in range(len(references)):
        command = tracker.control(state, references[k](state))
        state = step(state, command, DT, P, lags)
        states.append(state)
        commands.append(command)
    return np.stack(states), np.stack(commands)


# a logged future clipped at the end of the log: 10 m/s for 4 s, then the last pose over and over
CLIPPED_LOG = np.stack([np.minimum(np.arange(T + 40), 40) * 1.0, np.zeros(T + 40), np.zeros(T + 40)], axis=-1)
STOP_X = 40.0


def clipped_future(k: int) -> Feed:
    return lambda state: CLIPPED_LOG[k : k + T]


def ego_then_clipped_future(k: int) -> Feed:
    """As the simulator passes it: the ego's own pose first, then the log from the next step on.
    Past the stop point the reference's first step goes back to the stop point."""
    return lambda state: np.vstack([state[None, :3], CLIPPED_LOG[k + 1 : k + 1 + T]])


@pytest.mark.parametrize("tracker_cls", TRACKERS)
@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("feed", ["track", "clipped", "ego_first"])
def test_overshooting_a_reference_that_stops_brakes_and_stays_stopped(tracker_cls: type, lags: bool, feed: str) -> None:
    """Regression: the ego overshot the stop and then reversed (to -2.5 m/s with lags), or, fed its own
    pose first, ran away forwards (LQR +235 m/s, pure pursuit +365 m/s within 8 s); single commands
    reached -50 m/s^2 (LQR) and +-1800 m/s^2 (pure pursuit)."""
    tracker = tracker_cls(P)
    state0 = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    if feed == "track":
        states = track(tracker, state0, CLIPPED_LOG[:T], P, DT, lags=lags)
        commands = states[1:, ACCEL]  # the commands themselves without lags, a running mix of them with
    else:
        feeds = [(clipped_future if feed == "clipped" else ego_then_clipped_future)(k) for k in range(T)]
        states, full = closed_loop(tracker, state0, feeds, lags)
        commands = full[:, 0]
        assert np.all(full[:, 1] == 0.0)  # a straight stop needs no steering
        # nuPlan's stopping rule takes over once both speeds are <= 0.2 m/s, and holds the ego there
        slow = np.nonzero(states[:-1, SPEED] <= tracker.stopping_speed)[0]
        assert len(slow) and slow[0] < 70
        np.testing.assert_allclose(commands[slow[0] :], -0.5 * states[slow[0] : -1, SPEED], atol=1e-12)
    speed = states[:, SPEED]
    assert speed.min() >= -0.1 and speed.max() <= 10.5, (speed.min(), speed.max())
    assert abs(speed[-1]) < 0.2
    assert commands.min() >= -MAX_BRAKING and commands.max() <= MAX_ACCEL
    assert np.all(states[:, 1] == 0.0) and np.all(states[:, 2] == 0.0)
    # it stops past the point, within the shortest braking distance from 10 m/s (6.25 m) plus 3 m
    error = states[: T, 0] - CLIPPED_LOG[:T, 0]
    assert error.max() < 10.0**2 / (2 * MAX_BRAKING) + 3.0
    assert states[-1, 0] >= STOP_X - 0.5


@pytest.mark.parametrize("tracker_cls", TRACKERS)
def test_acceleration_commands_are_clipped_to_the_bounds(tracker_cls: type) -> None:
    reference = straight_reference(10.0, 0.0)
    behind = np.array([-30.0, 0.0, 0.0, 2.0, 0.0, 0.0])  # far behind and slow: full throttle
    ahead = np.array([0.0, 0.0, 0.0, 25.0, 0.0, 0.0])  # far too fast: full braking
    assert tracker_cls(P).control(behind, reference)[0] == MAX_ACCEL
    assert tracker_cls(P).control(ahead, reference)[0] == -MAX_BRAKING
    custom = tracker_cls(P, max_accel=1.5, max_braking=3.0)
    assert custom.control(behind, reference)[0] == 1.5
    assert custom.control(ahead, reference)[0] == -3.0


def test_braking_floor_known_answers() -> None:
    tracker = LQRTracker(P)  # stop_time 0.2 s, accel_time_constant 0.2 s

    def floor(accel: float, speed: float, applied: float) -> float:
        return tracker.floor_braking(accel, np.array([0.0, 0.0, 0.0, speed, 0.0, applied]))
    assert floor(-8.0, 1.0, 0.0) == pytest.approx(-5.0)  # -1 / 0.2
    assert floor(-8.0, 1.0, -4.0) == pytest.approx(-1.0)  # 0.8 m/s of braking still in the actuator
    assert floor(-8.0, 0.5, -4.0) == 0.0  # the lag alone stops it: release the brake
    assert floor(-8.0, -0.5, 0.0) == 0.0  # rolling backwards: never brake further back
    assert floor(-2.0, 20.0, 0.0) == -2.0  # far from a stop the floor does not bind
    assert floor(1.0, 0.0, 0.0) == 1.0
    no_lag = LQRTracker(P, accel_time_constant=0.0, stop_time=0.5)
    assert no_lag.floor_braking(-8.0, np.array([0, 0, 0, 1.0, 0, -4.0])) == pytest.approx(-2.0)


@pytest.mark.parametrize("tracker_cls", TRACKERS)
@pytest.mark.parametrize("lags", [False, True])
def test_a_reference_standing_behind_the_ego_stops_it_without_reversing(tracker_cls: type, lags: bool) -> None:
    behind = np.tile([[-3.0, 0.0, 0.0]], (T, 1))
    tracker = tracker_cls(P)
    at_rest = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(tracker.control(at_rest, behind), [0.0, 0.0])
    states = track(tracker, np.array([0.0, 0.2, 0.0, 3.0, 0.0, 0.0]), behind, P, DT, lags=lags)
    assert states[:, SPEED].min() >= -0.05
    assert abs(states[-1, SPEED]) < 0.05
    assert np.isfinite(states).all() and abs(states[:, 1]).max() < 1.0


@pytest.mark.parametrize("tracker_cls", TRACKERS)
def test_a_reversing_reference_is_not_followed_backwards(tracker_cls: type) -> None:
    """Forward only: a reference going backwards at 2 m/s is read as one that stands; the ego stays put."""
    reversing = straight_reference(-2.0, 0.0)
    states = track(tracker_cls(P), np.zeros(6), reversing, P, DT, lags=True)
    assert abs(states[:, SPEED]).max() < 1e-9
    assert abs(states[:, :2]).max() < 1e-9


def test_forward_only_fit() -> None:
    # a step back then standing: no motion at all, not a reverse speed
    poses = np.zeros((12, 3))
    poses[0, 0] = 1.0
    for profile in fit_speed_curvature_profiles(poses, DT, forward_only=True):
        np.testing.assert_allclose(profile, 0.0, atol=1e-12)
    assert fit_speed_curvature_profiles(poses, DT)[0][0] < -5.0  # the plain fit reads it as reversing
    # forward references are unchanged
    for reference, _, _ in REFERENCES.values():
        for plain, forward in zip(fit_speed_curvature_profiles(reference, DT),
                                  fit_speed_curvature_profiles(reference, DT, forward_only=True), strict=True):
            np.testing.assert_array_equal(plain, forward)


@pytest.mark.parametrize("tracker_cls", TRACKERS)
@pytest.mark.parametrize("lags", [False, True])
def test_rolling_backwards_with_an_offset_recovers(tracker_cls: type, lags: bool) -> None:
    """Low and negative speed: the lateral law stays stable while the speed loop turns the ego forward."""
    reference = straight_reference(3.0, 0.0)
    state0 = np.array([0.0, 0.5, 0.1, -1.0, 0.1, 0.0])
    states = track(tracker_cls(P), state0, reference, P, DT, lags=lags)
    assert np.isfinite(states).all()
    assert states[:, SPEED].min() >= -1.0 - 1e-9
    # converging (slowly at 3 m/s with nuPlan's weights, as from a forward start) and never blowing up
    assert abs(states[:, 1]).max() < 1.0 and abs(states[-20:, 1]).max() < 0.2 and abs(states[-1, 1]) < 0.15
    assert abs(states[-20:, 2]).max() < 0.05
    assert abs(states[-1, SPEED] - 3.0) < 0.1


def test_pure_pursuit_does_not_pursue_a_point_behind() -> None:
    tracker = PurePursuit(P)
    assert tracker._steer_target(np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0]), np.array([-3.0, 1.0, 0.0])) == 0.0
    # ahead and to the left: the arc through it, kappa = 2 y / d^2
    target = tracker._steer_target(np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0]), np.array([4.0, 1.0, 0.0]))
    assert target == pytest.approx(math.atan(P.wheelbase * 2.0 / 17.0))


def test_bad_bounds_raise() -> None:
    for kwargs, field in [({"max_accel": 0.0}, "max_accel"), ({"max_braking": -8.0}, "max_braking"),
                          ({"stop_time": 0.0}, "stop_time"), ({"max_steering_rate": 0.0}, "max_steering_rate"),
                          ({"accel_time_constant": -0.1}, "accel_time_constant")]:
        for tracker_cls in TRACKERS:
            with pytest.raises(ValueError, match=field):
                tracker_cls(P, **kwargs)


def shortest_stop(v0: float, lags: bool, steps: int = 60) -> float:
    """The least distance in which the plant can stop from v0 m/s without reversing, by any commands.

    A linear program over the commands u_k in [-MAX_BRAKING, MAX_ACCEL]: nuPlan's lag a_{k+1} =
    a_k + g (u_k - a_k), g = dt / (dt + tau) (g = 1 without lags), v_{k+1} = v_k + a_{k+1} dt,
    forward-Euler positions x_{k+1} = x_k + v_k dt; v_k >= 0 throughout, at rest with no braking
    left at the end.
    """
    gain = DT / (DT + ACCEL_TIME_CONSTANT) if lags else 1.0
    applied, speed = np.zeros((steps + 1, steps)), np.zeros((steps + 1, steps))  # linear in u
    for k in range(steps):
        applied[k + 1] = (1 - gain) * applied[k]
        applied[k + 1, k] += gain
        speed[k + 1] = speed[k] + DT * applied[k + 1]
    result = scipy.optimize.linprog(
        DT * speed[:steps].sum(axis=0), A_ub=-speed[1:], b_ub=np.full(steps, v0),
        A_eq=np.stack([speed[steps], applied[steps]]), b_eq=[-v0, 0.0], bounds=[(-MAX_BRAKING, MAX_ACCEL)] * steps,
    )
    assert result.status == 0, result.message
    return DT * steps * v0 + float(result.fun)


def stopping_distance_bound(v: float, lags: bool) -> float:
    """v^2 / (2 MAX_BRAKING) + v (tau + dt / 2): the shortest stop of the plant, closed form.

    Under a first-order lag tau the braking builds up as 1 - exp(-t / tau), so the speed trails the
    lag-free one by MAX_BRAKING * tau (exactly, for nuPlan's discrete lag: the sum of B dt (1 - g)^j)
    and the stop takes tau longer: v tau - MAX_BRAKING tau^2 / 2 more metres. Forward Euler moves
    each step at its start speed: v dt / 2 more (plus at most MAX_BRAKING dt^2 / 8 for the last,
    partial step).
    """
    tau = ACCEL_TIME_CONSTANT if lags else 0.0
    return v**2 / (2 * MAX_BRAKING) + v * (tau + DT / 2)


@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("v0", [5.0, 13.5, 21.0])
def test_shortest_stop_includes_the_lag_and_euler_distance(v0: float, lags: bool) -> None:
    """The closed form bounds the exact optimum, and it is tight to the lag's -B tau^2 / 2 (and a few
    cm that releasing the brake with up to +MAX_ACCEL at the end saves under the lag)."""
    best = shortest_stop(v0, lags)
    closed = stopping_distance_bound(v0, lags)
    assert closed - (MAX_BRAKING * ACCEL_TIME_CONSTANT**2 / 2 + 0.06 if lags else 0.0) <= best
    assert best <= closed + MAX_BRAKING * DT**2 / 8
    if lags and v0 == 21.0:  # v^2 / (2 B) + 3 m, the bound the property test had, is out of reach
        assert best > v0**2 / (2 * MAX_BRAKING) + 3.0


# slack (without lags, with lags) in m over the shortest stop; measured 0.73-0.85 and 0.28-0.29 (LQR),
# 1.06-1.08 and 0.32-0.36 (pure pursuit)
@pytest.mark.parametrize(("tracker_cls", "slack"), [(LQRTracker, (0.9, 0.35)), (PurePursuit, (1.2, 0.4))])
@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("v0", [5.0, 13.5, 21.0])
def test_a_reference_that_stops_at_once_is_braked_for_at_once(
    tracker_cls: type, slack: tuple[float, float], lags: bool, v0: float
) -> None:
    """Regression (hypothesis: v0 13.5 m/s, reference at rest after its first step, lags): full braking
    from the first step, and a stop within a few tenths of a metre of the shortest possible one (the
    braking floor's soft end, longer on a lag-free plant, which the floor takes for a lagged one,
    and nuPlan's stopping rule creeping the last 0.2 m/s)."""
    tracker = tracker_cls(P)
    at_rest = np.zeros((80, 3))
    states, commands = closed_loop(tracker, np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0]), [lambda state: at_rest] * 120, lags)
    # full braking down to 4 m/s: below, the floor's soft end (from B (stop_time + tau) = 3.2 m/s) and
    # pure pursuit's speed loop (speed_gain * v < B) ask for less
    fast = states[:-1, SPEED] >= 4.0
    assert fast[0] and np.all(commands[fast, 0] == -MAX_BRAKING)
    best = shortest_stop(v0, lags)
    assert best - 1e-6 <= states[:, 0].max() <= best + (slack[1] if lags else slack[0])
    assert states[:, SPEED].min() >= -0.02 and abs(states[-1, SPEED]) < 0.01


PROPERTY_STEPS = 60


def smooth_reference(v0: float, amp: float, period: float, phase: float, stop_s: float | None,
                     kappa0: float, kappa1: float, kappa_period: float, yaw0: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth speed (v0 + amp sin, >= 0, optionally cut to 0 at stop_s as a clipped log would) on a
    path of smoothly varying curvature (|kappa| <= 0.1), integrated finely.  ([N, 3] poses, [N] speed)."""
    fine = 10
    tt = np.arange(PROPERTY_STEPS * fine) * DT / fine
    speed = np.maximum(v0 + amp * np.sin(2 * math.pi * tt / period + phase), 0.0)
    if stop_s is not None:
        speed[tt >= stop_s] = 0.0
    s = np.cumsum(speed) * DT / fine
    yaw = yaw0 + np.cumsum((kappa0 + kappa1 * np.sin(2 * math.pi * s / kappa_period)) * speed) * DT / fine
    x, y = np.cumsum(speed * np.cos(yaw)) * DT / fine, np.cumsum(speed * np.sin(yaw)) * DT / fine
    return np.stack([x, y, yaw], axis=-1)[::fine], speed[::fine]


@settings(max_examples=25, deadline=None)
@example(  # a reference at rest after 0.03 s, from 13.5 m/s, under the lag: it needs the lag's v tau
    v0=11.0, amp=3.0, period=3.0, phase=1.0, stop_s=0.03125, kappa0=0.0, kappa1=0.0, kappa_period=20.0,
    yaw0=0.0, lateral=0.0, heading=0.0, speed_offset=0.0, steer0=0.0, lags=True, pure_pursuit=False, replan=False,
)
@given(
    v0=st.floats(0.0, 15.0), amp=st.floats(0.0, 3.0), period=st.floats(3.0, 12.0), phase=st.floats(0.0, 6.3),
    stop_s=st.one_of(st.none(), st.floats(0.0, 6.0)), kappa0=st.floats(-0.05, 0.05), kappa1=st.floats(-0.05, 0.05),
    kappa_period=st.floats(20.0, 100.0), yaw0=st.floats(-3.1, 3.1),
    lateral=st.floats(-2.0, 2.0), heading=st.floats(-0.3, 0.3), speed_offset=st.floats(-3.0, 3.0),
    steer0=st.floats(-0.3, 0.3), lags=st.booleans(), pure_pursuit=st.booleans(), replan=st.booleans(),
)
def test_closed_loop_stays_finite_and_bounded(
    v0: float, amp: float, period: float, phase: float, stop_s: float | None, kappa0: float, kappa1: float,
    kappa_period: float, yaw0: float, lateral: float, heading: float, speed_offset: float, steer0: float,
    lags: bool, pure_pursuit: bool, replan: bool,
) -> None:
    """Fed the reference from step k on (as `track` does), or re-planned: the ego's pose, then the
    reference from step k + 1 on."""
    reference, ref_speed = smooth_reference(v0, amp, period, phase, stop_s, kappa0, kappa1, kappa_period, yaw0)
    c, s = math.cos(reference[0, 2]), math.sin(reference[0, 2])
    state0 = np.array([reference[0, 0] - s * lateral, reference[0, 1] + c * lateral, reference[0, 2] + heading,
                       max(ref_speed[0] + speed_offset, -1.0), steer0, 0.0])
    extended = extend_reference(reference, 12)
    if replan:
        feeds = [lambda state, k=k: np.vstack([state[None, :3], extended[k + 1 :]]) for k in range(PROPERTY_STEPS)]
    else:
        feeds = [lambda state, k=k: extended[k:] for k in range(PROPERTY_STEPS)]
    states, commands = closed_loop((PurePursuit if pure_pursuit else LQRTracker)(P), state0, feeds, lags)

    assert np.isfinite(states).all() and np.isfinite(commands).all()
    assert commands[:, 0].min() >= -MAX_BRAKING and commands[:, 0].max() <= MAX_ACCEL
    v_max = max(state0[SPEED], ref_speed.max())
    assert states[:, SPEED].min() >= min(state0[SPEED], 0.0) - 0.1
    assert states[:, SPEED].max() <= v_max + 3.0
    # off by at most the initial offset plus the shortest stop from the top speed (with the lag's and
    # forward Euler's share, `stopping_distance_bound`), plus 3 m
    error = np.hypot(*(states[:PROPERTY_STEPS, :2] - reference[:, :2]).T)
    assert error.max() <= abs(lateral) + stopping_distance_bound(v_max, lags) + 3.0
    # a reference that comes to rest early enough to brake from the top speed: the ego ends at rest
    standing = PROPERTY_STEPS - int(np.nonzero(ref_speed > 0)[0].max(initial=-1)) - 1
    if standing * DT >= v_max / MAX_BRAKING + 1.5:
        assert -0.1 <= states[-1, SPEED] < 0.2


# --- re-planning: reference[0] is the ego's own pose ----------------------------------------------

REPLAN_STEPS = 150  # 15 s
REPLAN_HORIZON = 80
REPLAN_T = np.arange(REPLAN_STEPS + REPLAN_HORIZON + 2) * DT


def replanned(nominal: np.ndarray) -> list[Feed]:
    """As a re-planning caller passes it (nuPlan's planner, the simulator): the ego's pose first, then
    the nominal trajectory from the ego's nominal time index on (step k sees nominal[k + 1 : k + 81])."""
    return [lambda state, k=k: np.vstack([state[None, :3], nominal[k + 1 : k + 1 + REPLAN_HORIZON]])
            for k in range(REPLAN_STEPS)]


def replan_line(heading: float, v: float = 10.0) -> np.ndarray:
    return np.stack([v * REPLAN_T * math.cos(heading), v * REPLAN_T * math.sin(heading),
                     np.full_like(REPLAN_T, heading)], axis=-1)


def replan_circle(radius: float = 40.0, v: float = 10.0) -> np.ndarray:
    yaw = v / radius * REPLAN_T
    return np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.angle(np.exp(1j * yaw))], axis=-1)


@pytest.mark.parametrize("tracker_cls", TRACKERS)
@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("heading", [0.0, 0.3, 2.5])
def test_replanned_constant_speed_holds_its_speed(tracker_cls: type, lags: bool, heading: float) -> None:
    """Regression: fed the ego's pose first, an ego ahead by e read a first step e shorter as an
    acceleration and no station error; the LQR's speed ran away from 10 to 17.5 m/s and pure pursuit
    (whose reference speed came from the same first step) braked to a stop."""
    states, _ = closed_loop(tracker_cls(P), np.array([0.0, 0.0, heading, 10.0, 0.0, 1e-6]),
                            replanned(replan_line(heading)), lags)
    assert abs(states[:, SPEED] - 10.0).max() < 0.05
    assert abs(states[:, YAW] - heading).max() < 1e-6


@pytest.mark.parametrize(("tracker_cls", "bound"), [(LQRTracker, 0.3), (PurePursuit, 1.0)])
@pytest.mark.parametrize("name", ["line", "circle"])
def test_replanned_reference_is_tracked_over_15_s(tracker_cls: type, bound: float, name: str) -> None:
    nominal, curvature = (replan_line(0.3), 0.0) if name == "line" else (replan_circle(40.0), 1 / 40.0)
    state0 = np.array([*nominal[0], 10.0, math.atan(P.wheelbase * curvature), 0.0])
    states, _ = closed_loop(tracker_cls(P), state0, replanned(nominal), lags=True)
    error = np.hypot(*(states[:, :2] - nominal[: REPLAN_STEPS + 1, :2]).T)
    assert error.max() < bound, f"{name}: max error {error.max():.3f} m"
    assert abs(states[:, SPEED] - 10.0).max() < 0.1


@pytest.mark.parametrize("lags", [False, True])
@pytest.mark.parametrize("offset", [-1.0, 1.0])
def test_lqr_converges_onto_a_replanned_log_from_a_station_offset(lags: bool, offset: float) -> None:
    """An ego 1 m behind (-1) or ahead (+1) of the log it re-plans along closes the gap: the station
    error is measured against where the plan says the ego should be now, not against its own pose."""
    heading = 0.3
    log = replan_line(heading)
    state0 = np.array([offset * math.cos(heading), offset * math.sin(heading), heading, 10.0, 0.0, 0.0])
    states, _ = closed_loop(LQRTracker(P), state0, replanned(log), lags)
    station = (states[:, :2] - log[: REPLAN_STEPS + 1, :2]) @ np.array([math.cos(heading), math.sin(heading)])
    assert np.all(np.sign(station) * offset >= -0.02)  # no overshoot to speak of
    assert abs(station[50]) < 0.1 and abs(station[100:]).max() < 0.01  # ~6 cm after 5 s (measured)
    # it closes the gap by a speed change of at most about half a m/s, in the right direction
    assert abs(states[:, SPEED] - 10.0).max() < 0.6
    assert offset * (states[:, SPEED].mean() - 10.0) < 0.0


@pytest.mark.parametrize("tracker_cls", TRACKERS)
@pytest.mark.parametrize("lags", [False, True])
def test_replanned_lateral_offset_converges(tracker_cls: type, lags: bool) -> None:
    """Laterally too the error is to the plan: reference[0] (the ego) shows no lateral error at all."""
    heading = 3.1  # near the wrap at pi
    log = replan_line(heading)
    state0 = np.array([-math.sin(heading), math.cos(heading), heading, 10.0, 0.0, 0.0])  # 1 m to the left
    states, _ = closed_loop(tracker_cls(P), state0, replanned(log), lags)
    lateral = (states[:, :2] - log[: REPLAN_STEPS + 1, :2]) @ np.array([-math.sin(heading), math.cos(heading)])
    assert abs(lateral[50:]).max() < 0.05 and abs(lateral[-1]) < 1e-3
    assert abs(lateral).max() <= 1.0 + 1e-9


def test_fit_with_a_free_first_step_ignores_the_first_pose() -> None:
    """Constant acceleration from step 1 on, the first pose anywhere: step 0 is the continuation."""
    a, v0 = 1.2, 3.0
    s = v0 * t + 0.5 * a * t**2
    poses = np.stack([s, 0 * s, 0 * s], -1)
    moved = poses.copy()
    moved[0] = [-2.0, 0.7, 0.4]  # an ego 2 m behind, off to the side and turned
    speed, accel, curvature, rate = fit_speed_curvature_profiles(moved, DT, free_first_step=True)
    np.testing.assert_allclose(speed, v0 + a * (np.arange(T - 1) + 0.5) * DT, atol=1e-9)
    np.testing.assert_allclose(accel, a, atol=1e-8)
    np.testing.assert_allclose(curvature, 0.0, atol=1e-12)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="at least 4 steps"):
        fit_speed_curvature_profiles(poses[:3], DT, free_first_step=True)


def test_reference_pose_now_is_the_plan_taken_one_step_back() -> None:
    # on a circle the fitted step is exact (up to the 1e-9 curvature ridge): back from arc[1] is arc[0]
    arc = arc_reference(25.0, 10.0)
    speed, _, curvature, _ = fit_speed_curvature_profiles(arc, DT)
    np.testing.assert_allclose(step_back(arc[1], speed[0], curvature[0], DT), arc[0], atol=1e-9)
    # the tracker finds the same pose whatever stands in reference[0]
    tracker = LQRTracker(P)
    replaced = np.vstack([[[3.0, -1.0, 0.2]], arc[1:]])
    np.testing.assert_allclose(tracker.reference_profiles(replaced).pose, arc[0], atol=1e-9)
    np.testing.assert_allclose(tracker.reference_profiles(arc).pose, arc[0], atol=1e-9)
    # an ego ahead of the plan by 0.4 m, pinned to reference[0]: braking, the plan's speed unchanged
    straight = straight_reference(10.0, 0.0)
    ego = np.array([0.4, 0.0, 0.0, 10.0, 0.0, 0.0])
    profiles = tracker.reference_profiles(np.vstack([ego[None, :3], straight[1:]]))
    np.testing.assert_allclose(profiles.speed, 10.0, atol=1e-9)
    np.testing.assert_allclose(profiles.accel, 0.0, atol=1e-8)
    gain = tracker._longitudinal_gain
    assert tracker.control(ego, np.vstack([ego[None, :3], straight[1:]]))[0] == pytest.approx(-gain[0] * 0.4)
