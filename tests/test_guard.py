"""The yield guard: hand-worked stops, crossings and followers, and properties over random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.guard import OBJECT_FIELDS, GuardConfig, objects_in_view, objects_of, yield_plan
from boxplan.kinematics import Limits

DT, T = 0.1, 80
EGO = (5.2, 2.3)  # length, width
CAR = (4.5, 2.0)
t = DT * np.arange(1, T + 1)


def straight(speed: float) -> np.ndarray:
    return np.column_stack([speed * t, np.zeros(T), np.zeros(T)])


def car(x: float, y: float, yaw: float = 0.0, speed: float = 0.0) -> list[float]:
    return [x, y, yaw, speed * math.cos(yaw), speed * math.sin(yaw), *CAR]


def left_turn(speed: float, radius: float = 15.0) -> np.ndarray:
    """10 m straight, then a quarter circle to the left, then straight on (+y), at `speed`."""
    s = speed * t
    on_arc = np.clip(s - 10.0, 0.0, 0.5 * math.pi * radius)
    after = np.maximum(s - 10.0 - 0.5 * math.pi * radius, 0.0)
    phi = on_arc / radius
    x = np.minimum(s, 10.0) + radius * np.sin(phi)
    y = radius * (1 - np.cos(phi)) + after
    return np.column_stack([x, y, phi])


def test_stops_behind_a_standing_car_at_the_margin() -> None:
    # Front of the ego stops 2 m (longitudinal_margin) short of the car's rear: centre at
    # 30 - 4.5/2 - 5.2/2 - 2 = 23.15 m. From 10 m/s that needs 3.3 m/s^2 over the 23 m: it brakes at once.
    plan, yielded = yield_plan(straight(10.0), 10.0, np.array([car(30.0, 0.0)]), EGO, DT)
    assert yielded
    assert plan[-1, 0] == pytest.approx(30.0 - 2.25 - 2.6 - 2.0, abs=0.15)
    assert np.all(np.diff(plan[:, 0]) >= -1e-9)
    assert np.abs(plan[:, 1:]).max() == 0.0  # on the raw path, heading kept


def test_a_car_in_the_next_lane_is_passed() -> None:
    plan = straight(10.0)
    out, yielded = yield_plan(plan, 10.0, np.array([car(30.0, 3.5)]), EGO, DT)  # 3.5 m lane spacing
    assert not yielded and out is plan


def test_waits_for_a_crossing_car_then_goes_on() -> None:
    # A car from the left crosses the ego's path at x = 40 m at t = 4 s (10 m/s): the ego at 10 m/s
    # would be there then; it holds back until the car has crossed, then takes up the raw speed again.
    plan, yielded = yield_plan(straight(10.0), 10.0, np.array([car(40.0, 40.0, -math.pi / 2, 10.0)]), EGO, DT)
    assert yielded
    # While the car is within the ego's width plus margins of the path (|y| < 1.15 + 2.25 + 0.5 = 3.9 m,
    # t in 3.61-4.39 s), the ego's front stays short of the car's near side: x + 2.6 + 2 <= 40 - 1.0.
    during = (t > 3.62) & (t < 4.38)
    assert np.all(plan[during, 0] <= 40.0 - 1.0 - 2.6 - 2.0 + 1e-6)
    speed = np.diff(plan[:, 0]) / DT
    assert speed[-1] == pytest.approx(10.0, abs=1e-6)  # back at the raw plan's speed


def test_a_car_that_crosses_well_before_is_not_waited_for() -> None:
    # It crosses x = 40 at t = 1 s; the ego gets there at 4 s.
    out, yielded = yield_plan(straight(10.0), 10.0, np.array([car(40.0, 10.0, -math.pi / 2, 10.0)]), EGO, DT)
    assert not yielded


def test_first_come_leaves_a_later_crossing_car_to_give_way() -> None:
    # A car from the left comes within 3.9 m of the path at x = 40 m at t = 5.11 s; the ego at 10 m/s
    # clears the stretch's far end (40 + 5.6 m) at 4.56 s, less than pass_gap ahead, so by default it
    # waits. Where traffic reacts (first_come = 1 s) it is on the stretch (from 34.4 m, at 3.44 s) more
    # than 1 s before the car comes, and the car is left to give way.
    crossing = np.array([car(40.0, 55.0, -math.pi / 2, 10.0)])
    _, waits = yield_plan(straight(10.0), 10.0, crossing, EGO, DT)
    plan, yielded = yield_plan(straight(10.0), 10.0, crossing, EGO, DT, GuardConfig(first_come=1.0))
    assert waits and not yielded and np.array_equal(plan, straight(10.0))
    _, late = yield_plan(straight(10.0), 10.0, np.array([car(40.0, 45.0, -math.pi / 2, 10.0)]), EGO, DT,
                         GuardConfig(first_come=1.0))
    assert late  # it comes at 4.11 s: the ego is on the stretch only 0.67 s before


def test_a_faster_car_from_behind_is_left_to_keep_clear() -> None:
    out, yielded = yield_plan(straight(10.0), 10.0, np.array([car(-10.0, 0.0, 0.0, 15.0)]), EGO, DT)
    assert not yielded


def test_a_stopped_plan_that_would_clear_a_later_crossing_is_not_held() -> None:
    # The plan stands; with resume it starts up at follow_accel (s = t^2 / 2). A car crossing 7 m ahead
    # is within its width of the path from t = 7.02 s: the started plan is past the stretch's far end
    # (7 + 5.6 m) by 5.02 s, more than pass_gap (1.5 s) before, so the car does not hold it.
    standing = np.zeros((T, 3))
    road = np.column_stack([np.arange(0.0, 100.0, 1.0), np.zeros(100)])
    free, _ = yield_plan(standing, 0.0, np.zeros((0, OBJECT_FIELDS)), EGO, DT, ahead=road, resume=6.0)
    late = np.array([car(7.0, 39.0, -math.pi / 2, 5.0)])
    plan, _ = yield_plan(standing, 0.0, late, EGO, DT, ahead=road, resume=6.0)
    np.testing.assert_allclose(plan, free, atol=1e-9)
    assert plan[-1, 0] == pytest.approx(0.5 * 6.0**2 + 6.0 * 2.0, abs=0.5)  # 6 m/s from 6 s on


def test_follows_a_slower_lead_a_headway_behind() -> None:
    lead = car(30.0, 0.0, 0.0, 5.0)
    plan, yielded = yield_plan(straight(10.0), 10.0, np.array([lead]), EGO, DT)
    assert yielded
    lead_x = 30.0 + 5.0 * t
    gap = lead_x - plan[:, 0]
    speed = np.diff(np.concatenate([[0.0], plan[:, 0]])) / DT
    # Centres at least half lengths + margin + 1 s (headway) of the ego's own speed apart, every step.
    assert np.all(gap >= 2.25 + 2.6 + 2.0 + 1.0 * speed - 1e-6)
    assert speed[-20:].mean() == pytest.approx(5.0, abs=0.1)  # settles at the lead's speed


def test_yields_on_a_turn_to_an_oncoming_car() -> None:
    # Turning left at 8 m/s, the ego's path meets the lane y = 15 at the end of its arc (x = 25, after
    # 10 + 7.5 pi = 33.6 m: at 4.2 s); a car coming down that lane at 10 m/s gets there at 4.2 s too.
    plan = left_turn(8.0)
    oncoming = car(25.0 + 10.0 * 4.2, 15.0, math.pi, 10.0)
    out, yielded = yield_plan(plan, 8.0, np.array([oncoming]), EGO, DT)
    assert yielded
    # Every guarded pose lies on the raw path (the path is kept; only the timing changes).
    d = np.hypot(out[:, None, 0] - plan[None, :, 0], out[:, None, 1] - plan[None, :, 1]).min(axis=1)
    assert d.max() < 8.0 * DT


def test_follows_a_lead_that_drives_off_on_along_the_road() -> None:
    # The network plans 2 m/s (16 m in 8 s); the car 15 m ahead drives off at 8 m/s. The plan speeds up
    # at follow_accel toward the lead's speed, on along the road past its own end, never closer than the
    # margins plus the headway, never faster than the lead.
    lead = car(15.0, 0.0, 0.0, 8.0)
    road = np.column_stack([np.arange(0.0, 100.0, 1.0), np.zeros(100)])
    follow = GuardConfig(follow=True)
    plan, changed = yield_plan(straight(2.0), 2.0, np.array([lead]), EGO, DT, follow, ahead=road)
    assert changed
    speed = np.diff(np.concatenate([[0.0], plan[:, 0]])) / DT
    assert np.diff(speed).max() <= follow.follow_accel * DT + 1e-9
    assert speed.max() <= 8.0 + 1e-6
    assert speed[59] == pytest.approx(2.0 + 6.0 * 1.0, abs=1e-6) and speed[-1] == pytest.approx(8.0)  # 6 s at 1 m/s^2
    assert plan[-1, 0] > 16.0 + 20.0  # well past the raw plan's end
    assert np.all(15.0 + 8.0 * t - plan[:, 0] >= 2.25 + 2.6 + 2.0 + 8.0 * 1.0 - 1e-6)
    # Without the road ahead it follows only as far as the raw plan's own path; with follow off, not at all.
    alone, _ = yield_plan(straight(2.0), 2.0, np.array([lead]), EGO, DT, follow)
    assert alone[-1, 0] == pytest.approx(16.0)
    off, changed = yield_plan(straight(2.0), 2.0, np.array([lead]), EGO, DT, ahead=road)  # the default: off
    assert not changed


def test_braking_respects_the_limits_where_it_can() -> None:
    plan, _ = yield_plan(straight(10.0), 10.0, np.array([car(45.0, 0.0)]), EGO, DT)
    s = np.concatenate([[0.0], plan[:, 0]])
    v = np.concatenate([[10.0], np.diff(s) / DT])
    assert np.diff(v).min() / DT >= -GuardConfig().decel - 1e-6


def test_objects_of_takes_the_agents_valid_now() -> None:
    history = np.zeros((3, 4, 5))
    history[:, -1] = [[1, 2, 0.1, 3, 4], [5, 6, 0.2, 7, 8], [9, 9, 0.3, 9, 9]]
    valid = np.array([[True] * 4, [True, True, True, False], [False, False, False, True]])
    sizes = np.array([[4.0, 2.0], [5.0, 2.5], [1.0, 1.0]])
    rows = objects_of(history, valid, sizes)
    np.testing.assert_array_equal(rows, [[1, 2, 0.1, 3, 4, 4.0, 2.0], [9, 9, 0.3, 9, 9, 1.0, 1.0]])


@settings(max_examples=60, deadline=None)
@given(
    speed=st.floats(0.0, 20.0),
    n=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
)
def test_never_ahead_of_the_raw_plan_unless_following_and_mirror_symmetric(speed: float, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    plan = left_turn(max(speed, 0.5))
    objects = np.column_stack([
        rng.uniform(-10, 60, n), rng.uniform(-20, 40, n), rng.uniform(-math.pi, math.pi, n),
        rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(0.5, 6, n), rng.uniform(0.5, 2.5, n),
    ])
    out, _ = yield_plan(plan, speed, objects, EGO, DT, GuardConfig(follow=False), Limits())
    raw_arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(np.vstack([[0, 0], plan[:, :2]]), axis=0).T))])
    out_arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(np.vstack([[0, 0], out[:, :2]]), axis=0).T))])
    assert np.all(out_arc <= raw_arc + 1e-6)
    mirror = np.array([1.0, -1.0, -1.0])
    flipped = objects * np.array([1, -1, -1, 1, -1, 1, 1])
    for config in (GuardConfig(), GuardConfig(follow=True)):
        out, _ = yield_plan(plan, speed, objects, EGO, DT, config)
        out_m, _ = yield_plan(plan * mirror, speed, flipped, EGO, DT, config)
        np.testing.assert_allclose(out_m, out * mirror, atol=1e-9)


def test_objects_in_view_are_the_valid_agents_near_the_ego_in_its_frame() -> None:
    from tests.conftest import straight_scenario

    scenario = straight_scenario(steps=50, agents=3, yaw=0.5)  # agents 12, 24, 36 m ahead at 10 m/s
    valid = scenario.agents_valid.copy()
    valid[1, 20] = False
    scenario = scenario.with_tracks(agents_valid=valid)
    rows = objects_in_view(scenario, 20, radius=30.0)  # the third is 36 m away
    assert rows.shape == (1, OBJECT_FIELDS)
    np.testing.assert_allclose(rows[0, :5], [12.0, 0.0, 0.0, 10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(rows[0, 5:], scenario.agents_size[0, :2])


def test_a_guard_table_configures_or_disables_the_guard(tmp_path) -> None:
    from boxplan.eval.run_config import RunConfig

    path = tmp_path / "run.toml"
    path.write_text("[guard]\nheadway = 2.0\n")
    assert RunConfig.from_toml(path).guard == GuardConfig(headway=2.0)
    path.write_text("[guard]\nenabled = false\n")
    assert RunConfig.from_toml(path).guard is None
    path.write_text("[guard]\nheadwey = 2.0\n")
    with pytest.raises(ValueError, match=r"\[guard\].*headwey"):
        RunConfig.from_toml(path)
    path.write_text("[guard]\ndecel = 9.0\n")
    with pytest.raises(ValueError, match=r"\[guard\].*decel"):
        RunConfig.from_toml(path)


@settings(max_examples=60, deadline=None)
@given(
    plan=st.lists(st.tuples(st.floats(-5, 60), st.floats(-20, 20), st.floats(-3.2, 3.2)), min_size=T, max_size=T),
    speed=st.floats(0.0, 30.0),
    n=st.integers(0, 5),
    seed=st.integers(0, 2**31 - 1),
)
def test_any_plan_comes_back_finite_on_its_own_path(plan: list, speed: float, n: int, seed: int) -> None:
    # Arbitrary raw plans (standing, zigzagging, going backwards) against arbitrary objects: the control
    # path gets a finite [T, 3] plan whose points lie on the raw plan's polyline from the origin.
    raw = np.asarray(plan, dtype=np.float64)
    rng = np.random.default_rng(seed)
    objects = np.column_stack([
        rng.uniform(-10, 60, n), rng.uniform(-20, 20, n), rng.uniform(-math.pi, math.pi, n),
        rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), rng.uniform(0.3, 12, n), rng.uniform(0.3, 3, n),
    ])
    out, _ = yield_plan(raw, speed, objects, EGO, DT)
    assert out.shape == (T, 3) and np.isfinite(out).all()
    points = np.vstack([[0.0, 0.0], raw[:, :2]])
    a, b = points[:-1], points[1:]
    ab = b - a
    u = np.clip(((out[:, None, :2] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12)[None], 0, 1)
    distance = np.hypot(*(out[:, None, :2] - (a[None] + u[..., None] * ab[None])).transpose(2, 0, 1)).min(axis=1)
    assert distance.max() < 1e-6


def test_a_plan_it_stopped_comes_back_up_to_the_speed_the_car_had() -> None:
    # The network plans standing (the car stood behind something that has gone); with the car's recent
    # 6 m/s the guard brings the plan back up at follow_accel along the road ahead, and keeps it behind
    # a car standing 40 m ahead; without `resume` it stays standing.
    standing = np.zeros((T, 3))
    road = np.column_stack([np.arange(0.0, 100.0, 1.0), np.zeros(100)])
    plan, changed = yield_plan(standing, 0.0, np.zeros((0, OBJECT_FIELDS)), EGO, DT, ahead=road, resume=6.0)
    assert changed
    speed = np.diff(np.concatenate([[0.0], plan[:, 0]])) / DT
    assert np.diff(speed).max() <= GuardConfig().follow_accel * DT + 1e-9
    assert speed[-1] == pytest.approx(6.0, abs=1e-6) and speed.max() <= 6.0 + 1e-9
    blocked, _ = yield_plan(standing, 0.0, np.array([car(40.0, 0.0)]), EGO, DT, ahead=road, resume=6.0)
    assert blocked[-1, 0] <= 40.0 - 2.25 - 2.6 - 2.0 + 1e-6
    still, changed = yield_plan(standing, 0.0, np.zeros((0, OBJECT_FIELDS)), EGO, DT, ahead=road)
    assert not changed and np.all(still == 0.0)


def test_the_simulators_policy_remembers_the_cars_fastest_recent_speed() -> None:
    from types import SimpleNamespace

    from boxplan.eval.policies import PlannerPolicy
    from boxplan.planner import EgoState

    features = SimpleNamespace(tracked=False)
    planner = SimpleNamespace(features=features, refiner=None, dt=0.1, guard=GuardConfig(resume_window=0.3))
    policy = PlannerPolicy(planner)
    got = [policy.resume(EgoState(v, 0.0, 0.0)) for v in (5.0, 3.0, 1.0, 0.0, 0.0)]
    assert got == [5.0, 5.0, 5.0, 3.0, 1.0]  # the last 0.3 s: three steps
    planner.guard = GuardConfig(resume_window=0.0)  # off
    assert policy.resume(EgoState(9.0, 0.0, 0.0)) == 0.0
