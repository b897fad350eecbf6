"""The route as lanes: which lanes a logged drive follows, and the route flag on the map input."""

from __future__ import annotations

import numpy as np
import pytest

from boxplan.scene.features import FeatureConfig, sample_arrays
from boxplan.scene.route import logged_route, with_logged_route
from boxplan.scene.samples import build_sample
from boxplan.scene.scenario import MapFeature, MapType, Scenario


def _line(x0: float, y0: float, x1: float, y1: float, n: int = 30) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)])


def junction_scenario(route: tuple[str, ...] | None = None) -> Scenario:
    """An ego driving along y = 0 from x = 0 to 90 m (9 m/s, 10 s), straight through a junction. Lanes: the two it drives along, the lane beside them, the
    oncoming lane on the same centre line, a crossing lane, a left-turn connector that shares the
    junction's first 3 m, and a lane elsewhere."""
    steps = 101
    x = np.linspace(0.0, 90.0, steps)
    ego = np.column_stack([x, np.zeros(steps), np.zeros(steps), np.full(steps, 9.0), np.zeros(steps)])
    turn = np.vstack([_line(40.0, 0.0, 43.0, 0.0, 4), _line(43.0, 0.5, 46.0, 10.0, 10), _line(46.0, 10.0, 46.0, 40.0, 10)])
    lanes = {
        "approach": _line(-10.0, 0.0, 40.0, 0.0),
        "through": _line(40.0, 0.0, 120.0, 0.0),
        "beside": _line(-10.0, 3.5, 120.0, 3.5),
        "oncoming": _line(120.0, 0.0, -10.0, 0.0),
        "crossing": _line(45.0, -40.0, 45.0, 40.0),
        "left_turn": turn,
        "elsewhere": _line(0.0, 60.0, 90.0, 60.0),
    }
    features = tuple(MapFeature(name, MapType.LANE, line) for name, line in lanes.items())
    features += (MapFeature("edge", MapType.ROAD_EDGE, _line(-10.0, -2.0, 120.0, -2.0)),)
    return Scenario(
        scenario_id="junction", source="test", timestamps=np.arange(steps) * 0.1, ego=ego,
        ego_valid=np.ones(steps, dtype=bool), ego_size=np.array([4.5, 1.9]), agents=np.zeros((0, steps, 5)),
        agents_valid=np.zeros((0, steps), dtype=bool), agents_size=np.zeros((0, 2)),
        agents_type=np.zeros(0, dtype=np.int64), agent_ids=(), map_features=features, route=route,
    )


def test_logged_route_is_exactly_the_lanes_the_drive_follows() -> None:
    assert logged_route(junction_scenario()) == ("approach", "through")


def test_logged_route_of_a_drive_only_partly_logged() -> None:
    """Only the valid poses count: a drive logged up to x = 30 m follows the approach lane alone."""
    scenario = junction_scenario()
    valid = scenario.ego[:, 0] <= 30.0
    assert logged_route(scenario.with_tracks(ego_valid=valid)) == ("approach",)


def test_a_named_route_is_kept_and_simulators_keep_it() -> None:
    named = junction_scenario(route=("beside",))
    assert with_logged_route(named).route == ("beside",)
    assert with_logged_route(junction_scenario()).route == ("approach", "through")
    assert named.with_tracks(ego=named.ego.copy()).route == ("beside",)


def test_route_must_be_ids() -> None:
    with pytest.raises(ValueError, match="route"):
        junction_scenario(route=["approach"])  # a list, not a tuple


def test_route_flag_is_a_map_channel_set_on_route_lanes_only() -> None:
    scenario = with_logged_route(junction_scenario())
    sample = build_sample(scenario, 30)
    assert sample.map_on_route is not None
    plain = sample_arrays(sample, FeatureConfig())["map_points"]
    routed = sample_arrays(sample, FeatureConfig(route=True))["map_points"]
    assert plain.shape[-1] == 4 and routed.shape[-1] == 5
    np.testing.assert_array_equal(routed[..., :4], plain)
    on = sample.map_on_route
    assert on.sum() == 2
    valid = sample.map_valid
    assert np.all(routed[on][..., 4][valid[on]] == 1.0)
    assert np.all(routed[~on][..., 4] == 0.0)
    assert FeatureConfig(route=True).map_features == 5


def test_route_flag_is_zero_without_a_route() -> None:
    sample = build_sample(junction_scenario(), 30)
    assert not sample.map_on_route.any()
    assert np.all(sample_arrays(sample, FeatureConfig(route=True))["map_points"][..., 4] == 0.0)


def test_feature_config_route_round_trips_and_is_checked() -> None:
    config = FeatureConfig(route=True)
    assert FeatureConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="route"):
        FeatureConfig(route=1)
