"""The refined plan's heading where the plan stops, creeps and sets off again.

The QP's knot velocities point anywhere at walking pace (millimetres of sideways motion); the output
heading follows them as a car would (`qp._driven`). These properties check it with the curvature and
steering rate written here from the headings themselves, and, end to end, with the feasibility metric
that `boxplan report` applies from the driven state.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics.feasibility import kinematic_feasibility
from boxplan.kinematics import Limits, VehicleParams
from boxplan.refine.qp import DrivenSignals, HeadingRule, QPRefiner, _driven

from .conftest import DT

PARAMS, LIMITS = VehicleParams(), Limits()
T = 80
EPS = 0.1
"""m/s, the regulariser of the curvature every metric measures (yaw rate v / (v^2 + EPS^2))."""
WALKING = 0.5
"""m/s, below which the QP's curvature rows are secants through standstill (`LimitValues.speed_floor`)."""


def stop_and_go(v0: float, decel: float, wait: float, accel: float, v_top: float) -> np.ndarray:
    """[T] speeds: braking from v0 at decel to rest, `wait` seconds at rest, then up to v_top at accel."""
    t = np.arange(1, T + 1) * DT
    t_stop = v0 / decel
    braking = np.maximum(v0 - decel * t, 0.0)
    going = np.clip(accel * (t - t_stop - wait), 0.0, v_top)
    return np.where(t < t_stop, braking, going)


def turn_of(yaw: np.ndarray, speed: np.ndarray, yaw0: float = 0.0) -> np.ndarray:
    """[T] the curvature (1/m) a metric reads from headings [T] at speeds [T]: yaw rate v / (v^2 + EPS^2)."""
    steps = np.angle(np.exp(1j * np.diff(np.concatenate(([yaw0], yaw)))))
    return steps / DT * speed / (speed * speed + EPS * EPS)


@st.composite
def profiles(draw):  # noqa: ANN001, ANN201
    speeds = stop_and_go(
        draw(st.floats(0.5, 3.0)), draw(st.floats(1.0, 3.0)), draw(st.floats(0.0, 1.5)),
        draw(st.floats(0.5, 2.4)), draw(st.floats(2.0, 6.0)),
    )  # fmt: skip
    jitter = draw(st.floats(0.0, 0.05))  # m/s of sideways velocity, the QP's at walking pace
    away = draw(st.floats(-0.3, 0.3))  # rad, the direction it sets off in
    seed = draw(st.integers(0, 2**31 - 1))
    return speeds, jitter, away, seed


@settings(max_examples=60, deadline=None)
@given(profiles())
def test_a_stop_and_go_heading_turns_within_the_lock_and_the_steering_rate(case) -> None:  # noqa: ANN001
    """A plan that brakes to rest and sets off up to 0.3 rad to the side, its velocity's direction
    swinging with up to 5 cm/s of sideways velocity below 0.5 m/s (0.46 rad at 0.1 m/s; above, the QP's
    curvature rows are no longer secants through standstill and bound that swing): the heading's
    curvature stays within the lock and changes by no more than the steering rate allows, is 0 at rest,
    and by the end of the plan the heading is the velocity's (no jump where the slow rule ends)."""
    speeds, jitter, away, seed = case
    rule = HeadingRule.of(PARAMS, LIMITS, DT)
    rng = np.random.default_rng(seed)
    course = np.where(np.arange(T) >= int(np.argmin(speeds)), away, 0.0)
    sideways = np.where(speeds >= WALKING, 0.0, rng.uniform(-jitter, jitter, T))
    direction = course + np.arctan2(sideways, speeds)
    vel = (speeds[:, None] * np.stack((np.cos(direction), np.sin(direction)), -1))[None]
    out = DrivenSignals.empty(1, T)
    _driven(vel, np.zeros_like(vel), np.zeros(1), rule, out)
    kappa = turn_of(out.yaw[0], speeds)
    assert np.abs(kappa).max() <= PARAMS.kappa_max + 1e-9
    # steering = atan(wheelbase kappa) changes by at most wheelbase * |d kappa|
    steering_step = PARAMS.wheelbase * np.abs(np.diff(np.concatenate(([0.0], kappa))))
    assert steering_step.max() <= LIMITS.max_steering_rate * DT + 1e-9, int(steering_step.argmax())
    assert np.all(kappa[speeds < EPS] == 0.0)
    assert abs(math.remainder(out.yaw[0, -1] - away, 2 * math.pi)) < 1e-9, (out.yaw[0, -1], away)


def test_a_plan_above_the_slow_rule_keeps_the_velocitys_heading() -> None:
    """At 3 m/s and more from the start, in a curve, the heading is the velocity's own, exactly."""
    t = np.arange(1, T + 1) * DT
    direction = 0.2 * np.sin(t)
    vel = ((3.0 + t)[:, None] * np.stack((np.cos(direction), np.sin(direction)), -1))[None]
    out = DrivenSignals.empty(1, T)
    _driven(vel, np.zeros_like(vel), np.zeros(1), HeadingRule.of(PARAMS, LIMITS, DT), out)
    np.testing.assert_allclose(out.yaw[0], direction, atol=1e-12)


def stop_and_go_plan(v0: float, decel: float, wait: float, accel: float, v_top: float, turn: float, seed: int):
    """A raw plan [T, 3] that brakes to rest, waits and sets off on a curve of curvature `turn`, with
    2 cm and 0.02 rad of jitter, and the ego state [5] it starts from."""
    speeds = stop_and_go(v0, decel, wait, accel, v_top)
    kappa = np.where(np.arange(T) >= int(np.argmin(speeds)), turn, 0.0)
    yaw = np.cumsum(speeds * kappa * DT)
    x, y = np.cumsum(speeds * np.cos(yaw) * DT), np.cumsum(speeds * np.sin(yaw) * DT)
    rng = np.random.default_rng(seed)
    raw = np.stack((x, y, yaw), -1) + rng.normal(0.0, (0.02, 0.02, 0.02), (T, 3))
    return raw, np.array([0.0, 0.0, 0.0, v0, 0.0])


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.tuples(
    st.floats(1.0, 5.0), st.floats(1.0, 3.0), st.floats(0.0, 2.0), st.floats(0.5, 2.4), st.floats(2.0, 5.0),
    st.floats(-0.1, 0.1), st.integers(0, 2**31 - 1),
))  # fmt: skip
def test_a_refined_stop_and_go_plan_holds_the_lateral_limits_from_its_state(refiner80: QPRefiner, case) -> None:  # noqa: ANN001
    """Stop and go on a gentle curve (the yield guard's stops): the refined plan holds the curvature
    and steering-rate limits as the feasibility metric measures them from the state it started in."""
    raw, ego = stop_and_go_plan(*case)
    out = refiner80.refine(raw, ego)
    poses = np.concatenate((out.positions, out.yaw[..., None]), -1)
    f = kinematic_feasibility(poses, DT, start=ego[None], params=PARAMS, limits=LIMITS)
    assert f.curvature.max() <= 1e-6 and f.steering_rate.max() <= 0.02, (out.status, f.max_violation())
