"""highway-env closed loop: the expert's warm-up, the hand-over to the policy, what the metrics count."""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from boxplan.eval.highway import run_highway
from boxplan.eval.policies import ConstantVelocityPolicy, IDMPolicy
from boxplan.eval.runner import highway_row
from boxplan.scene.highway_env_world import HighwayWorld
from boxplan.scene.scenario import Scenario

DT = 0.1
WARMUP_STEPS = 20  # run_highway's default 2 s
SEED = 7  # a roundabout-v0 episode whose expert steers into the ring during the warm-up


def expert_recording(env_name: str, seed: int, duration_s: float) -> Scenario:
    """highway-env's expert alone from the reset, the way the training data are recorded."""
    world = HighwayWorld(env_name, expert=True, duration_s=duration_s)
    try:
        world.reset(seed)
        world.run_expert()
        return world.scenario()
    finally:
        world.close()


def assert_same_until(a: Scenario, b: Scenario, step: int) -> None:
    """Ego and agents identical at steps 0..step."""
    np.testing.assert_array_equal(a.ego[: step + 1], b.ego[: step + 1])
    assert a.agent_ids == b.agent_ids
    np.testing.assert_array_equal(a.agents_valid[:, : step + 1], b.agents_valid[:, : step + 1])
    np.testing.assert_array_equal(a.agents[:, : step + 1], b.agents[:, : step + 1])


@pytest.mark.parametrize("env_name", ["roundabout-v0", "merge-v0"])
def test_every_policy_takes_over_from_the_same_expert_warm_up(env_name: str) -> None:
    runs = [
        run_highway(env_name, policy, SEED, duration_s=1.0)
        for policy in (ConstantVelocityPolicy(), IDMPolicy(), None)
    ]
    for run in runs:
        assert run.first_step == WARMUP_STEPS
    for run in runs[1:]:
        assert_same_until(runs[0].scene, run.scene, WARMUP_STEPS)
    # The policies did drive afterwards: constant velocity leaves the expert's track.
    cv, expert = runs[0].scene, runs[2].scene
    after = min(cv.num_steps, expert.num_steps)
    assert np.abs(cv.ego[WARMUP_STEPS + 1 : after, :3] - expert.ego[WARMUP_STEPS + 1 : after, :3]).max() > 0.1


def test_the_warm_up_is_the_experts_own_driving_not_a_straight_line() -> None:
    recording = expert_recording("roundabout-v0", SEED, duration_s=3.0)
    run = run_highway("roundabout-v0", ConstantVelocityPolicy(), SEED, duration_s=1.0)
    assert_same_until(recording, run.scene, WARMUP_STEPS)
    warmup = run.scene.ego[: WARMUP_STEPS + 1]
    # The expert steers towards the ring: a straight, constant-speed warm-up would keep its heading.
    assert abs(warmup[-1, 2] - warmup[0, 2]) > 0.1
    straight = warmup[0, :2] + np.outer(np.arange(WARMUP_STEPS + 1) * DT, warmup[0, 3:5])
    assert np.linalg.norm(warmup[-1, :2] - straight[-1]) > 0.5


def test_the_expert_keeps_driving_after_the_warm_up_and_counts_from_the_take_over() -> None:
    run = run_highway("merge-v0", None, SEED, duration_s=1.5)
    recording = expert_recording("merge-v0", SEED, duration_s=3.5)
    assert run.end_reason == "duration" and run.scene.num_steps == WARMUP_STEPS + 16
    assert_same_until(recording, run.scene, run.scene.num_steps - 1)
    row = highway_row(run)
    assert row["duration_s"] == pytest.approx(1.5)
    driven = run.scene.ego[WARMUP_STEPS:, :2]
    assert row["progress_m"] == pytest.approx(float(np.linalg.norm(np.diff(driven, axis=0), axis=1).sum()))
    assert len(run.steps) == 16


def test_policy_runs_plan_from_every_step_after_the_take_over() -> None:
    run = run_highway("merge-v0", ConstantVelocityPolicy(), SEED, duration_s=1.0)
    assert len(run.steps) == 11 and len(run.plans) == 10
    # The first plan starts at the take-over pose, straight ahead along its heading.
    x, y, yaw = run.scene.ego[WARMUP_STEPS, :3]
    heading = run.plans[0, :, :2] - np.array([x, y])
    np.testing.assert_allclose(np.arctan2(heading[:, 1], heading[:, 0]), yaw, atol=1e-9)
    assert highway_row(run)["duration_s"] == pytest.approx(1.0)


def test_an_episode_that_ends_in_the_warm_up_ends_alike_for_every_policy() -> None:
    # roundabout-v0 seed 3: highway-env's expert crashes 2.5 s in, inside a 3 s warm-up.
    runs = [
        run_highway("roundabout-v0", p, 3, duration_s=1.0, warmup_s=3.0)
        for p in (ConstantVelocityPolicy(), None)
    ]
    recording = expert_recording("roundabout-v0", 3, duration_s=4.0)
    assert recording.metadata["end_reason"] == "crash"
    for run in runs:
        assert run.crashed and len(run.plans) == 0
        assert run.first_step == recording.num_steps - 1 and len(run.steps) == 1
        assert_same_until(recording, run.scene, recording.num_steps - 1)


def test_hand_over_puts_a_plain_vehicle_where_the_expert_was() -> None:
    world = HighwayWorld("roundabout-v0", expert=True, duration_s=3.0)
    try:
        world.reset(SEED)
        for _ in range(10):
            world.step()
        expert = world.ego
        index = world.env.road.vehicles.index(expert)
        steering = world.steering
        assert steering != 0.0  # the expert is steering into the ring
        ego = world.hand_over()
        assert type(ego) is not IDMVehicle and ego is world.ego
        assert world.env.road.vehicles[index] is ego and expert not in world.env.road.vehicles
        np.testing.assert_array_equal(ego.position, expert.position)
        assert (ego.heading, ego.speed, world.steering) == (expert.heading, expert.speed, steering)
        with pytest.raises(ValueError, match="action"):
            world.step()
        with pytest.raises(RuntimeError, match="expert"):
            world.hand_over()
        before = world.scenario().ego[-1]
        world.step_controls(0.0, 0.0)  # straight on at constant speed: the bicycle with no slip
        after = world.scenario()
        speed = math.hypot(*before[3:5])
        np.testing.assert_allclose(
            after.ego[-1, :2], before[:2] + speed * DT * np.array([math.cos(before[2]), math.sin(before[2])])
        )
        assert after.metadata["expert_until_step"] == 10
        world.reset(SEED)  # a reset gives the ego back to the expert
        assert world.expert and world.handed_over_at is None
        world.step()
    finally:
        world.close()


def test_a_world_made_for_external_control_has_nothing_to_hand_over() -> None:
    world = HighwayWorld("merge-v0", duration_s=1.0)
    try:
        world.reset(SEED)
        with pytest.raises(RuntimeError, match="not driven by the expert"):
            world.hand_over()
    finally:
        world.close()


class RecordingStraight:
    """Straight ahead at 1 m/s^2 more than the handed speed; records the states it is handed."""

    name = "recording-straight"

    def __init__(self):
        self.states = []

    def plan(self, scene, step, ego_state=None):
        from boxplan.eval.policies import PolicyOutput

        self.states.append(ego_state)
        t = DT * np.arange(1, 81)
        plan = np.column_stack([ego_state.speed * t + 0.5 * t**2, np.zeros(80), np.zeros(80)])
        return PolicyOutput(plan, plan, "ok")


def test_the_policy_is_handed_the_controlled_vehicles_state() -> None:
    policy = RecordingStraight()
    run = run_highway("roundabout-v0", policy, SEED, duration_s=1.5)
    handed = np.array([s.as_array() for s in policy.states])  # [P, 3] speed, accel, steering
    assert len(handed) == len(run.plans) and run.driven.shape == (len(run.steps), 3)
    np.testing.assert_allclose(run.driven[:-1], handed)
    # highway-env's bicycle, read back from the recorded track: its centre moves at `speed` along
    # heading + beta, beta = atan(tan(steering) / 2), turning at speed sin(beta) / 2.5 m per second;
    # the handed speed and acceleration are their components along the heading.
    ego = run.scene.ego[run.first_step - 1 :]  # from the expert's last step before the take-over
    speed = np.hypot(ego[:, 3], ego[:, 4])
    along = np.cos(np.arctan(0.5 * np.tan(handed[:, 2])))
    np.testing.assert_allclose(handed[:, 0], speed[1:-1] * along, atol=1e-9)
    np.testing.assert_allclose(handed[:, 1], np.diff(speed[:-1]) / DT * along, atol=1e-9)
    # the step from k to k + 1 drove with the steering handed at k + 1
    yaw_step = np.diff(np.unwrap(ego[1:, 2]))[:-1]
    beta = np.arctan(0.5 * np.tan(handed[1:, 2]))
    np.testing.assert_allclose(yaw_step, speed[1:-2] * np.sin(beta) / 2.5 * DT, atol=1e-9)
    assert np.abs(handed[:, 2]).max() > 0.01  # the take-over is in a turn: the check sees the steering
