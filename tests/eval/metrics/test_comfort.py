"""ego_is_comfortable and kinematic feasibility on hand-made trajectories with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics import comfort_from_signals, ego_is_comfortable, kinematic_feasibility
from boxplan.kinematics import Limits
from tests.eval.metrics.scenes import DT, PARAMS, circle, straight

T = 80


def failing(result) -> set[str]:
    return {name for name, check in result.checks.items() if not check.passed[0]}


def test_constant_3_mps2_acceleration_fails_longitudinal_comfort_only() -> None:
    r = ego_is_comfortable(straight(2.0, T, accel=3.0), DT)
    np.testing.assert_allclose(r.lon_accel.values, 3.0, atol=1e-6)
    assert failing(r) == {"lon_accel"}  # 3 > 2.40; jerk, lateral and yaw signals are zero
    assert not r.comfortable[0] and r.score[0] == 0.0
    assert not r.lon_accel.within.any()


def test_braking_within_bound_passes_and_hard_braking_fails() -> None:
    assert ego_is_comfortable(straight(30.0, T, accel=-4.0), DT).comfortable[0]  # -4.0 > -4.05
    assert failing(ego_is_comfortable(straight(30.0, T, accel=-4.1), DT)) == {"lon_accel"}


def test_one_rad_per_second_turn_fails_yaw_rate_only() -> None:
    r = ego_is_comfortable(circle(radius=2.0, speed=2.0, steps=T), DT)  # yaw rate 1 rad/s, lateral 2 m/s^2
    np.testing.assert_allclose(r.yaw_rate.values, 1.0, atol=1e-6)
    np.testing.assert_allclose(r.yaw_accel.values, 0.0, atol=1e-6)
    assert failing(r) == {"yaw_rate"}


def test_fast_corner_fails_lateral_acceleration() -> None:
    # v^2 / R = 100 / 15 = 6.7 m/s^2 > 4.89 (the devkit's simulated lateral acceleration would be 0 here)
    r = ego_is_comfortable(circle(radius=15.0, speed=10.0, steps=T), DT)
    assert "lat_accel" in failing(r)
    np.testing.assert_allclose(r.lat_accel.values, 100.0 / 15.0, rtol=2e-3)
    assert r.yaw_rate.passed[0]  # 0.67 rad/s


def test_gentle_straight_line_passes_every_check() -> None:
    r = ego_is_comfortable(straight(8.0, T, heading=2.5, origin=(40.0, -7.0)), DT)
    assert failing(r) == set()
    assert r.comfortable[0] and r.score[0] == 1.0 and r.within.all()


def test_bounds_are_strict() -> None:
    # a signal sitting exactly on a bound fails (nuPlan compares with < and >)
    n = 20
    heading = np.zeros((1, n))
    limits = Limits()
    at_bound = comfort_from_signals(np.full((1, n), limits.max_lon_accel), np.zeros((1, n)), heading, DT)
    assert not at_bound.lon_accel.passed[0]
    below = comfort_from_signals(np.full((1, n), limits.max_lon_accel - 1e-6), np.zeros((1, n)), heading, DT)
    assert below.lon_accel.passed[0]


def test_heading_wrap_is_not_a_yaw_spike() -> None:
    # a slow left turn through +-pi: unwrapped before differentiation, so no spurious 2 pi jump
    poses = circle(radius=40.0, speed=8.0, steps=T)
    poses[:, 2] = np.angle(np.exp(1j * (poses[:, 2] + math.pi - 0.5)))
    assert ego_is_comfortable(poses, DT).yaw_rate.passed[0]


def test_short_series_cap_the_windows_and_too_short_raises() -> None:
    r = ego_is_comfortable(straight(5.0, 6, accel=1.0), DT)  # windows 8 and 15 capped at 6
    np.testing.assert_allclose(r.lon_accel.values, 1.0, atol=1e-6)
    assert r.comfortable[0]
    with pytest.raises(ValueError, match="at least 4 steps"):
        ego_is_comfortable(straight(5.0, 3), DT)


def test_batch_rows_are_independent() -> None:
    poses = np.stack([straight(2.0, T, accel=3.0), straight(8.0, T)])
    r = ego_is_comfortable(poses, DT)
    assert r.comfortable.tolist() == [False, True]
    assert r.lon_accel.values.shape == (2, T)


@settings(max_examples=20, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-100, 100), st.floats(-100, 100))
def test_comfort_is_invariant_to_rigid_motion(rotation: float, dx: float, dy: float) -> None:
    poses = circle(radius=6.0, speed=5.0, steps=40)
    c, s = math.cos(rotation), math.sin(rotation)
    moved = np.column_stack([
        c * poses[:, 0] - s * poses[:, 1] + dx, s * poses[:, 0] + c * poses[:, 1] + dy,
        np.angle(np.exp(1j * (poses[:, 2] + rotation))),
    ])  # fmt: skip
    a, b = ego_is_comfortable(poses, DT), ego_is_comfortable(moved, DT)
    for name, check in a.checks.items():
        np.testing.assert_allclose(check.values, b.checks[name].values, atol=1e-5, err_msg=name)


# ------------------------------------------------------------------ feasibility


def test_feasible_straight_line() -> None:
    r = kinematic_feasibility(straight(10.0, T), DT)
    assert r.passed[0] and r.feasible.all()
    assert all(float(v.max()) == 0.0 for v in r.violations.values())


def test_speed_and_acceleration_violations_are_the_excess() -> None:
    fast = kinematic_feasibility(straight(35.0, T), DT)
    np.testing.assert_allclose(fast.speed, 5.0, atol=1e-6)  # 35 - 30 m/s
    assert not fast.passed[0]
    pushing = kinematic_feasibility(straight(2.0, T, accel=3.0), DT)
    np.testing.assert_allclose(pushing.lon_accel, 0.6, atol=1e-6)  # 3.0 - 2.40 m/s^2
    assert set(k for k, v in pushing.max_violation().items() if v[0] > 1e-6) == {"lon_accel"}


def test_turn_tighter_than_the_steering_allows() -> None:
    # R = 1.5 m at 3 m/s: curvature (from the kinematics module, regularised by eps = 0.1 m/s)
    # 1/1.5 * 9 / 9.01 exceeds kappa_max = tan(pi/3) / 3.089 = 0.5607 1/m
    r = kinematic_feasibility(circle(radius=1.5, speed=3.0, steps=40), DT)
    expected = (1 / 1.5) * 9.0 / 9.01 - PARAMS.kappa_max
    np.testing.assert_allclose(r.curvature[0, 2:-2], expected, atol=2e-3)
    assert not r.passed[0]
    assert kinematic_feasibility(circle(radius=2.0, speed=3.0, steps=40), DT).curvature.max() == 0.0
