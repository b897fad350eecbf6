"""The CLS arithmetic by hand, and every vectorised closed-loop metric against the per-step shapely loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from boxplan.eval.metrics import closed_loop_score, evaluate_closed_loop, evaluate_scenario, mean_score
from boxplan.scene.scenario import AgentType
from tests.conftest import straight_scenario
from tests.eval.metrics.loop import evaluate_loop
from tests.eval.metrics.scenes import DT, road, states, straight

ONES = dict(
    no_at_fault_collisions=1.0, drivable_area=1.0, making_progress=1.0, driving_direction=1.0,
    progress=1.0, ttc=1.0, speed_limit=1.0, comfort=1.0,
)  # fmt: skip


def cls(**changes: float) -> float:
    return float(closed_loop_score(**{**ONES, **changes}))


def test_cls_worked_examples() -> None:
    assert cls() == 1.0
    assert cls(no_at_fault_collisions=0.5) == 0.5  # one static object hit
    assert cls(no_at_fault_collisions=0.5, comfort=0.0) == pytest.approx(0.5 * 14 / 16)  # 0.4375
    assert cls(progress=0.5) == pytest.approx((5 * 0.5 + 5 + 4 + 2) / 16)  # 0.84375
    assert cls(ttc=0.0, speed_limit=0.5) == pytest.approx((5 + 0 + 2 + 2) / 16)  # 0.5625
    assert cls(driving_direction=0.5, drivable_area=1.0, progress=0.25) == pytest.approx(0.5 * (1.25 + 11) / 16)
    assert cls(making_progress=0.0) == 0.0
    scores = closed_loop_score(**{**ONES, "comfort": np.array([1.0, 0.0]), "drivable_area": np.array([1.0, 0.0])})
    np.testing.assert_allclose(scores, [1.0, 0.0])
    assert mean_score([1.0, 0.5, 0.0, 0.9]) == pytest.approx(0.6)
    with pytest.raises(ValueError, match="ttc"):
        cls(ttc=1.5)


def test_expert_replay_on_a_straight_road_scores_one() -> None:
    s = straight_scenario(steps=80)
    r = evaluate_scenario(s, s.ego[:, :3])
    assert r.score[0] == 1.0
    assert all(float(v[0]) == 1.0 for v in r.scores().values())


def test_one_static_object_hit_halves_the_cls() -> None:
    lanes = road(lanes=1)
    ego = straight(8.0, 60)
    cone = states(straight(0.0, 60, origin=(30.0, 1.2)), 0.0)  # at the lane's edge, clipped by the ego
    r = evaluate_closed_loop(
        ego, DT, cone[None], np.ones((1, 60), bool), np.array([[0.5, 0.5]]), np.array([int(AgentType.TRAFFIC_CONE)]),
        lanes, ego,
    )  # fmt: skip
    assert r.collisions.score[0] == 0.5
    # the cone also makes TTC fail (0 at the collision step): 0.5 * (5 + 0 + 4 + 2) / 16
    assert r.ttc.score[0] == 0.0
    assert r.score[0] == pytest.approx(0.5 * 11 / 16)


def random_scene(seed: int, batch: int = 6, steps: int = 60):
    """Three lanes with polygons (one with a 12 m/s limit), an intersection, mixed tracks, and ego
    variations that collide, leave the road, reverse, stop and speed."""
    rng = np.random.default_rng(seed)
    crossing = np.array([[30.0, -2.0], [50.0, -2.0], [50.0, 9.0], [30.0, 9.0]])
    scene_map = road(lanes=3, width=3.5, length=500.0, start=-100.0, speed_limits=[12.0, None, None],
                     intersections=[crossing])  # fmt: skip
    t = np.arange(steps) * DT
    expert = straight(10.0, steps)
    egos = []
    for i in range(batch):
        speed = rng.uniform(-2.0, 16.0) if i else 10.0
        lateral = rng.uniform(-1.0, 8.0) * np.sin(rng.uniform(0.1, 0.8) * t) if i > 1 else 0.0 * t
        x = speed * t + 0.5 * rng.uniform(-1.5, 1.5) * t**2
        y = lateral + rng.uniform(-0.5, 0.5)
        yaw = np.arctan2(np.gradient(y), np.gradient(x) + 1e-3)
        egos.append(np.column_stack([x, y, yaw]))
    rows, kinds, sizes = [], [], []
    for lane_y, v, x0 in ((0.0, 5.0, 25.0), (3.5, 12.0, -15.0), (7.0, -9.0, 150.0), (0.0, 0.0, 80.0)):
        rows.append(states(straight(abs(v), steps, heading=0.0 if v >= 0 else math.pi, origin=(x0, lane_y)), abs(v)))
        kinds.append(AgentType.CAR)
        sizes.append((4.5, 1.9))
    rows.append(states(straight(0.0, steps, origin=(60.0, 1.0)), 0.0))
    kinds.append(AgentType.TRAFFIC_CONE)
    sizes.append((0.5, 0.5))
    rows.append(states(straight(1.5, steps, heading=-math.pi / 2, origin=(45.0, 9.0)), 1.5))
    kinds.append(AgentType.PEDESTRIAN)
    sizes.append((0.6, 0.6))
    valid = rng.uniform(size=(len(rows), steps)) > 0.1
    return (np.stack(egos), np.stack(rows), valid, np.array(sizes), np.array([int(k) for k in kinds]), scene_map, expert)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_metrics_match_the_per_step_loop(seed: int) -> None:
    egos, agents, valid, sizes, kinds, scene_map, expert = random_scene(seed)
    fast = evaluate_closed_loop(egos, DT, agents, valid, sizes, kinds, scene_map, expert)
    scores = fast.scores()
    for b in range(egos.shape[0]):
        slow = evaluate_loop(egos[b], DT, agents, valid, sizes, kinds, scene_map, expert)
        for name, value in slow.scores.items():
            assert scores[name][b] == pytest.approx(value, abs=1e-9), (seed, b, name)
        np.testing.assert_array_equal(fast.ttc.ttc[b], slow.ttc)
        np.testing.assert_allclose(fast.drivable.max_distance[b], slow.max_corner_distance, atol=1e-9)
        np.testing.assert_array_equal(fast.direction.lane[b], slow.lane)
        np.testing.assert_allclose(fast.direction.progress[b], slow.direction_progress, atol=1e-9)
        np.testing.assert_allclose(fast.speed_limit.overspeed[b], slow.overspeed, atol=1e-12)
        np.testing.assert_array_equal(fast.ego_in_lane[b], slow.in_lane)
        kinds_fast = {int(n): int(k) for n, k in enumerate(fast.collisions.kind[b]) if k >= 0}
        assert kinds_fast == slow.collision_kind


def test_the_random_scenes_exercise_the_metrics() -> None:
    # guard against the oracle comparison passing trivially: the scenes must produce failures
    seen: dict[str, set[float]] = {}
    for seed in (0, 1, 2):
        egos, agents, valid, sizes, kinds, scene_map, expert = random_scene(seed)
        for name, v in evaluate_closed_loop(egos, DT, agents, valid, sizes, kinds, scene_map, expert).scores().items():
            seen.setdefault(name, set()).update(np.round(v, 3).tolist())
    for name in ("no_ego_at_fault_collisions", "drivable_area_compliance", "time_to_collision_within_bound",
                 "ego_is_comfortable", "speed_limit_compliance"):  # fmt: skip
        assert len(seen[name]) > 1, name


def test_highway_score_is_the_cls_of_what_an_episode_shows() -> None:
    from boxplan.eval.metrics import highway_score

    got = highway_score([0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [50.0, 120.0, 100.0, 100.0, 15.0], [100.0] * 5,
                        [1.0, 0.0, 1.0, 1.0, 1.0])
    # half the expert's progress, comfortable: (5 * 0.5 + 5 + 4 + 2) / 16; past the expert, not
    # comfortable: (5 + 5 + 4) / 16; a crash or leaving the road: 0; under 0.2 of its progress: 0.
    np.testing.assert_allclose(got, [13.5 / 16, 14.0 / 16, 0.0, 0.0, 0.0])
