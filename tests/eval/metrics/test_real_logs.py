"""The expert (the logged ego replayed) scored on the shared real logs: ScenarioNet nuScenes and AV2.

Printed per scenario (run with -s to see the table). The expert's own progress ratio is 1 by
definition; on these logs it also never leaves the road, never drives backwards, hits nothing at
fault and keeps its TTC. Its comfort can fail: accelerations here come from differentiating logged
poses, which are noisier than a vehicle's own acceleration signal.
"""

from __future__ import annotations

import numpy as np
import pytest

from boxplan.eval.metrics import MetricMap, evaluate_scenario, mean_score
from boxplan.scene.readers import read_scenarios
from tests.conftest import shared_data


@pytest.mark.parametrize("source", ["scenarionet", "av2"])
def test_expert_closed_loop_score_on_shared_logs(source: str) -> None:
    scenarios = read_scenarios(shared_data(source))
    assert scenarios, f"no scenarios read from shared/data/{source}"
    scores = []
    print(f"\nexpert log replay on shared/data/{source}")
    for s in scenarios:
        steps = np.flatnonzero(s.ego_valid)
        first, last = int(steps[0]), int(steps[-1]) + 1
        r = evaluate_scenario(s, s.ego[first:last, :3], first, scene_map=MetricMap.from_scenario(s))
        named = {k: float(v[0]) for k, v in r.scores().items()}
        scores.append(named["score"])
        failing = [k for k, v in named.items() if v < 1.0 and k != "score"]
        print(f"  {s.scenario_id[:36]:<38} CLS {named['score']:.3f}  below 1: {', '.join(failing) or '-'}")
        assert named["ego_progress_along_expert_route"] == 1.0  # the expert against itself
        assert named["ego_is_making_progress"] == 1.0
        assert named["driving_direction_compliance"] == 1.0
        assert named["drivable_area_compliance"] == 1.0
        assert named["no_ego_at_fault_collisions"] == 1.0
        assert 0.0 <= named["score"] <= 1.0
    print(f"  mean CLS over {len(scores)} scenarios: {mean_score(scores):.3f}")


@pytest.mark.slow
def test_vectorised_metrics_match_the_loop_on_a_real_map() -> None:
    from tests.eval.metrics.loop import evaluate_loop

    s = read_scenarios(shared_data("av2", "sensor_logs"))[0]  # lane polygons, overlapping connectors
    steps = np.flatnonzero(s.ego_valid)
    first, last = int(steps[0]), int(steps[-1]) + 1
    expert = s.ego[first:last, :3]
    sway = 2.5 * np.sin(0.05 * np.arange(len(expert)))  # drift across the lane lines and back
    moved = expert.copy()
    moved[:, 0] -= sway * np.sin(expert[:, 2])
    moved[:, 1] += sway * np.cos(expert[:, 2])
    egos = np.stack([expert, moved])
    scene_map = MetricMap.from_scenario(s)
    fast = evaluate_scenario(s, egos, first, scene_map=scene_map)
    for b in range(2):
        slow = evaluate_loop(egos[b], s.dt, s.agents[:, first:last], s.agents_valid[:, first:last], s.agents_size,
                             s.agents_type, scene_map, expert)  # fmt: skip
        for name, value in slow.scores.items():
            assert fast.scores()[name][b] == pytest.approx(value, abs=1e-9), name
        np.testing.assert_array_equal(fast.direction.lane[b], slow.lane)
        np.testing.assert_array_equal(fast.ego_in_lane[b], slow.in_lane)
        np.testing.assert_array_equal(fast.ttc.ttc[b], slow.ttc)
    assert not fast.ego_in_lane[1].all()  # the sway does leave the lanes
