"""highway-env recordings carry the lanes of the planned route (HighwayWorld, planned_route)."""

from __future__ import annotations

import pytest

from boxplan.scene.highway_env_world import HighwayWorld, lane_feature_id


def _roads(route: tuple[str, ...]) -> list[str]:
    return sorted({r.rsplit(">", 1)[0] for r in route})


def test_merge_route_is_the_main_road_not_the_merging_lane() -> None:
    world = HighwayWorld("merge-v0", expert=True, duration_s=2.0)
    try:
        world.reset(0)
        scenario = world.scenario()
    finally:
        world.close()
    assert lane_feature_id(world.ego.lane_index) in scenario.route  # the ego's own lane
    assert _roads(scenario.route) == ["lane:a>b", "lane:b>c", "lane:c>d"]  # and the roads after it
    assert not any(r.startswith(("lane:j>k", "lane:k>b")) for r in scenario.route)  # the merging road is not


@pytest.mark.parametrize("seed", [0, 1])
def test_intersection_route_follows_the_expert_to_its_destination(seed: int) -> None:
    world = HighwayWorld("intersection-v0", expert=True, duration_s=2.0)
    try:
        world.reset(seed)
        route = world.scenario().route
        planned = [f"lane:{a}>{b}" for a, b, _ in world.ego.route]
    finally:
        world.close()
    assert set(planned) <= set(_roads(route))
    exits = [r for r in _roads(route) if r.startswith("lane:il")]
    assert len(exits) == 1  # one way out of the junction: the destination's
