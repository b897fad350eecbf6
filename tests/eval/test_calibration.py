"""The yardstick on real logs: the logged human expert, replayed closed loop, is scored as a human."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from boxplan.eval.metrics import MULTIPLIER_SCORES
from boxplan.eval.policies import ExpertPolicy
from boxplan.eval.runner import log_replay_row
from boxplan.eval.simulate import simulate
from boxplan.kinematics import VehicleParams
from boxplan.scene.readers import list_scenarios
from tests.conftest import shared_data


@pytest.mark.slow
def test_the_expert_passes_every_multiplier_on_every_shared_log() -> None:
    scores = {}
    for entry in list_scenarios(shared_data()):
        log = entry.read()
        row = log_replay_row(log, simulate(log, ExpertPolicy(log)), VehicleParams())
        failed = [m for m in MULTIPLIER_SCORES if row[m] != 1.0]
        assert not failed, f"{log.scenario_id}: the logged expert fails {failed}"
        scores[log.scenario_id] = row["score"]
    assert len(scores) >= 15
    # nuPlan's own log replay scores 0.94 on Val14; time-to-collision is the one metric that is left
    # to chance: in one Argoverse 2 log the expert passes a creeping car with 0.3 m to spare, and a
    # heading 0.03 rad off the logged one projects an overlap inside 0.95 s
    assert np.mean(list(scores.values())) >= 0.9
    low = {k: v for k, v in scores.items() if v < 0.85}
    assert len(low) <= 1, low


# ----------------------------------------------------------------------------- maps of each kind
RADIUS, SPEED, LANE = 40.0, 8.0, 3.5


def _arc(offset: float, start: float = -0.6, stop: float = 4.2, n: int = 300) -> np.ndarray:
    """Points [n, 2] of the circle of radius RADIUS - offset about (0, RADIUS), counter-clockwise."""
    angle = np.linspace(start, stop, n)
    r = RADIUS - offset
    return np.column_stack([r * np.sin(angle), RADIUS - r * np.cos(angle)])


def _curved_road(kind: str):
    """A two-lane road bending left, the ego in the right-hand lane at SPEED, drawn as `kind` maps draw it:
    'waymo' (centre lines, lane lines and road edges, no polygons) or 'av2' (lane polygons from their
    boundaries and a drivable-area polygon)."""
    from boxplan.scene.scenario import MapFeature, MapType, Scenario

    steps = 200
    angle = -0.25 + SPEED * 0.1 * np.arange(steps) / RADIUS
    ego = np.column_stack([RADIUS * np.sin(angle), RADIUS - RADIUS * np.cos(angle), angle,
                           SPEED * np.cos(angle), SPEED * np.sin(angle)])  # fmt: skip
    ours, theirs = _arc(0.0), _arc(LANE)[::-1]
    features = [MapFeature("ours", MapType.LANE, ours), MapFeature("theirs", MapType.LANE, theirs)]
    areas: tuple = ()
    if kind == "waymo":
        features += [MapFeature("kerb_r", MapType.ROAD_EDGE, _arc(-LANE / 2)),
                     MapFeature("middle", MapType.ROAD_LINE, _arc(LANE / 2)),
                     MapFeature("kerb_l", MapType.ROAD_EDGE, _arc(1.5 * LANE))]  # fmt: skip
    else:
        def outline(a, b):
            return np.vstack([_arc(a), _arc(b)[::-1]])

        features = [dataclasses.replace(features[0], polygon=outline(-LANE / 2, LANE / 2)),
                    dataclasses.replace(features[1], polygon=outline(LANE / 2, 1.5 * LANE))]  # fmt: skip
        features += [MapFeature(f"b{i}", MapType.LANE_BOUNDARY, _arc(o)) for i, o in enumerate((-LANE / 2, LANE / 2, 1.5 * LANE))]
        areas = (outline(-LANE / 2, 1.5 * LANE),)
    return Scenario(
        scenario_id=kind, source="tests", timestamps=0.1 * np.arange(steps), ego=ego,
        ego_valid=np.ones(steps, dtype=bool), ego_size=np.array([4.8, 2.0]), agents=np.zeros((0, steps, 5)),
        agents_valid=np.zeros((0, steps), dtype=bool), agents_size=np.zeros((0, 2)),
        agents_type=np.zeros(0, dtype=np.int64), agent_ids=(), map_features=tuple(features), drivable_areas=areas,
    )  # fmt: skip


@pytest.mark.parametrize("kind", ["waymo", "av2"])
def test_on_each_kind_of_map_the_expert_passes_and_leaving_the_road_is_caught(kind: str) -> None:
    from boxplan.eval.metrics import MetricMap
    from boxplan.eval.metrics.direction import driving_direction_compliance
    from boxplan.eval.metrics.drivable import drivable_area_compliance

    log = _curved_road(kind)
    row = log_replay_row(log, simulate(log, ExpertPolicy(log)), VehicleParams())
    assert all(row[m] == 1.0 for m in MULTIPLIER_SCORES), {m: row[m] for m in MULTIPLIER_SCORES}
    assert row["score"] >= 0.99
    road = MetricMap.from_scenario(log)
    poses = log.ego[:, :3]
    kerb = poses.copy()  # 4 m to the right: over the kerb
    kerb[:, 0] += 4.0 * np.sin(poses[:, 2])
    kerb[:, 1] -= 4.0 * np.cos(poses[:, 2])
    assert not drivable_area_compliance(kerb, road).passed[0]
    wrong_way = poses[::-1].copy()  # the same path driven backwards: against the lane
    wrong_way[:, 2] += np.pi
    assert driving_direction_compliance(wrong_way, log.dt, road).score[0] < 1.0
    oncoming = poses.copy()  # in the other lane, against its flow
    oncoming[:, 0] -= LANE * np.sin(poses[:, 2])
    oncoming[:, 1] += LANE * np.cos(poses[:, 2])
    assert drivable_area_compliance(oncoming, road).passed[0]
    assert driving_direction_compliance(oncoming, log.dt, road).score[0] < 1.0
