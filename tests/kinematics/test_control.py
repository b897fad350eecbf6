"""Tracking controllers: reference fitting, Riccati gains, closed-loop tracking on the bicycle model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from boxplan.kinematics import LQRTracker, PurePursuit, VehicleParams, fit_speed_curvature_profiles, track
from boxplan.kinematics.bicycle import SPEED, STEER
from boxplan.kinematics.control import extend_reference, riccati_gain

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


@pytest.mark.parametrize(("tracker_cls", "bound"), [(LQRTracker, 0.3), (PurePursuit, 1.0)])
@pytest.mark.parametrize("lags", [False, True])
def test_stops_at_the_end_of_a_braking_reference(tracker_cls: type, bound: float, lags: bool) -> None:
    reference, stop_at = stop_reference()
    states = track(tracker_cls(P), initial_state(reference, 5.0), reference, P, DT, lags=lags)
    assert abs(states[-1, SPEED]) < 0.05
    assert abs(states[-1, 0] - stop_at) < bound  # the P stopping rule creeps on a little
    assert abs(states[:, 1]).max() < 1e-9  # no steering on a straight stop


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
