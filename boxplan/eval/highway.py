"""Closed loop in highway-env against its reactive traffic.

The policy plans from the recorded past and the ego's current state (`driven_state`) every 0.1 s; our
LQR tracker turns the plan into acceleration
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
from dataclasses import dataclass, field

import numpy as np

from boxplan.eval.policies import Policy
from boxplan.kinematics import VehicleParams, rear_axle_from_center
from boxplan.kinematics.control import LQRTracker
from boxplan.planner import EgoState
from boxplan.scene.frames import transform_poses, world_from_pose
from boxplan.scene.highway_env_world import ACCELERATION_RANGE, STEP_S, HighwayWorld
from boxplan.scene.scenario import Scenario

HIGHWAY_VEHICLE = VehicleParams(
    width=2.0, front_length=5.0, rear_length=0.0, rear_axle_to_center=2.5, wheelbase=5.0, max_steering_angle=math.pi / 4
)
"""highway-env's ego as a rear-axle bicycle: 5 m x 2 m box, wheelbase 5 m, steering up to pi/4."""


@dataclass
class HighwayRun:
    """One episode. scene: everything recorded; plans: [S-1, T, 3] world-frame plans tracked;
    driven: [S, 3] the ego's (speed, accel, steering) at each of `steps` (`driven_state`; empty when
    no policy drove)."""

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
    driven: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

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
            return _result(world, "expert" if policy is None else policy.name, [], [], [], [], [], start, first)
        world.hand_over()
        plans, raws, statuses, seconds, driven = _drive(world, policy)
        return _result(world, policy.name, plans, raws, statuses, seconds, driven, start, first)
    finally:
        world.close()


def driven_state(world: HighwayWorld) -> EgoState:
    """The ego's EgoState now: highway-env moves its centre at `speed` along heading + beta, with
    beta = atan(tan(steering) / 2), so the speed along the heading (the rear axle's, 2.5 m behind) is
    speed cos(beta); the acceleration is the one its last step applied (after highway-env's speed
    clip), along the heading at the current steering; the steering is the angle it last drove with."""
    ego = world.ego
    steering = world.steering
    along = math.cos(math.atan(0.5 * math.tan(steering)))
    return EgoState(float(ego.speed) * along, float(ego.action["acceleration"]) * along, steering)


def _drive(world: HighwayWorld, policy: Policy) -> tuple[list, list, list, list, list]:
    """`policy` plans every step from the ego's state and the LQR tracker follows it until the episode
    ends; the steering starts where the expert left it. Returns the world-frame plans, raw plans,
    statuses, seconds and the driven states [3] at every step (the last one's included)."""
    tracker = LQRTracker(HIGHWAY_VEHICLE, STEP_S)
    limit = HIGHWAY_VEHICLE.max_steering_angle
    steering = float(np.clip(world.steering, -limit, limit))
    plans, raws, statuses, seconds, driven = [], [], [], [], []
    while not world.done:
        scene = world.scenario()
        k = scene.num_steps - 1
        now = driven_state(world)
        driven.append(now.as_array())
        out = policy.plan(scene, k, now)
        world_from_ego = world_from_pose(*scene.ego[k, :3])
        plan_world = transform_poses(world_from_ego, out.trajectory)
        plans.append(plan_world)
        raws.append(transform_poses(world_from_ego, out.raw))
        statuses.append(out.status)
        seconds.append(out.seconds)
        accel, rate = _controls(tracker, scene, plan_world, EgoState(now.speed, now.accel, steering))
        steering = float(np.clip(steering + rate * STEP_S, -limit, limit))
        world.step_controls(float(np.clip(accel, *ACCELERATION_RANGE)), steering)
    driven.append(driven_state(world).as_array())
    return plans, raws, statuses, seconds, driven


def _controls(tracker: LQRTracker, scene: Scenario, plan_world: np.ndarray, now: EgoState) -> np.ndarray:
    """The tracker's (accel, steering rate) from the rear axle in state `now` along `plan_world`."""
    k = scene.num_steps - 1
    current = rear_axle_from_center(scene.ego[k : k + 1, :3], HIGHWAY_VEHICLE)[0]
    reference = np.vstack([current[None], rear_axle_from_center(plan_world, HIGHWAY_VEHICLE)])
    state = np.array([*current, now.speed, now.steering, now.accel])
    return tracker.control(state, reference)


def _result(
    world: HighwayWorld, name: str, plans, raws, statuses, seconds, driven, start: float, first: int
) -> HighwayRun:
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
        driven=np.stack(driven) if driven else np.zeros((0, 3)),
    )
