"""The route path (Batch.route_path): the route's centre line ahead of the ego, worked by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from boxplan.scene.batch import ROUTE_PATH_POINTS, ROUTE_PATH_SPACING, Batch
from boxplan.scene.cache import FeatureCache, build_cache
from boxplan.scene.features import ROUTE_BLEND_M, FeatureConfig, collate, route_path, straight_ahead
from boxplan.scene.samples import build_sample
from boxplan.scene.scenario import MapFeature, MapType, Scenario
from tests.scene.test_route import _line, junction_scenario


def _standing(lanes: dict[str, np.ndarray], route: tuple[str, ...], steps: int = 30) -> Scenario:
    """An ego standing at the world origin facing +x, among `lanes`, its route the named lanes."""
    ego = np.zeros((steps, 5))
    features = tuple(MapFeature(name, MapType.LANE, line) for name, line in lanes.items())
    return Scenario(
        scenario_id="standing", source="test", timestamps=np.arange(steps) * 0.1, ego=ego,
        ego_valid=np.ones(steps, dtype=bool), ego_size=np.array([4.5, 1.9]), agents=np.zeros((0, steps, 5)),
        agents_valid=np.zeros((0, steps), dtype=bool), agents_size=np.zeros((0, 2)),
        agents_type=np.zeros(0, dtype=np.int64), agent_ids=(), map_features=features, route=route,
    )


def _path(lanes: dict[str, np.ndarray], route: tuple[str, ...]) -> np.ndarray:
    return route_path(build_sample(_standing(lanes, route), 20, futures=False))


def _arc(radius: float, start: float, stop: float, n: int = 200) -> np.ndarray:
    """A left turn about (0, radius), from angle `start` to `stop` (0: the origin, heading +x)."""
    a = np.linspace(start, stop, n)
    return np.column_stack([radius * np.sin(a), radius * (1.0 - np.cos(a))])


def _spacing(path: np.ndarray) -> np.ndarray:
    return np.hypot(*np.diff(path, axis=0).T)


def test_a_straight_route_is_straight_ahead() -> None:
    path = _path({"lane": _line(-30.0, 0.0, 80.0, 0.0)}, ("lane",))
    assert path.shape == (ROUTE_PATH_POINTS, 2)
    np.testing.assert_allclose(path, straight_ahead(), atol=1e-9)


def test_a_quarter_turn_route_is_followed_on_the_arc_then_straight_on() -> None:
    """A 20 m left turn (a lane ending after a quarter circle, then a lane north): path points on the
    circle at 1 m of arc apart, then on x = 20 going +y."""
    r = 20.0
    lanes = {"before": _line(-30.0, 0.0, 0.0, 0.0), "turn": _arc(r, 0.0, np.pi / 2),
             "after": _line(r, r, r, r + 50.0), "straight": _line(0.0, 0.0, 60.0, 0.0)}
    path = _path(lanes, ("before", "turn", "after"))
    np.testing.assert_allclose(path[0], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(_spacing(path), ROUTE_PATH_SPACING, atol=2e-3)
    # The sample keeps 20 points of the 31 m arc: its chords (1.65 m) fall 1.7 cm inside the circle.
    on_arc = path[: int(np.pi / 2 * r) - 1]
    np.testing.assert_allclose(np.hypot(on_arc[:, 0], on_arc[:, 1] - r), r, atol=2.5e-2)
    s = np.arange(len(on_arc)) * ROUTE_PATH_SPACING
    np.testing.assert_allclose(on_arc, np.column_stack([r * np.sin(s / r), r * (1 - np.cos(s / r))]), atol=5e-2)
    after = path[int(np.pi / 2 * r) + 2 :]
    np.testing.assert_allclose(after[:, 0], r, atol=5e-3)
    assert np.all(np.diff(after[:, 1]) > 0.99)


def test_the_path_starts_at_the_ego_and_fades_onto_the_centre_line() -> None:
    """The only route lane runs 3 m to the ego's left: the path starts at the ego, reaches the lane by
    ROUTE_BLEND_M and goes on along it."""
    path = _path({"left": _line(-30.0, 3.0, 90.0, 3.0)}, ("left",))
    np.testing.assert_allclose(path[0], [0.0, 0.0], atol=1e-9)
    beyond = path[int(ROUTE_BLEND_M / ROUTE_PATH_SPACING) + 1 :]
    np.testing.assert_allclose(beyond[:, 1], 3.0, atol=1e-9)
    assert np.all(np.diff(path[:, 1]) >= -1e-12) and np.all(np.diff(path[:, 0]) > 0.9)


@pytest.mark.parametrize("route", [(), ("oncoming",), ("far",)])
def test_no_route_lane_near_the_ego_running_its_way_is_straight_ahead(route: tuple[str, ...]) -> None:
    lanes = {"oncoming": _line(80.0, 0.0, -30.0, 0.0), "far": _line(-30.0, 8.0, 80.0, 8.0)}
    np.testing.assert_allclose(_path(lanes, route), straight_ahead(), atol=1e-12)


def test_where_the_route_branches_it_goes_on_through_the_lane_it_continues_on() -> None:
    """A connector on the route that shares the junction's first metres (a log that passed there twice)
    ends after 43 m; the lane straight through goes on: the path goes straight through."""
    scenario = junction_scenario(route=("approach", "left_turn", "through"))
    path = route_path(build_sample(scenario, 30, futures=False))  # the ego at x = 27 m
    np.testing.assert_allclose(path, straight_ahead(), atol=1e-6)
    turning = junction_scenario(route=("approach", "left_turn"))  # the route turns: so does the path
    path = route_path(build_sample(turning, 30, futures=False))
    assert path[-1, 1] > 15.0 and abs(path[-1, 0] - 19.0) < 1.0  # going north on x = 46 m (19 m ahead)


def test_batches_carry_the_route_path_only_with_the_route_features(tmp_path) -> None:
    lanes = {"turn": _arc(20.0, -0.5, np.pi / 2), "straight": _line(-30.0, 0.0, 60.0, 0.0)}
    scenario = _standing(lanes, ("turn",), steps=120)
    sample = build_sample(scenario, 20)
    routed = collate([sample], FeatureConfig(route=True))
    torch.testing.assert_close(routed.route_path[0], torch.tensor(route_path(sample), dtype=torch.float32))
    assert routed.route_path[0, -1, 1] > 10.0
    plain = collate([sample], FeatureConfig())
    torch.testing.assert_close(plain.route_path[0], torch.tensor(straight_ahead(), dtype=torch.float32))
    config = FeatureConfig(route=True, agent_repr="bev")
    build_cache([scenario], tmp_path, config, progress=False)
    cached = FeatureCache(tmp_path, expect=config).get_batch([0])
    torch.testing.assert_close(cached.route_path, collate([sample], config).route_path)


def test_batch_checks_the_route_path() -> None:
    batch = collate([build_sample(junction_scenario(), 30)])
    fields = {name: getattr(batch, name) for name in batch.__dataclass_fields__}
    with pytest.raises(ValueError, match=r"'route_path' must have shape \[1, 64, 2\]"):
        Batch(**{**fields, "route_path": torch.zeros(1, 64, 3)})
    with pytest.raises(ValueError, match="route_path.*at least 2 points"):
        Batch(**{**fields, "route_path": torch.zeros(1, 1, 2)})
    del fields["route_path"]
    torch.testing.assert_close(Batch(**fields).route_path[0], torch.tensor(straight_ahead(), dtype=torch.float32))


def test_a_gap_between_route_lanes_is_bridged_where_nothing_joins_nearer() -> None:
    """The route's next lane starts 6 m past the end of the current one (a roundabout's entry and its
    ring in highway-env): the path goes on along it instead of straight on."""
    ring = np.array([[14.0, 4.5], [24.0, 7.0], [32.0, 14.0], [36.0, 24.0]])
    lanes = {"entry": _line(-30.0, 0.0, 10.0, 0.0), "ring": ring}
    path = _path(lanes, ("entry", "ring"))
    assert path[-1, 1] > 20.0  # along the ring lane, heading up and left
    alone = _path({"entry": lanes["entry"]}, ("entry",))
    np.testing.assert_allclose(alone, straight_ahead(), atol=1e-9)
