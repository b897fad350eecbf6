"""A car that is already steering: the refiner starts its plan on the turn the car is in."""

from __future__ import annotations

import numpy as np

from boxplan.kinematics import curvature_of_steering, steering_of
from boxplan.refine.qp import QPRefiner, initial_state

from .conftest import DT


def circle(T: int, speed: float, radius: float) -> np.ndarray:
    """[T, 3] centre poses on a left circle of `radius` through the origin (heading +x), at `speed`."""
    angle = np.arange(1, T + 1) * DT * speed / radius
    return np.stack((radius * np.sin(angle), radius * (1.0 - np.cos(angle)), angle), axis=-1)


def test_the_initial_acceleration_carries_the_turn_across_the_heading() -> None:
    # heading 90 degrees (+y), 10 m/s, braking at 1 m/s^2, curvature 0.02 1/m to the left (-x):
    # a_0 = -1 * (0, 1) + 10^2 * 0.02 * (-1, 0) = (-2, -1)
    x0 = initial_state(np.array([[1.0, 2.0, np.pi / 2, 10.0, -1.0]]), np.array([0.02]))
    np.testing.assert_allclose(x0[0], [1.0, 2.0, 0.0, 10.0, -2.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(initial_state(np.array([[0.0, 0.0, 0.0, 3.0, 0.5]]))[0], [0, 0, 3.0, 0, 0.5, 0])


def test_curvature_of_steering_inverts_steering_of() -> None:
    assert abs(float(curvature_of_steering(np.pi / 4, 5.0)) - 0.2) < 1e-12  # tan(45 deg) / 5 m
    kappa = np.array([-0.15, 0.0, 0.01, 0.19])
    np.testing.assert_allclose(curvature_of_steering(steering_of(kappa, 3.089), 3.089), kappa, atol=1e-12)


def test_a_car_on_a_circle_that_says_so_stays_on_it(refiner80: QPRefiner) -> None:
    # 8 m/s on a 40 m circle (a_lat 1.6 m/s^2, well inside every limit): given its curvature the car
    # follows the circle from the first step; told nothing, it starts straight and must steer in first.
    speed, radius = 8.0, 40.0
    raw = circle(80, speed, radius)
    ego = np.array([0.0, 0.0, 0.0, speed, 0.0])
    turning = refiner80.refine(raw, np.append(ego, 1.0 / radius))
    straight = refiner80.refine(raw, ego)

    def off_circle(out) -> np.ndarray:  # noqa: ANN001
        return np.abs(np.hypot(out.positions[0, :, 0], out.positions[0, :, 1] - radius) - radius)

    assert turning.status[0].value == "solved"
    assert off_circle(turning)[:20].max() < 0.02, off_circle(turning)[:20].max()
    assert off_circle(straight)[:20].max() > 2 * off_circle(turning)[:20].max()
    # its first knot's lateral acceleration is the circle's v^2 / R, not zero
    n = np.array([-np.sin(turning.yaw[0, 0]), np.cos(turning.yaw[0, 0])])
    assert abs(turning.accel_xy[0, 0] @ n - speed**2 / radius) < 0.1


def test_a_car_braking_beyond_the_limit_is_planned_from_the_limit() -> None:
    # 8 m/s, braking at -6 m/s^2 (beyond the -4.05 limit), a raw plan that goes on at 8 m/s, held to the
    # comfort bounds (hard_braking=False; by default the car releases at the hard jerk instead,
    # test_hard_braking.py): the plan starts at the limit and unwinds at the jerk limit, so it sheds
    # about 4.05^2 / (2 * 4.13) = 2 m/s, not the 6^2 / (2 * 4.13) = 4.4 m/s that unwinding from -6
    # would; the measured violations still start from the car's own -6 m/s^2.
    refiner80 = QPRefiner(horizon=80, dt=DT, hard_braking=False)
    t = np.arange(1, 81) * DT
    raw = np.stack((8.0 * t, np.zeros(80), np.zeros(80)), axis=-1)
    braking = refiner80.refine(raw, np.array([0.0, 0.0, 0.0, 8.0, -6.0]))
    at_limit = refiner80.refine(raw, np.array([0.0, 0.0, 0.0, 8.0, -4.05]))
    assert braking.status[0].value == "solved"
    np.testing.assert_allclose(braking.positions, at_limit.positions, atol=1e-9)
    assert braking.speed[0].min() > 8.0 - 2.3
    assert braking.ego_state[0, 4] == -6.0 and braking.violations["jerk_lon"][0] > 0.0
