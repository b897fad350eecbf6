"""Map-based metrics: drivable area, driving direction, progress along the expert route, speed limit,
and the MetricMap queries under them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from boxplan.eval.metrics import (
    MetricMap,
    drivable_area_compliance,
    driving_direction_compliance,
    ego_progress_along_expert_route,
    progress_ratio,
    speed_limit_compliance,
)
from boxplan.eval.metrics.direction import window_sum
from boxplan.eval.metrics.geometry import box_corners
from tests.eval.metrics.scenes import DT, PARAMS, road, straight

HALF_W = PARAMS.width / 2


# ------------------------------------------------------------------ drivable area


def test_corner_0_2_m_outside_passes_and_0_5_m_outside_fails() -> None:
    area = road(lanes=1, width=4.0)  # drivable: y in [-2, 2]
    for outside, passes in ((0.2, True), (0.5, False)):
        y = 2.0 + outside - HALF_W  # the two left corners (FL, RL) stick out by `outside`
        r = drivable_area_compliance(straight(5.0, 20, origin=(0.0, y)), area)
        np.testing.assert_allclose(r.corner_distance[0, :, 0], outside, atol=1e-9)  # FL
        np.testing.assert_allclose(r.corner_distance[0, :, 1], outside, atol=1e-9)  # RL
        np.testing.assert_allclose(r.corner_distance[0, :, 2:], 0.0)  # RR, FR inside
        assert r.passed[0] == passes and r.score[0] == float(passes)
        assert not r.corners_in_drivable.any()


def test_drivable_fails_if_one_step_is_out() -> None:
    area = road(lanes=1, width=4.0)
    poses = straight(5.0, 20)
    poses[7, 1] = 3.0  # one step far off the road
    r = drivable_area_compliance(poses, area)
    assert not r.passed[0]
    assert r.within[0].tolist() == [i != 7 for i in range(20)]
    assert r.max_distance[0, 7] == pytest.approx(3.0 + HALF_W - 2.0)


def test_drivable_needs_a_drivable_area() -> None:
    empty = MetricMap.build([np.array([[0.0, 0.0], [10.0, 0.0]])])
    with pytest.raises(ValueError, match="drivable"):
        drivable_area_compliance(straight(1.0, 5), empty)


def test_a_map_built_near_a_track_answers_far_points_without_the_whole_map(monkeypatch) -> None:
    # Two centre-line lanes (half-width 1.75 m) along x in [0, 100] at y = 0 and y = 200, the map built
    # near a track on the first: points far off it are answered from areas built around them, exactly.
    import dataclasses

    from boxplan.scene.scenario import MapFeature, MapType
    from tests.conftest import straight_scenario

    line = lambda y: np.column_stack([np.linspace(0.0, 100.0, 41), np.full(41, y)])  # noqa: E731
    scene = dataclasses.replace(
        straight_scenario(steps=20), drivable_areas=(),
        map_features=(MapFeature("a", MapType.LANE, line(0.0)), MapFeature("b", MapType.LANE, line(200.0))),
    )  # fmt: skip
    near = MetricMap.from_scenario(scene, near=np.array([[10.0, 0.0], [30.0, 0.0]]))
    assert len(near.drivable_polygons) == 1
    monkeypatch.setattr(MetricMap, "_whole_map", lambda self: pytest.fail("built the whole map"))
    points = np.array([[20.0, 1.0], [50.0, 40.0], [50.0, 190.0], [50.0, 205.0], [50.0, -30.0]])
    np.testing.assert_allclose(near.drivable_distance(points), [0.0, 38.25, 8.25, 3.25, 28.25], atol=1e-9)


# ------------------------------------------------------------------ driving direction


@pytest.mark.parametrize(("speed", "score"), [(1.0, 1.0), (3.0, 0.5), (7.0, 0.0), (-10.0, 1.0)])
def test_driving_backwards_along_the_lane(speed: float, score: float) -> None:
    # reversing at `speed` m/s (heading stays +x, the lane's direction) for 3 s. A window is the step
    # and the 10 before it (nuPlan's [t - 10, t]), so it holds 11 steps of 0.1 * speed m backwards
    lanes = road(lanes=1)
    poses = straight(-speed, 31, origin=(50.0, 0.0))
    r = driving_direction_compliance(poses, DT, lanes)
    assert r.max_backward[0] == pytest.approx(max(0.0, 1.1 * speed))
    assert r.score[0] == score
    np.testing.assert_allclose(r.progress[0, 1:], -speed * DT, atol=1e-9)
    assert r.progress[0, 0] == 0.0


def test_progress_resets_across_lanes_and_off_lanes() -> None:
    lane, station = np.array([[0, 0, -1, 0, 1, 1]]), np.array([[0.0, 1.0, np.nan, 3.0, 10.0, 11.0]])
    from boxplan.eval.metrics.direction import lane_progress

    np.testing.assert_allclose(lane_progress(lane, station), [[0.0, 1.0, 0.0, 2.0, 0.0, 1.0]])
    np.testing.assert_allclose(window_sum(np.arange(5.0)[None], 1), [[0.0, 1.0, 3.0, 5.0, 7.0]])


# ------------------------------------------------------------------ progress along the expert route


def test_progress_ratio_known_answers() -> None:
    expert = straight(2.0, 101)  # 20 m along lane 0
    lanes = road(lanes=2)
    for ego_speed, ratio, making in ((1.0, 0.5, True), (0.1, 0.1, False), (3.0, 1.0, True), (-0.5, 0.0, False)):
        r = ego_progress_along_expert_route(straight(ego_speed, 101), expert, lanes)
        assert r.expert_total[0] == pytest.approx(20.0)
        assert r.ego_total[0] == pytest.approx(10.0 * ego_speed)
        assert r.ratio[0] == pytest.approx(ratio)  # 1 m -> max(1, 2) / 20 = 0.1
        assert r.making_progress[0] == making
    # both standing still: 2 / 2 = 1
    assert ego_progress_along_expert_route(straight(0.0, 50), straight(0.0, 50), lanes).ratio[0] == 1.0


def test_progress_ratio_function() -> None:
    np.testing.assert_allclose(progress_ratio(np.array([-3.0, -1.0, 5.0, 30.0]), np.array([20.0] * 4)),
                               [0.0, 0.1, 0.25, 1.0])  # fmt: skip


def test_progress_in_the_neighbouring_lane_counts() -> None:
    lanes = road(lanes=2)
    r = ego_progress_along_expert_route(straight(2.0, 51, origin=(0.0, 3.5)), straight(2.0, 51), lanes)
    assert r.ratio[0] == pytest.approx(1.0) and r.ego_total[0] == pytest.approx(10.0)


def test_no_lane_under_the_expert_gives_ratio_one() -> None:
    lanes = road(lanes=1)
    r = ego_progress_along_expert_route(straight(0.0, 30), straight(2.0, 30, origin=(0.0, 50.0)), lanes)
    assert not r.route_found[0] and r.ratio[0] == 1.0


# ------------------------------------------------------------------ speed limit


def test_speed_limit_overspeed_score() -> None:
    lanes = road(lanes=1, speed_limit=10.0)
    steps = 21
    r = speed_limit_compliance(straight(11.0, steps), DT, lanes)  # 1 m/s over for the whole 2 s
    np.testing.assert_allclose(r.overspeed, 1.0, atol=1e-6)
    expected = 1.0 - steps * 1.0 * DT / (2.23 * (steps - 1) * DT)  # 1 - 21 / 44.6
    assert r.score[0] == pytest.approx(expected, abs=1e-6) and not r.passed[0]
    assert speed_limit_compliance(straight(9.0, steps), DT, lanes).score[0] == 1.0
    assert speed_limit_compliance(straight(20.0, steps), DT, lanes).score[0] == 0.0


def test_lanes_without_a_limit_are_skipped() -> None:
    r = speed_limit_compliance(straight(40.0, 21), DT, road(lanes=1))
    assert r.score[0] == 1.0 and np.isnan(r.limit).all()


# ------------------------------------------------------------------ the map queries


def test_nearest_lane_matches_shapely() -> None:
    rng = np.random.default_rng(3)
    lanes = road(lanes=3, polygons=False)
    pts = rng.uniform([-90.0, -3.0], [290.0, 10.0], size=(400, 2))
    lane, station, dist = lanes.nearest_lane(pts)
    lines = [LineString(c) for c in lanes.lane_centerlines]
    for p, l_, s, d in zip(pts, lane, station, dist):
        ds = [line.distance(Point(p)) for line in lines]
        best = int(np.argmin(ds))
        if ds[best] > lanes.lane_match_distance:
            assert l_ == -1 and np.isnan(s)
        else:
            assert l_ == best and s == pytest.approx(lines[best].project(Point(p))) and d == pytest.approx(ds[best])


def test_in_lane_with_connected_lanes() -> None:
    # lane 0 then lane 1 straight ahead (connected), lane 2 beside lane 0 (not connected)
    rect = lambda x0, x1, y0, y1: np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])  # noqa: E731
    m = MetricMap.build(
        [np.array([[0.0, 0.0], [50.0, 0.0]]), np.array([[50.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 3.5], [50.0, 3.5]])],
        lane_polygons=[rect(0, 50, -1.75, 1.75), rect(50, 100, -1.75, 1.75), rect(0, 50, 1.75, 5.25)],
        connections=[(0, 1)],
    )
    at = lambda x, y: box_corners(np.array([x, y, 0.0]), PARAMS.length, PARAMS.width)  # noqa: E731
    assert m.in_lane(at(20.0, 0.0))  # inside lane 0
    assert m.in_lane(at(50.0, 0.0))  # across the 0 -> 1 joint: connected lanes
    assert not m.in_lane(at(20.0, 1.75))  # straddling lanes 0 and 2
    assert not m.in_lane(at(20.0, 30.0))  # off every lane
    # a 3 m lane between two others: a 5.2 m box spans all three with no corner in the middle one
    short = MetricMap.build(
        [np.array([[0.0, 0.0], [50.0, 0.0]]), np.array([[50.0, 0.0], [53.0, 0.0]]), np.array([[53.0, 0.0], [99.0, 0.0]])],
        lane_polygons=[rect(0, 50, -1.75, 1.75), rect(50, 53, -1.75, 1.75), rect(53, 99, -1.75, 1.75)],
        connections=[(0, 1), (1, 2)],
    )
    assert short.in_lane(at(51.5, 0.0))
    unlinked = MetricMap.build(short.lane_centerlines, lane_polygons=list(short.lane_polygons), connections=[(0, 1)])
    assert not unlinked.in_lane(at(51.5, 0.0))


def test_route_follows_a_lane_change_without_doubling_back() -> None:
    # lane 0 from x = -100 to 100; lane 1 beside it from x = -100 to 300
    x0, x1 = np.linspace(-100.0, 100.0, 21), np.linspace(-100.0, 300.0, 41)
    lanes = MetricMap.build([np.column_stack([x0, 0 * x0]), np.column_stack([x1, 0 * x1 + 3.5])])
    route = lanes.route_line(np.array([0, 1]))
    assert np.all(np.diff(route[:, 0]) >= 0)  # never back: lane 1 joins beside where lane 0 ends
    assert math.isclose(route[0, 1], 0.0) and route[-1].tolist() == [300.0, 3.5]
    assert np.hypot(*np.diff(route, axis=0).T).sum() == pytest.approx(400.0 + math.hypot(0.0, 3.5), abs=1e-9)
    assert lanes.route_line(np.array([1, 0])).shape == (41, 2)  # lane 0 adds nothing beyond lane 1


def test_from_scenario_reads_lanes_and_drivable_area() -> None:
    from tests.conftest import straight_scenario

    s = straight_scenario(steps=50)
    m = MetricMap.from_scenario(s)
    assert m.num_lanes == 1 and m.has_drivable_area and not m.has_lane_polygons
    lane, _, _ = m.nearest_lane(s.ego[:, :2])
    assert (lane == 0).all()


def test_heading_picks_the_lane_driven_along_where_lanes_overlap() -> None:
    # an intersection: lane 0 along +x, lane 1 crossing it along +y, lane 2 along -x (opposing)
    square = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    m = MetricMap.build(
        [np.array([[-10.0, 0.0], [10.0, 0.0]]), np.array([[0.3, -10.0], [0.3, 10.0]]), np.array([[10.0, 0.5], [-10.0, 0.5]])],
        lane_polygons=[square, square, square],
    )
    point = np.array([[0.0, 0.45]])  # nearest to the opposing lane's line, then the crossing one's
    assert m.nearest_lane(point)[0].tolist() == [2]
    assert m.nearest_lane(point, np.array([0.0]))[0].tolist() == [0]  # driving +x
    assert m.nearest_lane(point, np.array([math.pi / 2]))[0].tolist() == [1]  # driving +y
    assert m.nearest_lane(point, np.array([math.pi]))[0].tolist() == [2]  # driving -x
    alone = MetricMap.build([np.array([[10.0, 0.0], [-10.0, 0.0]])])  # only an opposing lane
    assert alone.nearest_lane(point, np.array([0.0]))[0].tolist() == [0]
