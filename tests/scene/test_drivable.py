"""The drivable area from what a map has: rings, lane polygons, measured widths, junctions, islands."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics import MetricMap
from boxplan.eval.metrics.direction import driving_direction_compliance
from boxplan.eval.metrics.drivable import drivable_area_compliance
from boxplan.kinematics import VehicleParams
from boxplan.scene.drivable import (
    BOUNDARY_REACH,
    DEFAULT_HALF_WIDTH,
    HALF_WIDTH_RANGE,
    _boundary_half_widths,
    _boundary_segments,
    _normals,
    _ray_hits,
    dedup_points,
    drivable_area,
)
from boxplan.scene.scenario import MapFeature, MapType
from tests.conftest import shared_data, straight_scenario


def _square(cx: float, cy: float, half: float) -> np.ndarray:
    ring = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64) * half
    return ring + [cx, cy]


def _scene(*features: MapFeature):
    return dataclasses.replace(straight_scenario(steps=20), map_features=tuple(features), drivable_areas=())


def _distance(scene, points) -> np.ndarray:
    return MetricMap.from_scenario(scene).drivable_distance(np.asarray(points, dtype=np.float64))


def _line(x0: float, x1: float, y: float, n: int = 41) -> np.ndarray:
    x = np.linspace(x0, x1, n)
    return np.column_stack([x, np.full(n, y)])


def test_a_lone_centre_line_gets_the_default_width() -> None:
    scene = _scene(MapFeature("l", MapType.LANE, _line(0.0, 100.0, 0.0)))
    d = _distance(scene, [[50.0, DEFAULT_HALF_WIDTH - 0.05], [50.0, DEFAULT_HALF_WIDTH + 0.5], [50.0, -2.25]])
    np.testing.assert_allclose(d, [0.0, 0.5, 0.5], atol=1e-6)


def test_a_centre_line_is_widened_to_the_boundaries_beside_it() -> None:
    # kerb 2.6 m to the left, lane line 1.6 m to the right: the lane's own surface stops at each
    scene = _scene(
        MapFeature("l", MapType.LANE, _line(0.0, 100.0, 0.0)),
        MapFeature("kerb", MapType.ROAD_EDGE, _line(-10.0, 110.0, 2.6)),
        MapFeature("line", MapType.ROAD_LINE, _line(-10.0, 110.0, -1.6)),
    )
    d = _distance(scene, [[50.0, 2.5], [50.0, 3.0], [50.0, -1.5], [50.0, -2.0]])
    np.testing.assert_allclose(d, [0.0, 0.4, 0.0, 0.4], atol=1e-6)


def test_a_connector_takes_the_width_of_the_lanes_it_joins() -> None:
    # two lanes 3.0 m wide (polygons), joined by a centre-line-only connector
    before = MapFeature("a", MapType.LANE, _line(0.0, 40.0, 0.0),
                        polygon=np.array([[0, -1.5], [40, -1.5], [40, 1.5], [0, 1.5]], float))  # fmt: skip
    after = MapFeature("c", MapType.LANE, _line(60.0, 100.0, 0.0),
                       polygon=np.array([[60, -1.5], [100, -1.5], [100, 1.5], [60, 1.5]], float))  # fmt: skip
    connector = MapFeature("b", MapType.LANE, _line(40.0, 60.0, 0.0), entry_lanes=("a",), exit_lanes=("c",))
    d = _distance(_scene(before, connector, after), [[50.0, 1.45], [50.0, 1.9], [50.0, -1.9]])
    np.testing.assert_allclose(d, [0.0, 0.4, 0.4], atol=1e-6)


def test_outline_rings_fill_even_odd() -> None:
    # the drivable area's outline as closed road lines: a block (hole) with a parking lot (island) inside
    scene = _scene(
        MapFeature("lane", MapType.LANE, _line(-45.0, 45.0, -45.0)),
        MapFeature("boundary_0", MapType.ROAD_LINE, _square(0.0, 0.0, 50.0)),
        MapFeature("boundary_1", MapType.ROAD_LINE, _square(0.0, 0.0, 30.0)),
        MapFeature("boundary_2", MapType.ROAD_LINE, _square(0.0, 0.0, 10.0)),
    )
    d = _distance(scene, [[0.0, -40.0], [0.0, 20.0], [0.0, 0.0], [0.0, 12.0], [0.0, 55.0]])
    np.testing.assert_allclose(d, [0.0, 10.0, 0.0, 2.0, 5.0], atol=1e-6)


def test_closed_kerbs_without_a_lane_are_islands() -> None:
    lane = _line(0.0, 100.0, 0.0)
    base = dataclasses.replace(straight_scenario(steps=20), map_features=(MapFeature("l", MapType.LANE, lane),),
                               drivable_areas=(np.array([[0, -20], [100, -20], [100, 20], [0, 20]], float),))  # fmt: skip
    median = MapFeature("median", MapType.ROAD_EDGE, _square(50.0, 10.0, 3.0))
    around_lane = MapFeature("kerb", MapType.ROAD_EDGE, _square(50.0, 0.0, 3.0))  # encloses the lane: not an island
    scene = dataclasses.replace(base, map_features=base.map_features + (median, around_lane))
    d = _distance(scene, [[50.0, 10.0], [50.0, 0.0], [50.0, 15.0]])
    np.testing.assert_allclose(d, [3.0, 0.0, 0.0], atol=1e-6)


def test_crossing_connectors_span_their_junction() -> None:
    # four short connectors through a 20 m junction, no polygons: the corner between two of them
    # (outside both lane surfaces) is inside the junction area
    lanes = [
        MapFeature("we", MapType.LANE, _line(-10.0, 10.0, -1.75)),
        MapFeature("ew", MapType.LANE, _line(10.0, -10.0, 1.75)),
        MapFeature("sn", MapType.LANE, _line(-10.0, 10.0, 0.0)[:, ::-1] * [1, 1] + [1.75, 0]),
        MapFeature("ns", MapType.LANE, (_line(-10.0, 10.0, 0.0)[:, ::-1] + [-1.75, 0])[::-1]),
    ]
    area = drivable_area(_scene(*lanes))
    assert len(area.polygons) == len(lanes) + 1  # one surface per lane and the junction
    d = _distance(_scene(*lanes), [[5.0, 5.0], [0.0, 0.0], [15.0, 15.0]])
    assert d[0] == 0.0 and d[1] == 0.0 and d[2] > 3.0
    apart = _distance(_scene(*lanes[:1], dataclasses.replace(lanes[1], polyline=lanes[1].polyline + [0, 3.0])), [[0.0, 9.0]])
    assert apart[0] > 0.5  # parallel lanes never cross: no junction between them


# ----------------------------------------------------------------------------- real logs
LOGS = ("scenarionet", "av2")


def _logs():
    from boxplan.scene.readers import read_scenarios

    return [s for part in LOGS for s in read_scenarios(shared_data(part))]


def _travel(poses: np.ndarray) -> float:
    return float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())


def _shifted(poses: np.ndarray, metres: float) -> np.ndarray:
    out = poses.copy()
    out[:, 0] -= metres * np.sin(poses[:, 2])
    out[:, 1] += metres * np.cos(poses[:, 2])
    return out


@pytest.mark.slow
def test_the_logged_expert_is_on_the_road_and_a_shifted_one_is_not() -> None:
    params = VehicleParams()
    wide = 0
    for log in _logs():
        road = MetricMap.from_scenario(log)
        poses = log.ego[log.ego_valid, :3]
        result = drivable_area_compliance(poses, road, params=params)
        assert result.passed[0], f"{log.scenario_id}: logged expert {result.max_distance.max():.2f} m off the road"
        if _travel(poses) < 30.0:
            continue  # a car standing on a wide road: 4 m sideways can still be road
        # 4 m sideways puts it on a kerb or beyond the road on at least one side; in the middle lane
        # of a three-lane road (Waymo c403d5992cab9e0) one more lane width does
        off = {metres: any(not drivable_area_compliance(_shifted(poses, side * metres), road, params=params).passed[0]
                           for side in (1.0, -1.0)) for metres in (4.0, 7.5)}  # fmt: skip
        assert off[4.0] or off[7.5], f"{log.scenario_id}: the expert shifted 4 m and 7.5 m either way is still on the road"
        wide += not off[4.0]
    assert wide <= 1  # the one three-lane road among the shared logs


@pytest.mark.slow
def test_the_expert_driven_backwards_along_its_path_is_wrong_way() -> None:
    for log in _logs():
        poses = log.ego[log.ego_valid, :3]
        if _travel(poses) < 30.0:
            continue  # a standing ego has no direction to reverse
        reverse = poses[::-1].copy()
        reverse[:, 2] = np.arctan2(np.sin(reverse[:, 2] + math.pi), np.cos(reverse[:, 2] + math.pi))
        road = MetricMap.from_scenario(log)
        assert driving_direction_compliance(poses, log.dt, road).score[0] == 1.0, log.scenario_id
        assert driving_direction_compliance(reverse, log.dt, road).score[0] < 1.0, log.scenario_id


def _shapely_hits(origins: np.ndarray, ends: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """The reference for `_ray_hits`: GEOS's intersection of each ray with each segment, and the
    distance from the ray's origin to it."""
    rays = shapely.linestrings(np.stack([origins, ends], axis=1))
    lines = shapely.linestrings(segments)
    crossings = shapely.intersection(rays[:, None], lines[None, :])
    d = shapely.distance(shapely.points(origins)[:, None], crossings)
    return np.where(np.isnan(d), np.inf, d).min(axis=1)


def test_rays_meet_crossing_touching_and_collinear_segments() -> None:
    origins, ends = np.array([[0.0, 0.0]]), np.array([[0.0, 4.0]])
    cases = {
        ((-1.0, 2.0), (1.0, 2.0)): 2.0,  # crossing
        ((0.0, 1.0), (0.0, 3.0)): 1.0,  # along the ray: its nearest point
        ((0.0, -1.0), (0.0, 0.5)): 0.0,  # along it, over the origin
        ((-1.0, 4.0), (1.0, 4.0)): 4.0,  # touching the ray's end
        ((0.5, 0.0), (0.5, 4.0)): math.inf,  # parallel beside it
        ((1.0, 1.0), (2.0, 1.0)): math.inf,  # short of it
        ((-1.0, 1.0), (0.0, 1.5)): 1.5,  # ending on it
        ((-1.0, -1.0), (1.0, 1.0)): 0.0,  # through its origin
    }
    for (a, b), expected in cases.items():
        got = _ray_hits(origins, ends, np.array([[a, b]]))
        assert got[0] == pytest.approx(expected, abs=1e-12), (a, b)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_ray_hits_are_geos_intersections(seed: int) -> None:
    # (a segment exactly along a ray, or through a ray's end, is left to the hand-worked cases:
    # rounding decides there whether GEOS sees a crossing, where `_ray_hits` has a tolerance)
    rng = np.random.default_rng(seed)
    origins = rng.uniform(-10, 10, (30, 2))
    ends = origins + rng.normal(size=(30, 2)) * 3.0
    segments = rng.uniform(-10, 10, (25, 2, 2))
    segments[:5, 1] = segments[:5, 0] + rng.normal(size=(5, 2)) * 0.3  # short ones
    across = rng.normal(size=(3, 2))
    inside = origins[:3] + 0.25 * (ends[:3] - origins[:3])
    segments[5:8] = np.stack([inside - across, inside + across], 1)  # crossing a ray a quarter along
    segments[8:10, 0] = ends[3:5]  # starting on a ray's end
    np.testing.assert_allclose(_ray_hits(origins, ends, segments), _shapely_hits(origins, ends, segments), atol=1e-9)


def _shapely_half_widths(line: np.ndarray, features) -> tuple[float | None, float | None]:
    """The reference for `_boundary_half_widths`: GEOS ray casting against the whole boundary lines."""
    kinds = (MapType.ROAD_EDGE, MapType.ROAD_LINE, MapType.LANE_BOUNDARY)
    lines = [dedup_points(f.polyline[:, :2]) for f in features if f.type in kinds and f.polyline.shape[0] >= 2]
    tree = shapely.STRtree([shapely.LineString(ln) for ln in lines if ln.shape[0] >= 2])
    pts = dedup_points(line[:, :2])
    normal = _normals(pts)
    out: list[float | None] = []
    for side in (1.0, -1.0):
        rays = shapely.linestrings(np.stack([pts, pts + side * BOUNDARY_REACH * normal], axis=1))
        rows, hit = tree.query(rays, predicate="intersects")
        d = shapely.distance(shapely.points(pts[rows]), shapely.intersection(rays[rows], tree.geometries[hit]))
        nearest = np.full(pts.shape[0], np.inf)
        np.minimum.at(nearest, rows, d)
        found = nearest[np.isfinite(nearest) & (nearest > 0.1)]
        out.append(float(np.clip(np.median(found), *HALF_WIDTH_RANGE)) if found.size >= 0.5 * pts.shape[0] else None)
    return out[0], out[1]


@pytest.mark.slow
def test_measured_widths_on_the_logs_are_geos_ray_casting() -> None:
    for log in _logs():
        bare = [f for f in log.map_features if f.type == MapType.LANE and f.polygon is None and len(f.polyline) >= 2]
        got = _boundary_half_widths([f.polyline for f in bare], _boundary_segments(log.map_features))
        for lane, widths in zip(bare, got):
            expected = _shapely_half_widths(lane.polyline, log.map_features)
            assert [w is None for w in widths] == [w is None for w in expected], (log.scenario_id, lane.id)
            np.testing.assert_allclose([w for w in widths if w is not None], [w for w in expected if w is not None], atol=1e-9)


def test_a_map_built_near_a_track_answers_like_the_whole_map() -> None:
    # two roads 200 m apart: built near the first, it holds the first only, and a point by the second
    # is still answered from the whole map
    scene = _scene(
        MapFeature("a", MapType.LANE, _line(0.0, 100.0, 0.0)),
        MapFeature("b", MapType.LANE, _line(0.0, 100.0, 200.0)),
        MapFeature("kerb", MapType.ROAD_EDGE, _line(-10.0, 110.0, 2.6)),
    )
    near = MetricMap.from_scenario(scene, near=_line(10.0, 30.0, 0.0))
    assert len(near.drivable_polygons) == 1
    whole = MetricMap.from_scenario(scene)
    points = np.array([[20.0, 1.0], [20.0, 3.5], [20.0, -9.0], [50.0, 40.0], [50.0, 197.0], [50.0, 205.0], [-300.0, 0.0]])
    np.testing.assert_array_equal(near.drivable_distance(points), whole.drivable_distance(points))


@pytest.mark.slow
def test_the_drivable_area_near_a_log_track_is_the_whole_maps_there() -> None:
    rng = np.random.default_rng(0)
    for log in _logs():
        track = log.ego[log.ego_valid, :2]
        whole, near = MetricMap.from_scenario(log), MetricMap.from_scenario(log, near=track)
        lo, hi = track.min(axis=0) - 10.0, track.max(axis=0) + 10.0
        box = shapely.box(*lo, *hi)
        inside = [shapely.intersection(m._drivable, box) for m in (whole, near)]
        assert shapely.symmetric_difference(*inside).area < 1e-6, log.scenario_id
        points = np.concatenate([track + rng.normal(scale=3.0, size=track.shape), rng.uniform(lo - 40.0, hi + 40.0, (200, 2))])
        np.testing.assert_allclose(near.drivable_distance(points), whole.drivable_distance(points), atol=1e-9, err_msg=log.scenario_id)
        poses = log.ego[log.ego_valid, :3]
        assert drivable_area_compliance(poses, near).passed[0] == drivable_area_compliance(poses, whole).passed[0]


def test_lines_deduplicated_and_their_normals_in_one_pass_equal_line_by_line() -> None:
    from boxplan.scene.drivable import _normals_of_lines, _side_widths, dedup_lines

    rng = np.random.default_rng(3)
    lines = []
    for count in (1, 2, 2, 3, 7, 40):
        line = rng.uniform(-50, 50, (count, 2))
        line[rng.random(count) < 0.3] = line[0]  # some points repeated, the first ones at least
        lines.append(np.repeat(line, rng.integers(1, 3, count), axis=0))
    got = dedup_lines(lines)
    for line, one in zip(lines, got):
        np.testing.assert_array_equal(one, dedup_points(line))
    usable = [p for p in got if p.shape[0] >= 2]
    bounds = np.cumsum([0] + [p.shape[0] for p in usable])
    np.testing.assert_array_equal(_normals_of_lines(np.concatenate(usable), bounds), np.concatenate([_normals(p) for p in usable]))
    # the median of each line's crossings beyond 0.1 m, where at least half its points found one
    nearest = np.array([1.5, 2.5, np.inf, 0.05, 2.0, 2.2, np.inf, np.inf, 9.0])
    assert _side_widths(nearest, np.array([0, 4, 6, 9])) == [2.0, 2.1, None]
