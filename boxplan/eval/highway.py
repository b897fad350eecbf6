"""Closed loop in highway-env against its reactive traffic.

The policy plans from the recorded past every 0.1 s; our LQR tracker turns the plan into acceleration
and steering rate for highway-env's vehicle, whose kinematic bicycle is referenced at the box centre
with the 5 m length as wheelbase (so its rear axle sits 2.5 m behind the centre); the steering angle is
integrated from the rate and sent through highway-env's continuous action. The `expert` policy is
highway-env's own IDM + MOBIL vehicle.

Every episode starts with the same warm-up driven by that expert, whatever the policy: all policies,
the expert included, take over from the same state with the same history.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from boxplan.eval.policies import Policy
from boxplan.kinematics import VehicleParams, rear_axle_from_center
from boxplan.kinematics.control import LQRTracker
from boxplan.scene.frames import transform_poses, world_from_pose
from boxplan.scene.highway_env_world import ACCELERATION_RANGE, STEP_S, HighwayWorld
from boxplan.scene.scenario import Scenario

HIGHWAY_VEHICLE = VehicleParams(
    width=2.0, front_length=5.0, rear_length=0.0, rear_axle_to_center=2.5, wheelbase=5.0, max_steering_angle=math.pi / 4
)
"""highway-env's ego as a rear-axle bicycle: 5 m x 2 m box, wheelbase 5 m, steering up to pi/4."""


@dataclass
class HighwayRun:
    """One episode. scene: everything recorded; plans: [S, T, 3] world-frame plans tracked."""

    scenario_id: str
    policy: str
    scene: Scenario
    end_reason: str
    crashed: bool
    off_road: bool
    plans: np.ndarray
    raw: np.ndarray
    statuses: list[str]
    plan_seconds: np.ndarray
    wall_seconds: float
    first_step: int = 0
    """The step the policy took over (after the warm-up)."""

    @property
    def steps(self) -> np.ndarray:
        """The steps the policy drove from, and the last one."""
        return np.arange(self.first_step, self.scene.num_steps)


def run_highway(
    env_name: str, policy: Policy | None, seed: int, duration_s: float = 15.0, warmup_s: float = 2.0
) -> HighwayRun:
    """One episode of `env_name` (reset with `seed`); `policy=None` lets highway-env's expert drive.

    highway-env's expert (IDM + MOBIL) drives the first `warmup_s` of every episode, so the policy
    starts, as in nuPlan, with a history to plan from (planners are trained on samples with 2 s of
    history), and every policy starts from the same state and history; then the policy, or the
    expert itself, drives for `duration_s`. `first_step` is the take-over step. An episode that ends
    during the warm-up ends alike for every policy, with nothing driven by it."""
    start = time.perf_counter()
    warmup = int(round(warmup_s / STEP_S))
    world = HighwayWorld(env_name, expert=True, duration_s=duration_s + warmup * STEP_S)
    try:
        world.reset(seed)
        while not world.done and world.steps < warmup:
            world.step()
        first = world.steps
        if policy is None or world.done:
            world.run_expert()  # the expert keeps driving; nothing is left if the warm-up ended it
            return _result(world, "expert" if policy is None else policy.name, [], [], [], [], start, first)
        world.hand_over()
        plans, raws, statuses, seconds = _drive(world, policy)
        return _result(world, policy.name, plans, raws, statuses, seconds, start, first)
    finally:
        world.close()


def _drive(world: HighwayWorld, policy: Policy) -> tuple[list, list, list, list]:
    """`policy` plans every step and the LQR tracker follows it until the episode ends; the steering
    starts where the expert left it. Returns the world-frame plans, raw plans, statuses and seconds."""
    tracker = LQRTracker(HIGHWAY_VEHICLE, STEP_S)
    limit = HIGHWAY_VEHICLE.max_steering_angle
    steering = float(np.clip(world.steering, -limit, limit))
    plans, raws, statuses, seconds = [], [], [], []
    while not world.done:
        scene = world.scenario()
        k = scene.num_steps - 1
        out = policy.plan(scene, k)
        world_from_ego = world_from_pose(*scene.ego[k, :3])
        plan_world = transform_poses(world_from_ego, out.trajectory)
        plans.append(plan_world)
        raws.append(transform_poses(world_from_ego, out.raw))
        statuses.append(out.status)
        seconds.append(out.seconds)
        accel, rate = _controls(tracker, scene, plan_world, steering)
        steering = float(np.clip(steering + rate * STEP_S, -limit, limit))
        world.step_controls(float(np.clip(accel, *ACCELERATION_RANGE)), steering)
    return plans, raws, statuses, seconds


def _controls(tracker: LQRTracker, scene: Scenario, plan_world: np.ndarray, steering: float) -> np.ndarray:
    k = scene.num_steps - 1
    current = rear_axle_from_center(scene.ego[k : k + 1, :3], HIGHWAY_VEHICLE)[0]
    reference = np.vstack([current[None], rear_axle_from_center(plan_world, HIGHWAY_VEHICLE)])
    speed = float(np.hypot(*scene.ego[k, 3:5]))
    accel = 0.0
    if k > 0:
        accel = (speed - float(np.hypot(*scene.ego[k - 1, 3:5]))) / scene.dt
    state = np.array([*current, speed, steering, accel])
    return tracker.control(state, reference)


def _result(world: HighwayWorld, name: str, plans, raws, statuses, seconds, start: float, first: int) -> HighwayRun:
    scene = world.scenario()
    return HighwayRun(
        scenario_id=scene.scenario_id,
        policy=name,
        scene=scene,
        end_reason=str(world.end_reason),
        crashed=world.end_reason == "crash",
        off_road=world.end_reason == "off_road",
        plans=np.stack(plans) if plans else np.zeros((0, 0, 3)),
        raw=np.stack(raws) if raws else np.zeros((0, 0, 3)),
        statuses=list(statuses),
        plan_seconds=np.asarray(seconds, dtype=np.float64),
        wall_seconds=time.perf_counter() - start,
        first_step=min(first, scene.num_steps - 1),
    )
