"""The refined plan keeps to the raw plan's path: the speed profile is what gives.

Raw plans here are drivable paths (curvature and its rate within what the car can do at the speeds
involved) driven with speed profiles the car may not be able to follow from its state: gaps of up to
15 m/s, stops harder than the braking limit, starts from rest. Path fidelity is measured with
geometry written here (numpy): the distance from each refined position to the raw polyline, continued
straight along the raw plan's final heading (a car faster than its plan drives past the plan's end).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from boxplan.kinematics import Limits, VehicleParams
from boxplan.refine.path import RawPath
from boxplan.refine.qp import QPRefiner
from boxplan.refine.result import RefineStatus

from .conftest import DT

LIMITS, PARAMS = Limits(), VehicleParams()
T = 80
FIDELITY = 0.3
"""m: how far from a drivable raw path a refined position may be."""
MEASURED_TOL = dict(speed=0.05, accel_lon=0.05, jerk_lon=0.1, accel_lat=0.05, curvature=0.005, yaw_rate=0.01, steering_rate=0.05)
"""How far the measured (finite-difference) limits may be exceeded, in the limits' units (2 to 7 % of
the limit: the QP's rows are the limits linearised at a reference motion)."""


def drive(speed_at, kappa_at, substeps: int = 20) -> np.ndarray:
    """Poses [T, 3] at dt..T dt of a unicycle from the origin (heading +x) driven at speed_at(t) along
    a path of curvature kappa_at(s) (exact to the substep's midpoint rule)."""
    h = DT / substeps
    x = y = yaw = s = 0.0
    out = []
    for i in range(1, T * substeps + 1):
        v = speed_at((i - 0.5) * h)
        k = kappa_at(s + 0.5 * v * h)
        mid = yaw + 0.5 * v * h * k
        x, y, yaw, s = x + v * h * np.cos(mid), y + v * h * np.sin(mid), yaw + v * h * k, s + v * h
        if i % substeps == 0:
            out.append((x, y, yaw))
    return np.array(out)


def clothoid(kappa: float, start: float, rate: float):  # noqa: ANN201
    """Curvature 0 up to arc length `start`, then changing at `rate` 1/m^2 until it reaches `kappa`."""
    return lambda s: np.sign(kappa) * min(abs(kappa), max(0.0, s - start) * rate)


PAST_END = 10.0
"""m past the raw path's end within which the path is continued straight for the fidelity check: a car
faster than a plan that stops drives past the plan's end, where the plan says no more than its last
direction, and a few metres of jittered path fix that direction only to about a hundredth of a radian."""


def distance_to_path(positions: np.ndarray, raw: np.ndarray, end_heading: float) -> np.ndarray:
    """[T] distance of each position [T, 2] to the polyline origin -> raw[:, :2], continued straight
    along the heading the raw path ends with (the jitter-free one); beyond PAST_END metres past the end
    0.02 m per metre further is forgiven (the plan goes on straight there, in a direction known only
    so well)."""
    u = np.array([np.cos(end_heading), np.sin(end_heading)])
    line = np.concatenate(([[0.0, 0.0]], raw[:, :2], [raw[-1, :2] + 1000.0 * u]))
    a, b = line[:-1], line[1:]
    d = b - a
    w = np.einsum("pij,ij->pi", positions[:, None] - a[None], d) / np.maximum((d * d).sum(-1), 1e-12)
    nearest = a[None] + np.clip(w, 0.0, 1.0)[..., None] * d[None]
    distance = np.sqrt(((positions[:, None] - nearest) ** 2).sum(-1)).min(axis=1)
    beyond = np.maximum((positions - raw[-1, :2]) @ u - PAST_END, 0.0)
    return np.maximum(distance - 0.02 * beyond, 0.0)


def drivable_plan(v0: float, v_raw: float, stop_decel: float | None, kappa_share: float, curve_start: float, seed: int):
    """A raw plan at v_raw (braking to rest at stop_decel m/s^2 if given) along a path that turns with
    kappa_share of the tightest curvature the car can drive at max(v0, v_raw), entered by a clothoid
    gentle enough for the steering rate there; 1 cm and 0.01 rad of jitter.  -> (raw [T, 3], ego [5],
    the path's heading at its end without the jitter)."""
    top = max(v0, v_raw, 1.0)
    kappa_drivable = min(0.8 * PARAMS.kappa_max, 0.7 * LIMITS.max_abs_lat_accel / top**2, 0.7 * LIMITS.max_abs_yaw_rate / top)
    rate = 0.4 * LIMITS.max_steering_rate / (PARAMS.wheelbase * top)  # steering rate 0.4x the limit at the top speed
    if stop_decel is None:
        speed_at = lambda t: v_raw  # noqa: E731
    else:
        speed_at = lambda t: max(v_raw - stop_decel * t, 0.0)  # noqa: E731
    raw = drive(speed_at, clothoid(kappa_share * kappa_drivable, curve_start, rate))
    end_heading = float(raw[-1, 2])
    rng = np.random.default_rng(seed)
    raw[:, :2] += rng.normal(0.0, 0.01, (T, 2))
    raw[:, 2] += rng.normal(0.0, 0.01, T)
    return raw, np.array([0.0, 0.0, 0.0, v0, 0.0]), end_heading


@st.composite
def plans(draw):  # noqa: ANN001, ANN201
    v0 = draw(st.floats(0.0, LIMITS.max_speed))
    v_raw = draw(st.floats(max(0.0, v0 - 15.0), min(LIMITS.max_speed, v0 + 15.0)))
    stop = draw(st.one_of(st.none(), st.floats(1.0, 6.0)))  # braking harder than the limit allowed
    kappa_share = draw(st.floats(-1.0, 1.0))
    curve_start = draw(st.floats(0.0, 30.0))
    seed = draw(st.integers(0, 2**31 - 1))
    return v0, v_raw, stop, kappa_share, curve_start, seed


@pytest.fixture(scope="module")
def refiner() -> QPRefiner:
    return QPRefiner(horizon=T, dt=DT)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plans())
def test_a_drivable_path_is_kept_whatever_the_speed_gap(refiner: QPRefiner, case) -> None:  # noqa: ANN001
    raw, ego, end = drivable_plan(*case)
    # a raw path shorter than a metre that creeps without stopping has no direction of its own (its 1 cm
    # jitter decides it): a car that cannot slow to it continues along that direction (README, known limitations)
    assume(np.hypot(*(raw[-1, :2] - raw[0, :2])) >= 1.0)
    out = refiner.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED], (case, out.status)
    far = distance_to_path(out.positions[0], raw, end).max()
    assert far < FIDELITY, (case, far)


def test_a_curving_stop_overshot_ends_in_the_plans_own_yaw() -> None:
    """A 3 m path that curves to 0.07 rad and stops, from a car 1 m/s faster that overshoots it by metres
    (braking at the comfort bounds only: hard_braking=False): past the stop the car goes on in the raw
    plan's yaw there (hypothesis found 0.32 m off when the end tangent was fitted to the jittered
    positions alone)."""
    raw, ego, end = drivable_plan(6.0, 5.0, 4.0, 1.0, 0.0, 2)
    out = QPRefiner(horizon=T, dt=DT, hard_braking=False).refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    assert np.hypot(*(out.positions[0, -1] - raw[-1, :2])) > 3.0  # it does overshoot
    assert distance_to_path(out.positions[0], raw, end).max() < 0.1


def test_a_stops_raw_yaw_sets_the_paths_end_unless_its_positions_disagree() -> None:
    """Positions that stop 4 m ahead along +x (too short a path to fit its end tangent well): the path
    ends, and goes on past its end, in the raw yaw at the stop (0.05 rad), but a raw yaw 0.5 rad off
    where the positions go is not trusted (the fitted direction, 0)."""
    raw = np.zeros((T, 3))
    raw[:, 0] = np.minimum(np.arange(1, T + 1) * DT * 2.0, 4.0)
    ego = np.array([[0.0, 0.0, 0.0, 5.0, 0.0]])
    for yaw, end in ((0.05, 0.05), (0.5, 0.0)):
        raw[:, 2] = np.where(raw[:, 0] >= 4.0, yaw, 0.0)
        path = RawPath.of(raw[None], ego, DT)
        n = path.count[0]
        assert path.vertex_heading[0, n - 1] == path.vertex_heading[0, n] == pytest.approx(end, abs=1e-9)
        np.testing.assert_allclose(path.vertex_heading[0, : n // 2], 0.0, atol=1e-9)  # bent only near the end
        past = path.at(np.full((1, T), 14.0))  # matched 10 m past the stop: the frame turns with the plan's yaw
        np.testing.assert_allclose(past.heading[0], end, atol=1e-9)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plans())
def test_mirroring_the_raw_plan_and_the_state_mirrors_the_refined_plan(refiner: QPRefiner, case) -> None:  # noqa: ANN001
    raw, ego, _ = drivable_plan(*case)
    mirror = raw * np.array([1.0, -1.0, -1.0])
    ego_mirror = ego * np.array([1.0, -1.0, -1.0, 1.0, 1.0])
    out, out_mirror = refiner.refine(raw, ego), refiner.refine(mirror, ego_mirror)
    assert out_mirror.status == out.status
    np.testing.assert_allclose(out_mirror.positions[0], out.positions[0] * np.array([1.0, -1.0]), atol=1e-6)
    np.testing.assert_allclose(out_mirror.yaw[0], -out.yaw[0], atol=1e-6)
    np.testing.assert_allclose(out_mirror.speed[0], out.speed[0], atol=1e-6)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**31 - 1), st.floats(-1.0, 1.0))
def test_a_plan_slower_than_the_car_is_followed_later_on_its_path_not_beside_it(refiner: QPRefiner, seed: int, bend: float) -> None:
    """highway-env merge-v0: the car at 30 m/s, the raw plan at 20 m/s, straight or gently bent. The car
    cannot brake that hard: it runs ahead of the plan, on the plan's path (no S-swerve)."""
    raw, ego, end = drivable_plan(30.0, 20.0, None, 0.2 * bend, 20.0, seed)
    out = refiner.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    assert distance_to_path(out.positions[0], raw, end).max() < FIDELITY
    along = np.cumsum(np.linalg.norm(np.diff(np.concatenate(([[0.0, 0.0]], out.positions[0])), axis=0), axis=1))
    assert along[29] > 20.0 * 3.0 + 5.0  # at 3 s well ahead of the plan's 60 m: the speed gave, not the path
    measured = out.violations
    assert measured["accel_lon"][0] <= MEASURED_TOL["accel_lon"] and measured["jerk_lon"][0] <= MEASURED_TOL["jerk_lon"]


def test_the_merge_swerve_case_stays_within_a_lane_marking_of_the_plan(refiner: QPRefiner) -> None:
    """The exact case of the S-swerve: a straight 20 m/s plan from 30 m/s with 1 cm jitter."""
    raw, ego, _ = drivable_plan(30.0, 20.0, None, 0.0, 0.0, 0)
    out = refiner.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    assert np.abs(out.positions[0, :, 1]).max() < 0.05  # the raw plan is on y = 0 to 1 cm
    assert out.speed[0, -1] == pytest.approx(20.0, abs=1.0)


def test_a_plan_at_the_speed_limit_from_the_speed_limit_is_solved_and_holds_it(refiner: QPRefiner) -> None:
    t = np.arange(1, T + 1) * DT
    raw = np.stack((LIMITS.max_speed * t, np.zeros(T), np.zeros(T)), axis=-1)
    out = refiner.refine(raw, np.array([0.0, 0.0, 0.0, LIMITS.max_speed, 0.0]))
    assert out.status == [RefineStatus.SOLVED]
    assert out.violations["speed"][0] == 0.0 and out.speed[0].max() <= LIMITS.max_speed
    assert out.speed[0, -1] > 0.985 * LIMITS.max_speed  # the margin grows in; it does not brake away


SPEED_CASES = {
    "stop from 10 m/s": (lambda t: max(10.0 - 2.0 * t, 0.0), lambda s: 0.0, 10.0),
    "standstill": (lambda t: 0.0, lambda s: 0.0, 0.0),
    "start from rest": (lambda t: min(1.0 * t, 5.0), lambda s: 0.0, 0.0),
    "creep at 0.3 m/s": (lambda t: 0.3, lambda s: 0.0, 0.3),
    "creep into a turn at 0.5 m/s": (lambda t: 0.5, clothoid(0.4, 0.2, 0.5), 0.5),
    "tight turn at 3 m/s": (lambda t: 3.0, clothoid(0.45, 2.0, 0.04), 3.0),
    "turn at 5 m/s": (lambda t: 5.0, clothoid(0.16, 3.0, 0.02), 5.0),
    "turn at 8 m/s": (lambda t: 8.0, clothoid(0.06, 5.0, 0.005), 8.0),
    "slalom at 6 m/s": (lambda t: 6.0, lambda s: 0.1 * np.sin(s / 8.0), 6.0),
    "braking into a turn, 8 to 4 m/s": (lambda t: max(8.0 - 1.5 * t, 4.0), clothoid(0.25, 15.0, 0.02), 8.0),
    "braking in a turn, 10 to 3 m/s": (lambda t: max(10.0 - 3.0 * t, 3.0), clothoid(0.12, 8.0, 0.01), 10.0),
    "at the speed limit, gentle curve": (lambda t: 30.0, clothoid(0.004, 20.0, 0.0001), 30.0),
    "up to the speed limit from 26 m/s": (lambda t: min(26.0 + 2.0 * t, 30.0), lambda s: 0.0, 26.0),
    "20 m/s from rest into a bend": (lambda t: 15.0, clothoid(0.02, 10.0, 0.001), 0.0),
}


@pytest.mark.parametrize("name", list(SPEED_CASES))
def test_every_speed_is_solved_and_holds_the_measured_limits(refiner: QPRefiner, name: str) -> None:
    """Measured from the start state with boxplan.kinematics, the way every metric measures a plan."""
    speed_at, kappa_at, v0 = SPEED_CASES[name]
    raw = drive(speed_at, kappa_at)
    end = float(raw[-1, 2])
    rng = np.random.default_rng(0)
    raw[:, :2] += rng.normal(0.0, 0.01, (T, 2))
    raw[:, 2] += rng.normal(0.0, 0.01, T)
    out = refiner.refine(raw, np.array([0.0, 0.0, 0.0, v0, 0.0]))
    assert out.status == [RefineStatus.SOLVED]
    over = {k: float(v[0]) for k, v in out.violations.items() if v[0] > MEASURED_TOL[k]}
    assert not over, over
    assert distance_to_path(out.positions[0], raw, end).max() < FIDELITY
