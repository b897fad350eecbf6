"""highway-env world and recorder: controls, kinematic consistency, map reading, determinism, quirks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from boxplan.scene.frames import wrap_angle
from boxplan.scene.highway_env_world import (
    HighwayWorld,
    action_from_controls,
    controls_from_action,
    env_config,
    idm_constants,
    make_env,
    read_map,
)
from boxplan.scene.readers.highway import episode_seed, record_highway
from boxplan.scene.scenario import AgentType, MapType, Scenario

DT = 0.1
MAX_SLIP = math.atan(math.tan(math.pi / 3) / 2)  # bicycle slip at highway-env's largest steering angle
EMPTY_HIGHWAY = {"vehicles_count": 0, "initial_lane_id": 1}


def assert_same_scenario(a: Scenario, b: Scenario) -> None:
    for name in (
        "timestamps",
        "ego",
        "ego_valid",
        "ego_size",
        "agents",
        "agents_valid",
        "agents_size",
        "agents_type",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.agent_ids == b.agent_ids
    assert [f.id for f in a.map_features] == [f.id for f in b.map_features]
    for fa, fb in zip(a.map_features, b.map_features):
        np.testing.assert_array_equal(fa.polyline, fb.polyline)


def tracks(s: Scenario) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(s.ego, s.ego_valid)] + [(s.agents[i], s.agents_valid[i]) for i in range(s.num_agents)]


def step_pairs(states: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States at t [k, 5] and displacements to t+1 [k, 2] over consecutive valid steps."""
    ok = valid[:-1] & valid[1:]
    return states[:-1][ok], (states[1:, :2] - states[:-1, :2])[ok]


# ---------------------------------------------------------------------------------------------
# Controls
# ---------------------------------------------------------------------------------------------


def test_controls_map_linearly_onto_the_action_box() -> None:
    np.testing.assert_allclose(action_from_controls(5.0, math.pi / 4), [1.0, 1.0])
    np.testing.assert_allclose(action_from_controls(-2.5, -math.pi / 8), [-0.5, -0.5])
    np.testing.assert_allclose(action_from_controls(12.0, -3.0), [1.0, -1.0])  # clipped
    assert controls_from_action(np.array([0.4, -0.2])) == pytest.approx((2.0, -0.2 * math.pi / 4))
    with pytest.raises(ValueError, match="finite"):
        action_from_controls(float("nan"), 0.0)


def test_zero_action_keeps_speed_and_lane_on_an_empty_highway() -> None:
    world = HighwayWorld("highway-v0", duration_s=3.0, config=EMPTY_HIGHWAY)
    world.reset(0)
    while not world.done:
        world.step(np.zeros(2))
    s = world.scenario()
    assert world.end_reason == "duration" and s.num_steps == 31 and s.num_agents == 0
    np.testing.assert_allclose(np.hypot(s.ego[:, 3], s.ego[:, 4]), 25.0)
    np.testing.assert_allclose(s.ego[:, 1], 4.0)  # lane 1's centre line
    np.testing.assert_allclose(s.ego[:, 2], 0.0)
    np.testing.assert_allclose(np.diff(s.ego[:, 0]), 25.0 * DT)


def test_one_control_step_follows_the_kinematic_bicycle() -> None:
    world = HighwayWorld("highway-v0", duration_s=1.0, config=EMPTY_HIGHWAY)
    world.reset(0)
    x, y, yaw, vx, vy = world.scenario().ego[0]
    v = math.hypot(vx, vy)
    world.step_controls(2.0, 0.1)
    beta = math.atan(math.tan(0.1) / 2)
    # Explicit Euler about the box centre, wheelbase = length = 5 m.
    expected_xy = [x + v * DT * math.cos(yaw + beta), y + v * DT * math.sin(yaw + beta)]
    expected_yaw = yaw + v * math.sin(beta) / 2.5 * DT
    ego = world.scenario().ego[1]
    np.testing.assert_allclose(ego[:2], expected_xy, atol=1e-12)
    assert ego[2] == pytest.approx(expected_yaw, abs=1e-12)
    assert math.hypot(ego[3], ego[4]) == pytest.approx(v + 2.0 * DT, abs=1e-12)


def test_bad_actions_and_calls_are_refused() -> None:
    world = HighwayWorld("highway-v0", duration_s=1.0, config=EMPTY_HIGHWAY)
    with pytest.raises(RuntimeError, match="reset"):
        world.step(np.zeros(2))
    world.reset(0)
    with pytest.raises(ValueError, match=r"shape \[2\]"):
        world.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"shape \[2\]"):
        world.step(None)
    expert = HighwayWorld("merge-v0", expert=True, duration_s=1.0)
    expert.reset(0)
    with pytest.raises(ValueError, match="expert"):
        expert.step(np.zeros(2))
    with pytest.raises(ValueError, match="env_name"):
        make_env("parking-v0")
    with pytest.raises(ValueError, match="action"):
        env_config(10.0, {"action": {"type": "DiscreteMetaAction"}})
    with pytest.raises(ValueError, match="episodes"):
        record_highway("merge-v0", 0)
    with pytest.raises(ValueError, match="duration_s"):
        record_highway("merge-v0", 1, duration_s=0.0)


# ---------------------------------------------------------------------------------------------
# Episode ends
# ---------------------------------------------------------------------------------------------


def test_hitting_a_stopped_car_ends_the_episode_as_a_crash() -> None:
    world = HighwayWorld("highway-v0", duration_s=5.0, config=EMPTY_HIGHWAY)
    world.reset(0)
    ego = world.ego
    world.env.road.vehicles.append(
        Vehicle(world.env.road, ego.position + [20.0, 0.0], heading=0.0, speed=0.0)
    )
    while not world.done:
        world.step(np.zeros(2))
    s = world.scenario()
    assert world.end_reason == "crash" and s.metadata["crashed"]
    # 20 m gap minus one car length at 25 m/s: contact during the step that ends near 0.6 s.
    assert 0.5 <= s.timestamps[-1] <= 0.8
    # The stopped car appears at step 1 (added after the first record) and stays.
    assert s.num_agents == 1 and not s.agents_valid[0, 0] and s.agents_valid[0, 1:].all()
    assert s.agents_type[0] == AgentType.CAR


def test_leaving_the_road_ends_the_episode_off_road() -> None:
    world = HighwayWorld("highway-v0", duration_s=5.0, config={"vehicles_count": 0, "initial_lane_id": 0})
    world.reset(0)
    while not world.done:
        info = world.step_controls(0.0, -math.pi / 4)  # hard turn towards -y, over lane 0's edge at y = -2
    s = world.scenario()
    assert world.end_reason == "off_road" and not info.on_road
    assert s.ego[-1, 1] < -3.0 and np.all(s.ego[:-1, 1] >= -3.0)  # edge at -2 plus the 1 m margin


# ---------------------------------------------------------------------------------------------
# Recording
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def roundabout() -> Scenario:
    return record_highway("roundabout-v0", 1, seed=0, duration_s=6.0, progress=False)[0]


@pytest.fixture(scope="module")
def merge() -> Scenario:
    return record_highway("merge-v0", 1, seed=0, duration_s=4.0, progress=False)[0]


def test_merge_and_roundabout_record_despite_their_reward_bug(roundabout: Scenario, merge: Scenario) -> None:
    for s, env in ((roundabout, "roundabout-v0"), (merge, "merge-v0")):
        assert s.source == f"highway-env:{env}" and s.metadata["end_reason"] == "duration"
        np.testing.assert_allclose(s.timestamps, np.arange(s.num_steps) * DT)
        assert s.num_agents >= 1 and s.map_features and s.drivable_areas


def test_the_unwrapped_envs_do_crash_on_array_actions() -> None:
    """Why the reward-safe subclass exists (highway-env 1.12.1): `action in [0, 2]` on an ndarray."""
    import gymnasium

    for name in ("merge-v0", "roundabout-v0"):
        with pytest.raises(ValueError, match="ambiguous"):
            gymnasium.make(name, config=env_config(5.0), render_mode=None)


def test_speeds_from_positions_match_the_recorded_speeds(roundabout: Scenario, merge: Scenario) -> None:
    for s in (roundabout, merge):
        for states, valid in tracks(s):
            now, moved = step_pairs(states, valid)
            # Euler: the position moves by the speed at the start of the step.
            np.testing.assert_allclose(
                np.linalg.norm(moved, axis=1) / DT, np.hypot(now[:, 3], now[:, 4]), atol=1e-9
            )


def heading_errors(s: Scenario) -> np.ndarray:
    """|direction of travel - recorded heading| over moving steps of every track; also checks that
    the recorded velocity lies along the heading (heading = atan2(vy, vx))."""
    errors = []
    for states, valid in tracks(s):
        now, moved = step_pairs(states, valid)
        moving = np.hypot(now[:, 3], now[:, 4]) > 1.0
        travel = np.arctan2(moved[moving, 1], moved[moving, 0])
        errors.append(np.abs(wrap_angle(travel - now[moving, 2])))
        np.testing.assert_allclose(
            wrap_angle(np.arctan2(now[:, 4], now[:, 3]) - now[:, 2])[moving], 0.0, atol=1e-9
        )
    return np.concatenate(errors)


def test_headings_point_along_the_direction_of_travel(roundabout: Scenario, merge: Scenario) -> None:
    assert np.median(heading_errors(merge)) < 0.05
    # What remains is the bicycle's slip angle, atan(tan(delta) / 2), at most ~0.71 rad. On
    # roundabout-v0's ring it is steadily asin(2.5 / R) ~ 0.12 rad: the centre does not move along the body.
    for s in (roundabout, merge):
        assert heading_errors(s).max() <= MAX_SLIP + 1e-9


def test_travel_direction_is_heading_plus_slip_of_the_applied_steering() -> None:
    """The frame is used as-is: every vehicle moves along heading + atan(tan(delta) / 2) of the
    steering it applied in that step, exactly (the kinematic bicycle about the centre)."""
    world = HighwayWorld("roundabout-v0", expert=True, duration_s=4.0)
    world.reset(episode_seed(0, 0))
    checked = 0
    while not world.done:
        before = {v: (v.position.copy(), float(v.heading), float(v.speed)) for v in world.env.road.vehicles}
        world.step()
        for v, (position, heading, speed) in before.items():
            if v.crashed or speed < 1.0 or v not in world.env.road.vehicles:
                continue
            moved = v.position - position
            beta = math.atan(math.tan(v.action["steering"]) / 2)
            assert abs(wrap_angle(math.atan2(moved[1], moved[0]) - (heading + beta))) < 1e-9
            checked += 1
    assert checked > 100


def test_roundabout_ring_is_driven_clockwise_in_the_y_up_frame(roundabout: Scenario) -> None:
    """highway-env's right-hand traffic, seen with y up, is mirrored: its ring turns clockwise."""
    x, y, _, vx, vy = roundabout.ego.T
    on_ring = np.abs(np.hypot(x, y) - 22.0) < 3.0
    assert on_ring.sum() >= 10
    assert np.all((x * vy - y * vx)[on_ring] < 0)


def test_merge_obstacle_is_a_static_agent(merge: Scenario) -> None:
    static = np.nonzero(merge.agents_type == AgentType.STATIC_OBJECT)[0]
    assert len(static) == 1
    i = static[0]
    np.testing.assert_allclose(merge.agents_size[i], [2.0, 2.0])
    assert merge.agents_valid[i].all() and np.all(merge.agents[i, :, 3:] == 0.0)
    assert merge.agent_ids[i].startswith("obstacle-")
    cars = merge.agents_type == AgentType.CAR
    np.testing.assert_allclose(merge.agents_size[cars], [[5.0, 2.0]] * int(cars.sum()))
    np.testing.assert_allclose(merge.ego_size, [5.0, 2.0])


def test_intersection_agents_appear_and_vanish_with_stable_ids() -> None:
    s = record_highway("intersection-v0", 1, seed=0, duration_s=6.0, min_duration_s=1.0, progress=False)[0]
    assert len(set(s.agent_ids)) == s.num_agents
    appeared = ~s.agents_valid[:, 0] & s.agents_valid.any(axis=1)
    assert appeared.any()  # intersection-v0 keeps spawning traffic
    for valid in s.agents_valid:
        steps = np.nonzero(valid)[0]
        assert len(steps) and np.all(np.diff(steps) == 1)  # one object, one contiguous run


def test_recording_is_deterministic_for_a_seed_and_varies_across_seeds(merge: Scenario) -> None:
    again = record_highway("merge-v0", 1, seed=0, duration_s=4.0, progress=False)[0]
    assert_same_scenario(merge, again)
    other = record_highway("merge-v0", 1, seed=1, duration_s=4.0, progress=False)[0]
    assert merge.agents.shape != other.agents.shape or not np.array_equal(merge.agents, other.agents)


def test_intersection_idm_constants_do_not_leak_into_later_recordings(merge: Scenario) -> None:
    with idm_constants([IDMVehicle]):  # the raw env's writes are undone after the test
        make_env("intersection-v0").reset(seed=0)  # writes its IDM constants onto the shared class
        assert IDMVehicle.DISTANCE_WANTED == 7
        after = record_highway("merge-v0", 1, seed=0, duration_s=4.0, progress=False)[0]
        assert_same_scenario(merge, after)


IDM_KEYS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")


def test_a_world_leaves_the_process_idm_class_as_it_was() -> None:
    before = {k: vars(IDMVehicle).get(k) for k in IDM_KEYS}
    world = HighwayWorld("intersection-v0", expert=True, duration_s=1.0)
    world.reset(0)  # intersection-v0 writes its constants while it resets
    assert IDMVehicle.DISTANCE_WANTED == before["DISTANCE_WANTED"]
    for _ in range(3):
        world.step()
    world.close()
    assert {k: vars(IDMVehicle).get(k) for k in IDM_KEYS} == before


def test_episode_seeds_are_distinct_across_recording_seeds() -> None:
    seeds = {episode_seed(s, k) for s in range(3) for k in range(100)}
    assert len(seeds) == 300
    assert episode_seed(0, 5) == episode_seed(0, 5)


# ---------------------------------------------------------------------------------------------
# Map reading
# ---------------------------------------------------------------------------------------------


def shoelace(polygon: np.ndarray) -> float:
    x, y = polygon.T
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def test_straight_highway_map_has_lanes_lines_and_edges() -> None:
    features, areas = read_map(RoadNetwork.straight_road_network(4, length=100.0))
    lanes = [f for f in features if f.type == MapType.LANE]
    assert len(lanes) == 4 and len(areas) == 4
    for k, lane in enumerate(lanes):
        assert lane.id == f"lane:0>1>{k}" and lane.speed_limit == 30.0
        np.testing.assert_allclose(lane.polyline[:, 1], 4.0 * k)
        np.testing.assert_allclose(np.diff(lane.polyline[:, 0]), 2.0)  # 51 samples over 100 m
        assert shoelace(lane.polygon) == pytest.approx(400.0)
    lines = sorted(f.polyline[0, 1] for f in features if f.type == MapType.ROAD_LINE)
    edges = sorted(f.polyline[0, 1] for f in features if f.type == MapType.ROAD_EDGE)
    assert lines == pytest.approx([2.0, 6.0, 10.0]) and edges == pytest.approx([-2.0, 14.0])


def test_continuous_lines_between_lanes_are_road_lines_not_edges() -> None:
    net = RoadNetwork()
    c = LineType.CONTINUOUS
    net.add_lane("a", "b", StraightLane([0, 0], [50, 0], line_types=[c, c]))
    net.add_lane("a", "b", StraightLane([0, 4], [50, 4], line_types=[c, c]))
    features, _ = read_map(net)
    kinds = {f.id: f.type for f in features if f.type != MapType.LANE}
    assert kinds == {
        "lane:a>b>0:left": MapType.ROAD_EDGE,
        "lane:a>b>0:right": MapType.ROAD_LINE,
        "lane:a>b>1:left": MapType.ROAD_LINE,
        "lane:a>b>1:right": MapType.ROAD_EDGE,
    }


def test_arc_lane_is_sampled_on_its_circle_with_its_connections() -> None:
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([20, -30], [20, 0], line_types=[LineType.CONTINUOUS] * 2))
    net.add_lane(
        "b",
        "c",
        CircularLane([0, 0], 20.0, 0.0, math.pi / 2, clockwise=True, line_types=[LineType.STRIPED] * 2),
    )
    features, _ = read_map(net)
    arc = next(f for f in features if f.id == "lane:b>c>0")
    np.testing.assert_allclose(np.hypot(*arc.polyline.T), 20.0)
    steps = np.linalg.norm(np.diff(arc.polyline, axis=0), axis=1)
    assert steps.max() <= 2.0 and len(arc.polyline) == math.ceil(10 * math.pi / 2) + 1
    sides = sorted(np.hypot(*f.polyline.T).mean() for f in features if f.id.startswith("lane:b>c>0:"))
    assert sides == pytest.approx([18.0, 22.0])
    assert shoelace(arc.polygon) == pytest.approx(math.pi / 4 * (22.0**2 - 18.0**2), rel=0.01)
    assert arc.entry_lanes == ("lane:a>b>0",) and arc.exit_lanes == ()
    straight = next(f for f in features if f.id == "lane:a>b>0")
    assert straight.exit_lanes == ("lane:b>c>0",)


def test_map_is_cropped_to_bounds() -> None:
    net = RoadNetwork.straight_road_network(2, length=10000.0)
    features, areas = read_map(net, bounds=np.array([100.0, 2.0, 300.0, 10.0]))
    lanes = [f for f in features if f.type == MapType.LANE]
    assert len(lanes) == 1  # lane 1 (y = 4) is inside, nothing else
    assert lanes[0].polyline[0, 0] == pytest.approx(100.0) and lanes[0].polyline[-1, 0] == pytest.approx(
        300.0
    )
    assert len(areas) == 1


# ---------------------------------------------------------------------------------------------
# Slow: every env, full length
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("env_name", ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"])
def test_every_env_records_consistent_scenarios(env_name: str) -> None:
    scenarios = record_highway(env_name, 2, seed=3, duration_s=12.0, progress=False)
    assert len(scenarios) == 2
    for s in scenarios:
        assert s.timestamps[-1] >= 5.0 - 1e-9 and s.num_steps <= 121
        assert s.metadata["end_reason"] in {"duration", "crash", "dead_end", "off_road"}
        if s.metadata["crashed"]:
            continue  # a crash adds an impact displacement to the colliding pair
        for states, valid in tracks(s):
            now, moved = step_pairs(states, valid)
            np.testing.assert_allclose(
                np.linalg.norm(moved, axis=1) / DT, np.hypot(now[:, 3], now[:, 4]), atol=1e-9
            )
        errors = heading_errors(s)
        assert errors.max() <= MAX_SLIP + 1e-9
        if env_name in ("highway-v0", "merge-v0"):  # straight roads: the slip is rare
            assert np.median(errors) < 0.05


@pytest.mark.slow
def test_intersection_expert_stops_at_the_end_of_its_exit_instead_of_turning_back() -> None:
    world = HighwayWorld("intersection-v0", expert=True, duration_s=30.0)
    world.reset(episode_seed(0, 0))
    assert world.run_expert() == "dead_end"
    x, y = world.ego.position
    assert max(abs(x), abs(y)) > 95.0  # the far end of a 100 m exit lane (plus the 13 m inner box)


@pytest.mark.slow
def test_short_episodes_are_skipped() -> None:
    kept = [s.metadata["episode"] for s in record_highway("intersection-v0", 4, seed=0, progress=False)]
    assert kept == sorted(kept) and len(kept) == 4
    world = HighwayWorld("intersection-v0", expert=True, duration_s=20.0)
    for k in range(max(kept)):
        world.reset(episode_seed(0, k))
        world.run_expert()
        assert (world.time_s >= 5.0) == (k in kept)
