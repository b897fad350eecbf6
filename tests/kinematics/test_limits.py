"""The limit families declared once (boxplan.kinematics.limits): hand-worked excesses, speed's
semantics, the compiled scalar formulas against the array ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from boxplan.kinematics import Limits, VehicleParams, trajectory_derivatives, wrap_angle
from boxplan.kinematics.compiled import wrap
from boxplan.kinematics.derivatives import curvature_of, steering_from_yaw_rate, steering_of
from boxplan.kinematics.limits import LIMIT_FAMILIES, limit_bounds, limit_excess

DT, T = 0.1, 30
PARAMS, LIMITS = VehicleParams(), Limits()


def straight(speed: float, accel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses along x at constant acceleration, and the start state one step before them."""
    t = np.arange(1, T + 1) * DT
    x = speed * t + 0.5 * accel * t * t
    poses = np.stack((x, np.zeros(T), np.zeros(T)), axis=-1)[None]
    return poses, np.array([[0.0, 0.0, 0.0, speed, accel]])


def excess_of(poses: np.ndarray, start: np.ndarray) -> dict[str, float]:
    d = trajectory_derivatives(poses, DT, PARAMS.wheelbase, start=start)
    return {k: float(v.max()) for k, v in limit_excess(d, PARAMS, LIMITS).items()}


def test_every_family_names_a_derivatives_signal_and_has_ordered_bounds() -> None:
    d = trajectory_derivatives(*straight(5.0)[:1], DT, PARAMS.wheelbase)
    bounds = limit_bounds(PARAMS, LIMITS)
    assert tuple(bounds) == LIMIT_FAMILIES
    for name, (low, high) in bounds.items():
        assert hasattr(d, name) and low <= high, name


def test_hand_worked_excesses() -> None:
    over = excess_of(*straight(35.0))  # 5 m/s over the 30 m/s limit, nothing else
    assert over["speed"] == pytest.approx(35.0 - LIMITS.max_speed, abs=1e-9)
    assert all(v == pytest.approx(0.0, abs=1e-9) for k, v in over.items() if k != "speed")
    braking = excess_of(*straight(20.0, accel=-5.0))  # 0.95 m/s^2 beyond min_lon_accel = -4.05
    assert braking["accel_lon"] == pytest.approx(5.0 + LIMITS.min_lon_accel, abs=1e-6)


def test_speed_is_bounded_in_magnitude_so_slow_reversing_holds_it() -> None:
    poses, start = straight(5.0)
    reverse = poses.copy()
    reverse[..., 0] *= -1.0  # backing up at 5 m/s, heading still +x
    start = start.copy()
    start[0, 3] = -5.0
    d = trajectory_derivatives(reverse, DT, PARAMS.wheelbase, start=start)
    assert d.speed.max() < 0.0
    assert limit_excess(d, PARAMS, LIMITS)["speed"].max() == 0.0
    fast = straight(-33.0)
    fast[1][0, 3] = -33.0
    assert excess_of(*fast)["speed"] == pytest.approx(3.0, abs=1e-9)


def test_an_unknown_family_is_refused_by_name() -> None:
    d = trajectory_derivatives(straight(5.0)[0], DT, PARAMS.wheelbase)
    with pytest.raises(ValueError, match="lat_jerk"):
        limit_excess(d, PARAMS, LIMITS, ("lat_jerk",))


def test_the_compiled_wrap_is_the_array_wrap() -> None:
    angles = np.concatenate((np.linspace(-20.0, 20.0, 4001), [math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0]))
    np.testing.assert_array_equal(np.array([wrap(a) for a in angles]), wrap_angle(angles))
    assert wrap(-math.pi) == math.pi and wrap(3 * math.pi) == pytest.approx(math.pi)


def test_steering_of_a_curvature_and_of_a_yaw_rate() -> None:
    assert steering_of(0.1, 3.0) == pytest.approx(math.atan(0.3))
    # a yaw rate of 0.5 rad/s at 10 m/s is a curvature of about 0.05 1/m
    assert steering_from_yaw_rate(0.5, 10.0, 3.0) == pytest.approx(math.atan(3.0 * curvature_of(0.5, 10.0)))
    assert steering_from_yaw_rate(0.5, 0.0, 3.0) == 0.0  # at standstill a yaw rate steers nothing
    # without the standstill softening it is the bicycle's exact atan(L * yaw rate / speed)
    assert steering_from_yaw_rate(0.2, 2.0, 2.5, speed_eps=0.0) == pytest.approx(math.atan(2.5 * 0.1), rel=1e-12)
