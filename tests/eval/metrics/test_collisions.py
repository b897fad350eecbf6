"""no_ego_at_fault_collisions and time_to_collision_within_bound: known box overlaps and projections.

Ego box 5.176 x 2.297 m (VehicleParams), test cars 4.5 x 1.9 m: two boxes in line touch when their
centres are (5.176 + 4.5) / 2 = 4.838 m apart.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from boxplan.eval.metrics import (
    CollisionClass,
    CollisionType,
    collision_score,
    no_ego_at_fault_collisions,
    time_to_collision_within_bound,
)
from boxplan.eval.metrics.geometry import box_corners
from boxplan.scene.scenario import AgentType
from tests.eval.metrics.scenes import DT, PARAMS, road, states, straight, tracks

T = 40
TOUCH = (PARAMS.length + 4.5) / 2  # 4.838 m


def collide(ego: np.ndarray, *rows: np.ndarray, **kw):
    extra = {k: kw.pop(k) for k in ("kinds", "sizes") if k in kw}
    return no_ego_at_fault_collisions(ego, DT, **tracks(*rows, **extra), **kw)


def test_rear_ending_a_slower_car_is_active_front_and_at_fault() -> None:
    ego = straight(10.0, T)
    lead = states(straight(5.0, T, origin=(12.0, 0.0)), 5.0)
    r = collide(ego, lead)
    step = math.ceil((12.0 - TOUCH) / 5.0 / DT)  # centre gap 12 - 5 t reaches 4.838 m at 1.43 s
    assert r.step[0, 0] == step == 15
    assert r.kind[0, 0] == CollisionType.ACTIVE_FRONT
    assert r.at_fault[0, 0] and r.counts[0].tolist() == [0, 1, 0]
    assert r.score[0] == 0.0 and not r.passed[0]
    assert r.new_at_fault[0, step] == 1 and r.new_at_fault.sum() == 1
    assert not r.in_collision[0, :step].any() and r.in_collision[0, step]


def test_being_hit_from_behind_is_active_rear_and_not_at_fault() -> None:
    ego = straight(5.0, T)
    follower = states(straight(10.0, T, origin=(-12.0, 0.0)), 10.0)
    r = collide(ego, follower)
    assert r.step[0, 0] == 15
    assert r.kind[0, 0] == CollisionType.ACTIVE_REAR
    assert not r.at_fault[0, 0] and r.score[0] == 1.0 and r.passed[0]


def test_stationary_ego_hit_is_stopped_ego_and_not_at_fault() -> None:
    ego = straight(0.0, T)
    oncoming = states(straight(5.0, T, heading=math.pi, origin=(12.0, 0.0)), 5.0)
    r = collide(ego, oncoming)
    assert r.kind[0, 0] == CollisionType.STOPPED_EGO and not r.at_fault[0, 0]
    assert r.score[0] == 1.0


def test_hitting_one_static_object_halves_the_score_and_counts_once() -> None:
    ego = straight(10.0, T)
    cone = states(straight(0.0, T, origin=(20.0, 0.0)), 0.0)
    r = collide(ego, cone, kinds=[AgentType.TRAFFIC_CONE], sizes=[[0.5, 0.5]])
    assert r.kind[0, 0] == CollisionType.STOPPED_TRACK and r.at_fault[0, 0]
    assert r.step[0, 0] == math.ceil((20.0 - (PARAMS.length + 0.5) / 2) / 10.0 / DT)  # 18
    assert r.in_collision[0].sum() > 1  # the ego drives through it for several steps ...
    assert r.counts[0].tolist() == [0, 0, 1]  # ... and it counts once
    assert r.score[0] == 0.5
    two = collide(ego, cone, states(straight(0.0, T, origin=(25.0, 0.5)), 0.0),
                  kinds=[AgentType.TRAFFIC_CONE, AgentType.BARRIER], sizes=[[0.5, 0.5], [0.5, 0.5]])  # fmt: skip
    assert two.counts[0].tolist() == [0, 0, 2] and two.score[0] == 0.0


def test_stopped_car_hit_is_stopped_track() -> None:
    ego = straight(10.0, T)
    parked = states(straight(0.0, T, origin=(20.0, 0.0)), 0.0)
    r = collide(ego, parked)
    assert r.kind[0, 0] == CollisionType.STOPPED_TRACK and r.score[0] == 0.0


def test_side_swipe_is_lateral_and_at_fault_only_between_lanes() -> None:
    # a car alongside at 2.0 m lateral offset (half widths 1.15 + 0.95 = 2.10 m): overlapping from step 0
    lanes = road(lanes=2, width=3.5)
    for ego_y, in_lane in ((0.0, True), (1.75, False)):  # lane 0, or straddling lanes 0 and 1
        ego = straight(10.0, T, origin=(0.0, ego_y))
        side = states(straight(10.0, T, origin=(0.0, ego_y + 2.0)), 10.0)
        ego_in_lane = lanes.in_lane(box_corners(ego, PARAMS.length, PARAMS.width))
        assert ego_in_lane.all() == in_lane
        r = collide(ego, side, ego_in_lane=ego_in_lane)
        assert r.kind[0, 0] == CollisionType.ACTIVE_LATERAL and r.step[0, 0] == 0
        assert r.at_fault[0, 0] == (not in_lane)


def test_vulnerable_road_user_class() -> None:
    ego = straight(10.0, T)
    walker = states(straight(0.0, T, origin=(20.0, 0.0)), 0.0)
    r = collide(ego, walker, kinds=[AgentType.PEDESTRIAN], sizes=[[0.6, 0.6]])
    assert r.track_class[0] == CollisionClass.VRU and r.counts[0].tolist() == [1, 0, 0] and r.score[0] == 0.0


def test_invalid_steps_do_not_collide() -> None:
    ego = straight(10.0, T)
    kw = tracks(states(straight(0.0, T, origin=(20.0, 0.0)), 0.0))
    kw["agents_valid"][:] = False
    assert not no_ego_at_fault_collisions(ego, DT, **kw).collided.any()


def test_collision_score_arithmetic() -> None:
    # (VRU, vehicle, object) counts -> prod max(0, 1 - n / (thr + 1)), thresholds (0, 0, 1)
    assert collision_score(np.array([0, 0, 0])) == 1.0
    assert collision_score(np.array([0, 0, 1])) == 0.5
    assert collision_score(np.array([0, 0, 3])) == 0.0
    assert collision_score(np.array([0, 1, 0])) == 0.0
    assert collision_score(np.array([1, 0, 0])) == 0.0


def test_bad_track_shapes_name_the_field() -> None:
    with pytest.raises(ValueError, match="agents_size"):
        no_ego_at_fault_collisions(straight(1.0, 5), DT, np.zeros((2, 5, 5)), np.ones((2, 5), bool),
                                   np.ones((3, 2)), np.ones(2, int))  # fmt: skip
    with pytest.raises(ValueError, match="agents must have shape"):
        no_ego_at_fault_collisions(straight(1.0, 5), DT, np.zeros((2, 4, 5)), np.ones((2, 4), bool),
                                   np.ones((2, 2)), np.ones(2, int))  # fmt: skip


# ------------------------------------------------------------------ time to collision


def ttc(ego: np.ndarray, *rows: np.ndarray, **kw):
    extra = {k: kw.pop(k) for k in ("kinds", "sizes") if k in kw}
    return time_to_collision_within_bound(ego, DT, **tracks(*rows, **extra), **kw)


def test_closing_on_a_stopped_car_from_10_m_at_10_mps_fails() -> None:
    ego = straight(10.0, 5)  # 1 m per step; the stopped car's centre 10 m ahead
    parked = states(straight(0.0, 5, origin=(10.0, 0.0)), 0.0)
    r = ttc(ego, parked)
    # at step t the gap left before contact is 10 - t - 4.838 m, closed at 1 m per 0.1 s projection
    expected = [math.ceil(10.0 - t - TOUCH) * 0.1 for t in range(5)]
    np.testing.assert_allclose(r.ttc[0], expected, atol=1e-9)
    np.testing.assert_allclose(r.ttc[0], [0.6, 0.5, 0.4, 0.3, 0.2], atol=1e-9)
    assert r.min_ttc[0] == pytest.approx(0.2) and not r.passed[0] and r.score[0] == 0.0


def test_parallel_lanes_pass() -> None:
    ego = straight(10.0, T)
    slower = states(straight(5.0, T, origin=(10.0, 3.5)), 5.0)  # adjacent lane, ahead (bearing < 30 deg)
    oncoming = states(straight(10.0, T, heading=math.pi, origin=(60.0, -3.5)), 10.0)
    r = ttc(ego, slower, oncoming)
    assert np.isinf(r.ttc).all() and r.passed[0] and r.score[0] == 1.0


def test_stopped_ego_has_no_ttc() -> None:
    r = ttc(straight(0.0, 10), states(straight(0.0, 10, origin=(6.0, 0.0)), 0.0))
    assert np.isinf(r.ttc).all() and r.passed[0]


def test_a_car_crossing_from_the_side_counts_only_when_the_ego_is_not_in_its_lane() -> None:
    # a car 10 m ahead and 10 m left crossing at 10 m/s: both reach (10, 0) at 1 s. Seen from the
    # rear axle it stays more than 30 deg off the heading for the first 8 steps (lateral, not ahead)
    ego = straight(10.0, 10)
    crossing = states(straight(10.0, 10, heading=-math.pi / 2, origin=(10.0, 10.0)), 10.0)
    kept = ttc(ego, crossing, ego_in_lane=np.ones(10, bool))
    wide = ttc(ego, crossing, ego_in_lane=np.zeros(10, bool))
    assert np.isinf(kept.ttc[0, :5]).all()  # in its lane: lateral tracks ignored
    assert np.isfinite(wide.ttc[0, :5]).all() and not wide.passed[0]  # between lanes: they count
    assert np.all(np.diff(wide.ttc[0, :5]) < 0)  # and the TTC shrinks as they close in
    assert kept.ttc[0, 7] == 0.0  # it then hits the ego's front bumper: at fault, TTC 0


def test_ttc_is_zero_when_an_at_fault_collision_starts() -> None:
    ego = straight(10.0, T)
    parked = states(straight(0.0, T, origin=(20.0, 0.0)), 0.0)
    r = ttc(ego, parked)
    first = math.ceil((20.0 - TOUCH) / 10.0 / DT)  # 16
    assert r.ttc[0, first] == 0.0
    assert np.isinf(r.ttc[0, first + 1 :]).all()  # the collided track leaves the analysis


def test_a_scene_without_tracks_has_no_collision_to_come() -> None:
    t = np.arange(30) * 0.1
    poses = np.column_stack([8.0 * t, np.zeros(30), np.zeros(30)])
    result = time_to_collision_within_bound(poses, 0.1, np.zeros((0, 30, 5)), np.zeros((0, 30), bool),
                                            np.zeros((0, 2)), np.zeros(0, np.int64))  # fmt: skip
    assert np.isinf(result.ttc).all() and result.passed[0]
