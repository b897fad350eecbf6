"""QPRefiner: known answers, properties, the back ends and the restart, tracking, input checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from boxplan.kinematics import Limits, VehicleParams, rear_axle_from_center, trajectory_derivatives
from boxplan.refine.qp import QPRefiner, initial_state
from boxplan.refine.result import NOT_CALLED, RefineStatus
from boxplan.refine.samples import random_plans

from .conftest import DT, line

LIMITS, PARAMS = Limits(), VehicleParams()


def test_straight_line_at_constant_speed_comes_back_unchanged(refiner80: QPRefiner) -> None:
    raw, ego = line(80, 10.0, yaw=0.4)
    out = refiner80.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    assert out.solver == ["none"] and out.solver_status[0] == NOT_CALLED  # no limit active: no solver call
    assert np.abs(out.positions[0] - raw[:, :2]).max() < 1e-3
    assert np.abs(out.yaw[0] - 0.4).max() < 1e-4
    assert np.abs(out.speed[0] - 10.0).max() < 1e-3
    assert np.abs(out.acceleration[0]).max() < 1e-2
    assert all(v[0] < 1e-3 for v in out.violations.values())


def test_single_plan_comes_back_with_batch_of_one_and_item_picks_a_plan(refiner30: QPRefiner) -> None:
    raw, ego = random_plans(np.random.default_rng(2), 3, 30, DT, harsh=True)
    out = refiner30.refine(raw, ego)
    one = refiner30.refine(raw[1], ego[1])
    assert one.positions.shape == (1, 30, 2) and one.yaw.shape == (1, 30) and len(one.status) == 1
    picked = out.item(1)
    assert len(picked) == 1 and picked.status == [out.status[1]] and picked.solver == [out.solver[1]]
    np.testing.assert_array_equal(picked.positions[0], out.positions[1])
    np.testing.assert_allclose(one.positions[0], out.positions[1], atol=1e-9)  # batching changes nothing
    assert set(picked.violations) >= {"speed", "accel_lon", "jerk_lon", "accel_lat", "curvature"}
    for name, value in picked.violations.items():
        assert value[0] == pytest.approx(out.violations[name][1], abs=1e-12)
    with pytest.raises(IndexError):
        out.item(3)


def spike_plan(T: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """10 m/s, then one step of +10 m/s^2 (speed 10 -> 11), then 11 m/s."""
    accel = np.zeros(T)
    accel[20] = 10.0
    speed = 10.0 + np.cumsum(accel) * DT
    x = np.cumsum(speed * DT)
    return np.stack((x, np.zeros(T), np.zeros(T)), axis=-1), np.array([0.0, 0.0, 0.0, 10.0, 0.0])


def test_acceleration_spike_comes_back_within_limits(refiner80: QPRefiner) -> None:
    raw, ego = spike_plan()
    assert trajectory_derivatives(raw, DT, start=ego).accel_lon.max() > 4.0  # the raw plan breaks the limit
    out = refiner80.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    assert all(v[0] < 1e-3 for v in out.model_violations.values())
    d = trajectory_derivatives(out.poses(), DT, start=ego)
    assert d.accel_lon.max() <= LIMITS.max_lon_accel + 0.02
    assert d.accel_lon.min() >= LIMITS.min_lon_accel - 0.02
    assert np.abs(d.jerk_lon).max() <= LIMITS.max_abs_lon_jerk + 0.05


def u_turn(T: int = 80, speed: float = 2.0, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """1 s straight, a half circle of `radius` (tighter than 1 / kappa_max), then straight back."""
    s = speed * np.arange(1, T + 1) * DT
    s1, arc = speed * 1.0, np.pi * radius
    poses = np.zeros((T, 3))
    for k, sk in enumerate(s):
        if sk <= s1:
            poses[k] = (sk, 0.0, 0.0)
        elif sk <= s1 + arc:
            phi = (sk - s1) / radius
            poses[k] = (s1 + radius * np.sin(phi), radius * (1 - np.cos(phi)), phi)
        else:
            poses[k] = (s1 - (sk - s1 - arc), 2 * radius, np.pi)
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    return poses, np.array([0.0, 0.0, 0.0, speed, 0.0])


@pytest.mark.parametrize("backend", ["interior", "osqp", "piqp"])
def test_u_turn_tighter_than_the_minimum_radius_keeps_curvature_bound(refiner80: QPRefiner, backend: str) -> None:
    raw, ego = u_turn()
    assert 1.0 > PARAMS.kappa_max  # the raw plan is not drivable
    refiner = refiner80 if backend == "interior" else QPRefiner(horizon=80, dt=DT, backend=backend)
    out = refiner.refine(raw, ego)
    # Relaxed is allowed: the lateral-jerk rows cannot be met on a path this tight.
    assert out.status[0] in (RefineStatus.SOLVED, RefineStatus.SOLVED_RELAXED)
    assert out.model_violations["curvature"][0] < 1e-3
    assert np.abs(out.curvature[0]).max() <= PARAMS.kappa_max * 1.02
    measured = trajectory_derivatives(out.poses(), DT, start=ego).curvature
    assert np.abs(measured).max() <= PARAMS.kappa_max * 1.05


def test_reported_violations_match_a_recomputation_with_kinematics(refiner30: QPRefiner) -> None:
    raw, ego = random_plans(np.random.default_rng(5), 6, 30, DT, harsh=True)
    out = refiner30.refine(raw, ego)
    d = trajectory_derivatives(out.poses(), DT, PARAMS.wheelbase, start=ego)
    expect = {
        "speed": np.maximum(np.maximum(d.speed - LIMITS.max_speed, -d.speed), 0).max(-1),
        "accel_lon": np.maximum(np.maximum(d.accel_lon - LIMITS.max_lon_accel, LIMITS.min_lon_accel - d.accel_lon), 0).max(-1),
        "jerk_lon": np.maximum(np.abs(d.jerk_lon) - LIMITS.max_abs_lon_jerk, 0).max(-1),
        "accel_lat": np.maximum(np.abs(d.accel_lat) - LIMITS.max_abs_lat_accel, 0).max(-1),
        "curvature": np.maximum(np.abs(d.curvature) - PARAMS.kappa_max, 0).max(-1),
        "yaw_rate": np.maximum(np.abs(d.yaw_rate) - LIMITS.max_abs_yaw_rate, 0).max(-1),
        "steering_rate": np.maximum(np.abs(d.steering_rate) - LIMITS.max_steering_rate, 0).max(-1),
    }
    for name, value in expect.items():
        np.testing.assert_allclose(out.violations[name], value, atol=1e-9, err_msg=name)


def test_model_violations_are_the_linearised_limits_at_the_solution(refiner30: QPRefiner) -> None:
    """Recompute the QP's own limits from the returned vectors by hand (first pass: the reference)."""
    raw, ego = random_plans(np.random.default_rng(6), 3, 30, DT, harsh=True)
    out = refiner30.refine(raw, ego)
    _, theta, _, _ = refiner30.reference(raw, ego)
    t = np.stack((np.cos(theta), np.sin(theta)), -1)
    acc = np.concatenate((initial_state(ego)[:, None, 4:6], out.accel_xy), axis=1)
    a_lon = (acc * t).sum(-1)
    jerk_lon = np.diff(a_lon, axis=1) / DT
    # The QP aims `margin` inside the limits: on speed and acceleration (the initial state's) grown in
    # as (t / 1 s)^2, on jerk in full from the first knot.
    inside = 1.0 - refiner30.margin * np.minimum(1.0, (np.arange(1, 31) * DT) ** 2)
    over = np.maximum(np.abs(jerk_lon) - LIMITS.max_abs_lon_jerk * (1.0 - refiner30.margin), 0).max(-1)
    np.testing.assert_allclose(out.model_violations["jerk_lon"], over, atol=1e-9)
    a_max = np.maximum(a_lon[:, 1:] - LIMITS.max_lon_accel * inside, LIMITS.min_lon_accel * inside - a_lon[:, 1:])
    np.testing.assert_allclose(out.model_violations["accel_lon"], np.maximum(a_max, 0).max(-1), atol=1e-9)
    speed = (out.velocity * t[:, 1:]).sum(-1)
    v_over = np.maximum(np.maximum(speed - LIMITS.max_speed * inside, -speed), 0).max(-1)
    np.testing.assert_allclose(out.model_violations["speed"], v_over, atol=1e-9)


def test_worst_violations_reduce_the_model_violations(refiner30: QPRefiner) -> None:
    """The compiled reduction is the per-family maximum and the largest compliance-scaled excess."""
    rng = np.random.default_rng(8)
    pb = refiner30.problem
    raw, ego = random_plans(rng, 4, 30, DT, harsh=True)
    _, theta, vref, _ = refiner30.reference(raw, ego)
    bounds = pb.limits.bounds(vref)
    vel, acc = rng.normal(0, 8, (4, 30, 2)), rng.normal(0, 6, (4, 30, 2))  # limits broken here and there
    x0 = initial_state(ego)
    excess = pb.model_violations(vel, acc, x0, theta, bounds)
    worst, scaled = pb.worst_violations(excess)
    r_up, r_lo = pb.limit_values(vel, acc, x0, theta, bounds.beta)
    np.testing.assert_array_equal(excess, np.maximum(np.maximum(r_up - bounds.hi, bounds.lo - r_lo), 0.0))
    assert (excess > 0).any() and (excess == 0).any()
    np.testing.assert_array_equal(worst, excess.max(axis=2))
    np.testing.assert_array_equal(scaled, (excess * pb.scale).max(axis=(1, 2)))


def test_reference_heading_is_held_where_the_raw_plan_stops(refiner30: QPRefiner) -> None:
    """At a stop the raw heading and the positions' jitter are noise: the linearisation and the tracking
    frames keep the heading the plan came with."""
    T = 30
    rng = np.random.default_rng(0)
    t = np.minimum(np.arange(1, T + 1) * DT, 1.0)
    x = 3.0 * t - 1.5 * t**2  # braking from 3 m/s at 3 m/s^2 to a stop at 1 s, then standing still
    yaw = np.where(np.arange(T) < 10, 0.0, rng.normal(0.0, 0.3, T))
    y = np.where(np.arange(T) < 10, 0.0, rng.normal(0.0, 0.01, T))  # 1 cm jitter at the stop
    raw = np.stack((x, y, yaw), axis=-1)
    tracking, theta, vref, _ = refiner30.reference(raw[None], np.array([[0.0, 0.0, 0.0, 3.0, 0.0]]))
    stopped = np.flatnonzero(vref[0] < refiner30.problem.limits.speed_floor) + 1
    assert len(stopped) > 10
    np.testing.assert_allclose(theta[0, stopped], 0.0, atol=0.03)  # 1 cm over the 1 m chord
    np.testing.assert_allclose(tracking.heading[0], 0.0, atol=0.03)


plans = st.tuples(
    st.integers(0, 2**31 - 1),
    st.booleans(),
    st.floats(-5.0, 35.0),  # initial speed: may break [0, v_max]
    st.floats(-8.0, 5.0),  # initial acceleration: may break the limits
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plans)
def test_output_is_always_finite_and_never_raises(refiner30: QPRefiner, case: tuple[int, bool, float, float]) -> None:
    seed, harsh, v0, a0 = case
    raw, ego = random_plans(np.random.default_rng(seed), 2, 30, DT, harsh=harsh)
    ego[:, 3], ego[:, 4] = v0, a0
    out = refiner30.refine(raw, ego)
    for field in (out.positions, out.yaw, out.speed, out.acceleration, out.curvature, out.velocity, out.accel_xy):
        assert np.all(np.isfinite(field))
    assert all(np.all(np.isfinite(v)) for v in out.violations.values())
    assert len(out.status) == 2


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**31 - 1), st.booleans())
def test_every_limit_holds_when_the_hard_problem_is_feasible(refiner30, cvxpy30_hard, seed: int, harsh: bool) -> None:
    from boxplan.refine.reference import one_plan  # the reference needs the [reference] extra

    raw, ego = random_plans(np.random.default_rng(seed), 1, 30, DT, harsh=harsh)
    x0 = initial_state(ego)
    tracking, theta, vref, coupling = refiner30.reference(raw, ego)
    hard = cvxpy30_hard.solve(x0[0], one_plan(tracking, 0), theta[0], vref[0], coupling[0])
    if hard.status != "optimal":
        return  # the property says nothing about infeasible hard problems
    out = refiner30.refine(raw, ego)
    assert out.status == [RefineStatus.SOLVED]
    worst = {k: float(v[0]) for k, v in out.model_violations.items()}
    assert max(worst.values()) <= 1e-3, worst


@pytest.mark.parametrize("primary", ["interior", "osqp"])
def test_piqp_back_end_and_the_restart_give_the_same_plans(primary: str) -> None:
    raw, ego = random_plans(np.random.default_rng(8), 4, 30, DT, harsh=True)
    first = QPRefiner(horizon=30, dt=DT, backend=primary).refine(raw, ego)
    piqp_out = QPRefiner(horizon=30, dt=DT, backend="piqp").refine(raw, ego)
    # One iteration: every solve of the primary solver that needs one fails and goes to the restart (piqp).
    rescued = QPRefiner(horizon=30, dt=DT, backend=primary, max_iter=1, interior_max_iter=1).refine(raw, ego)
    needs_solver = [b for b in range(4) if first.solver[b] != "none"]
    assert needs_solver and all(first.solver[b] == primary for b in needs_solver)
    assert all(rescued.solver[b] == "piqp" for b in needs_solver)
    assert all(piqp_out.solver[b] == "piqp" for b in needs_solver)
    assert np.abs(first.positions - piqp_out.positions).max() < 0.01
    np.testing.assert_allclose(rescued.positions, piqp_out.positions, atol=1e-6)


def test_second_sqp_pass_relinearises_and_still_holds_the_limits() -> None:
    raw, ego = random_plans(np.random.default_rng(9), 3, 30, DT, harsh=False)
    two = QPRefiner(horizon=30, dt=DT, sqp_passes=2).refine(raw, ego)
    one = QPRefiner(horizon=30, dt=DT, sqp_passes=1).refine(raw, ego)
    assert all(s == RefineStatus.SOLVED for s in two.status)
    assert max(float(v.max()) for v in two.model_violations.values()) <= 1e-3
    assert np.abs(two.positions - one.positions).max() < 0.5  # a refinement of the same plan


def test_refined_plan_is_tracked_by_lqr_on_the_bicycle_model(refiner80: QPRefiner) -> None:
    control = pytest.importorskip("boxplan.kinematics.control")
    raw, ego = random_plans(np.random.default_rng(11), 8, 80, DT, harsh=False)
    # Moving plans: near standstill the LQR's stopping rule lags (a 2.6 m/s plan that slows down
    # ends 0.53 m behind after 8 s, all of it along the track); that is the tracker's regime, not the QP's.
    moving = np.nonzero(ego[:, 3] >= 5.0)[0][:3]
    raw, ego = raw[moving], ego[moving]
    out = refiner80.refine(raw, ego)
    assert all(s != RefineStatus.FALLBACK_CLAMP for s in out.status), out.status
    for b in range(len(moving)):
        centre = np.concatenate((ego[b : b + 1, :3], out.poses()[b]), axis=0)  # t0, dt .. 8 s
        rear = rear_axle_from_center(centre, PARAMS)
        state0 = np.array([rear[0, 0], rear[0, 1], rear[0, 2], ego[b, 3], 0.0, ego[b, 4]])
        tracker = control.LQRTracker(PARAMS, DT)
        states = control.track(tracker, state0, rear, PARAMS, DT)
        error = np.hypot(*(states[: len(rear), :2] - rear[:, :2]).T)
        assert error.max() < 0.5, f"plan {b}: tracking error {error.max():.3f} m"


@pytest.mark.parametrize(
    "raw_shape, ego_shape, field",
    [((30, 2), (5,), "raw"), ((2, 29, 3), (2, 5), "raw"), ((2, 30, 3), (3, 5), "ego_state"), ((30, 3), (4,), "ego_state")],
)
def test_wrongly_shaped_input_is_refused_by_name(refiner30: QPRefiner, raw_shape, ego_shape, field) -> None:
    with pytest.raises(ValueError, match=field):
        refiner30.refine(np.zeros(raw_shape), np.zeros(ego_shape))


def test_non_finite_input_is_refused_before_solving(refiner30: QPRefiner) -> None:
    raw, ego = line(30, 5.0)
    bad = raw.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="raw"):
        refiner30.refine(bad, ego)
    ego_bad = ego.copy()
    ego_bad[3] = np.inf
    with pytest.raises(ValueError, match="ego_state"):
        refiner30.refine(raw, ego_bad)


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="backend"):
        QPRefiner(horizon=10, backend="gurobi")
    with pytest.raises(ValueError, match="soft=False"):
        QPRefiner(horizon=10, soft=False)  # the interior point keeps every limit soft
    with pytest.raises(ValueError, match="sqp_passes"):
        QPRefiner(horizon=10, sqp_passes=4)


def test_hard_braking_comes_back_strictly_inside_its_bound() -> None:
    """nuPlan's comfort checks are strict (-4.05 < a): a refined plan must not ride the bound. A raw
    plan braking at 6 m/s^2: with comfort braking only (the default) it brakes near -4.05 and strictly
    inside it; with hard braking (it asks to brake harder than comfort) past -4.05, strictly inside the
    hard bound."""
    from boxplan.kinematics import trajectory_derivatives

    t = np.arange(1, 81) * 0.1
    v = np.maximum(20.0 - 6.0 * t, 0.0)  # braking at 6 m/s^2, beyond the -4.05 bound
    x = np.cumsum(v) * 0.1
    raw = np.column_stack([x, np.zeros(80), np.zeros(80)])
    ego = np.array([0.0, 0.0, 0.0, 20.0, 0.0])
    for refiner, bound in ((QPRefiner(), LIMITS.min_lon_accel), (QPRefiner(hard_braking=True), LIMITS.hard_min_lon_accel)):
        out = refiner.refine(raw, ego)
        poses = np.column_stack([out.positions[0], out.yaw[0]])
        accel = trajectory_derivatives(poses, 0.1, start=ego).accel_lon
        assert accel.min() > bound
        assert accel.min() < 0.9 * LIMITS.min_lon_accel  # it does brake near the comfort bound, or past it
    assert out.hard_braking is not None and out.hard_braking[0] and accel.min() < LIMITS.min_lon_accel


def test_a_raw_plan_that_backs_up_is_refined_to_a_stop_not_a_reversal(refiner80: QPRefiner) -> None:
    """Forward at 5 m/s, braking to rest at 3 s, then backing up at 2 m/s: the car cannot reverse, so the
    refined plan stops and stays, heading unchanged (the reference heading used to flip by pi there)."""
    t = np.arange(1, 81) * DT
    s = np.where(t <= 3.0, 5.0 * t - 5.0 / 6.0 * t**2, 7.5 - 2.0 * (t - 3.0))  # v = 5 - 5t/3, then -2 m/s
    raw = np.stack((s, np.zeros(80), np.zeros(80)), axis=-1)
    ego = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    out = refiner80.refine(raw, ego)
    assert out.status[0] == RefineStatus.SOLVED
    along = out.velocity[0, :, 0]  # heading 0: the x velocity is the signed speed
    assert along.min() > -0.05  # never backs up
    assert np.abs(out.yaw[0]).max() < 0.05
    measured = trajectory_derivatives(out.poses(), DT, start=ego)
    assert measured.accel_lon.min() >= LIMITS.min_lon_accel - 0.05
    assert np.abs(measured.jerk_lon).max() <= LIMITS.max_abs_lon_jerk + 0.1


def test_each_plan_takes_the_arrays_of_its_chosen_pass() -> None:
    """`passes.take` gathers every per-plan array from the pass each plan chose (here plan 0: the first)."""
    from boxplan.refine.passes import PassResult, take
    from boxplan.refine.problem import Bounds

    def one_pass(value: float, solver: str) -> PassResult:
        full = np.full((2, 3, 4), value)
        return PassResult(np.full((2, 5), value), np.full(2, int(value)), [solver] * 2, np.full((2, 4), value),
                     np.full((2, 2, 4), value), Bounds(full, full + 1, full + 2))

    x, status, solver, theta, coupling, bounds = take([one_pass(1.0, "a"), one_pass(2.0, "b")], np.array([0, 1]))
    for a in (x, theta, coupling, bounds.lo, bounds.hi - 1, bounds.beta - 2):
        assert np.all(a[0] == 1.0) and np.all(a[1] == 2.0)
    assert status.tolist() == [1, 2] and solver == ["a", "b"]


def test_the_heading_at_walking_pace_turns_no_faster_than_the_steering_allows() -> None:
    """At 0.2 m/s a velocity whose direction swings by +-0.5 rad from knot to knot (millimetres of
    sideways motion): the output heading's curvature, as every metric measures it (yaw rate v / (v^2 +
    0.1^2)), stays within HEADING_LIMIT_SHARE of the lock and changes by at most that share of the
    steering rate's step; at 3 m/s the heading is the velocity's own."""
    from boxplan.refine.qp import (
        HEADING_LIMIT_SHARE,
        SPEED_FOR_LIMITED_HEADING,
        DrivenSignals,
        HeadingRule,
        _driven,
    )

    T, kappa_max, step = 40, PARAMS.kappa_max, LIMITS.max_steering_rate * DT / PARAMS.wheelbase
    for v in (0.2, 3.0):
        angle = 0.5 * (-1.0) ** np.arange(T)
        vel = v * np.stack((np.cos(angle), np.sin(angle)), -1)[None]
        out = DrivenSignals.empty(1, T)
        _driven(vel, np.zeros_like(vel), np.zeros(1), HeadingRule.of(PARAMS, LIMITS, DT), out)
        yaw = out.yaw
        if v > 2.0 * SPEED_FOR_LIMITED_HEADING:
            np.testing.assert_allclose(yaw[0], angle, atol=1e-12)
            continue
        kappa = np.diff(np.concatenate(([0.0], yaw[0]))) / DT * v / (v * v + 0.01)
        assert np.abs(kappa).max() <= HEADING_LIMIT_SHARE * kappa_max + 1e-12
        assert np.abs(np.diff(np.concatenate(([0.0], kappa)))).max() <= HEADING_LIMIT_SHARE * step + 1e-12
