"""Closed-loop log replay (nuPlan's non-reactive setting, optionally reactive).

Every 0.1 s the policy plans from the simulated past and the vehicle's current state (the bicycle's
speed, acceleration and steering, an EgoState); the plan (ego-frame centre poses) goes to the rear
axle, the LQR tracker turns it into (acceleration, steering rate), and the kinematic bicycle model with
nuPlan's actuator lags moves the ego one step. Agents are replayed from the log, or, in the reactive
setting, vehicles follow their logged paths at IDM speeds. A log must be sampled at the simulation's
step (`check_sample_rate`): the policies read the log step by step as the simulated clock.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from boxplan.eval.policies import IDMParams, Policy, PolicyOutput, idm_accel
from boxplan.kinematics import (
    VehicleParams,
    center_from_rear_axle,
    rear_axle_from_center,
    steering_from_yaw_rate,
)
from boxplan.kinematics.bicycle import ACCEL, SPEED, STEER
from boxplan.kinematics.bicycle import step as bicycle_step
from boxplan.kinematics.control import LQRTracker
from boxplan.planner import EgoState
from boxplan.scene.frames import transform_poses, world_from_pose
from boxplan.scene.scenario import STATIC_AGENT_TYPES, AgentType, Scenario, ScenarioError


@dataclass(frozen=True)
class SimConfig:
    duration_s: float = 15.0
    """Simulated time (shorter when the log ends first)."""
    start_s: float = 2.0
    """When the ego takes over: the history before it is the log's."""
    dt: float = 0.1
    reactive: bool = False
    tracker: str = "lqr"
    """'lqr' (two-stage controller) or 'perfect' (the ego moves to the plan's first pose)."""
    lags: bool = True


RATE_TOLERANCE = 0.05
"""A log step may differ from the simulation's step by this share of it (logged clocks jitter)."""


def check_sample_rate(log: Scenario, dt: float) -> None:
    """Refuse a log whose steps are not `dt`: replayed at `dt` per step, a 2 Hz log's future would
    come five times too fast for every policy, the expert included."""
    steps = np.diff(log.timestamps)
    if len(steps) == 0 or np.all(np.abs(steps - dt) <= RATE_TOLERANCE * dt):
        return
    median, low, high = float(np.median(steps)), float(steps.min()), float(steps.max())
    spread = f"{median:.3g} s" if high - low <= RATE_TOLERANCE * dt else f"{low:.3g} to {high:.3g} s"
    raise ScenarioError(
        f"scenario {log.scenario_id!r} (from {log.source}): logged at {1.0 / median:.3g} Hz (steps of {spread}), "
        f"but closed-loop simulation steps at {1.0 / dt:.3g} Hz ({dt:g} s); resample the log to {dt:g} s steps"
    )


@dataclass
class Rollout:
    """A closed-loop run. ego: [S, 5] (x, y, yaw, vx, vy) centre in the world at each simulated step,
    driven: [S, 3] the bicycle's (speed m/s, accel m/s^2, steering rad) at each step (`driven_state`),
    steps: [S] indices into the log, plans: [S-1, T, 3] world-frame plans tracked, raw: [S-1, T, 3]."""

    scenario_id: str
    policy: str
    steps: np.ndarray
    ego: np.ndarray
    driven: np.ndarray
    plans: np.ndarray
    raw: np.ndarray
    statuses: list[str]
    plan_seconds: np.ndarray
    scene: Scenario
    wall_seconds: float


def simulate(log: Scenario, policy: Policy, config: SimConfig = SimConfig(), params: VehicleParams = VehicleParams()) -> Rollout:
    """Run `policy` closed loop on `log` from `config.start_s` for `config.duration_s`.

    Raises ScenarioError for a log not sampled at `config.dt` or too short to simulate."""
    run = LogReplay(log, config, params)
    while not run.done:
        run.advance(policy.plan(run.scene, run.step, run.now))
    return run.rollout(policy.name)


class LogReplay:
    """One closed-loop log replay, a step at a time, so that several can be stepped together (their
    plans made in one batch, `boxplan.eval.lockstep`): at `step`, the policy plans on `scene` from the
    vehicle state `now`, and `advance` drives that plan for one step.

    Raises ScenarioError for a log not sampled at `config.dt` or too short to simulate."""

    def __init__(self, log: Scenario, config: SimConfig = SimConfig(), params: VehicleParams = VehicleParams()):
        check_sample_rate(log, config.dt)
        too_short = log.timestamps[-1] - log.timestamps[0] <= config.start_s
        start = 0 if too_short else log.index_at(log.timestamps[0] + config.start_s)
        stop = min(log.num_steps - 1, start + int(round(config.duration_s / config.dt)))
        if too_short or stop <= start or not log.ego_valid[start]:
            raise ScenarioError(f"scenario {log.scenario_id!r}: too short for closed loop from {config.start_s} s")
        self.wall = time.perf_counter()
        self.log, self.config, self.params = log, config, params
        self.start, self.stop, self.step = start, stop, start
        self.ego = _filled_ego(log)
        valid = log.ego_valid.copy()
        valid[start + 1 :] = False
        self.scene = log.with_tracks(ego=self.ego, ego_valid=valid)
        self.agents = _ReactiveAgents(log, start) if config.reactive else None
        self.tracker = LQRTracker(params, config.dt)
        self.state = _initial_state(log, start, params)
        self.plans: list[np.ndarray] = []
        self.raws: list[np.ndarray] = []
        self.statuses: list[str] = []
        self.seconds: list[float] = []
        self.driven: list[np.ndarray] = []
        self.now = driven_state(self.state)

    @property
    def done(self) -> bool:
        return self.step >= self.stop

    def advance(self, out: PolicyOutput) -> None:
        """Track `out` (planned at `step` from `now`) for one step; the scene then holds the next step."""
        k, ego, config, params = self.step, self.ego, self.config, self.params
        self.driven.append(self.now.as_array())
        world_from_ego = world_from_pose(*ego[k, :3])
        plan_world = transform_poses(world_from_ego, out.trajectory)
        self.plans.append(plan_world)
        self.raws.append(transform_poses(world_from_ego, out.raw))
        self.statuses.append(out.status)
        self.seconds.append(out.seconds)
        self.state = _advance(self.state, plan_world, self.tracker, config, params)
        centre = center_from_rear_axle(self.state[None, :3], params)[0]
        speed = self.state[3]
        ego[k + 1] = [centre[0], centre[1], centre[2], speed * math.cos(centre[2]), speed * math.sin(centre[2])]
        valid = self.scene.ego_valid.copy()
        valid[k + 1] = True
        new_agents, new_valid = self.scene.agents, self.scene.agents_valid
        if self.agents is not None:
            new_agents, new_valid = self.agents.step(k, ego[k + 1], config.dt)
        # Checked once in `rollout`: the planner refuses non-finite features by name anyway.
        self.scene = self.scene.with_tracks(
            validate=False, ego=ego.copy(), ego_valid=valid, agents=new_agents, agents_valid=new_valid
        )
        self.step = k + 1
        self.now = driven_state(self.state)

    def rollout(self, policy: str) -> Rollout:
        """The finished run (`done`)."""
        self.scene.validate_tracks()
        steps = np.arange(self.start, self.stop + 1)
        return Rollout(
            scenario_id=self.log.scenario_id,
            policy=policy,
            steps=steps,
            ego=self.ego[steps],
            driven=np.stack([*self.driven, self.now.as_array()]),
            plans=np.stack(self.plans),
            raw=np.stack(self.raws),
            statuses=self.statuses,
            plan_seconds=np.array(self.seconds),
            scene=self.scene,
            wall_seconds=time.perf_counter() - self.wall,
        )


def _filled_ego(log: Scenario) -> np.ndarray:
    ego = log.ego.copy()
    ego[~log.ego_valid] = 0.0
    return ego


def driven_state(state: np.ndarray) -> EgoState:
    """The EgoState of a rear-axle bicycle state [6] (x, y, yaw, speed, steering, accel): its speed is
    along the heading (the same at the rear axle and the centre), its accel the one applied over the
    last step (after the actuator lag)."""
    return EgoState(speed=float(state[SPEED]), accel=float(state[ACCEL]), steering=float(state[STEER]))


def _initial_state(log: Scenario, k: int, params: VehicleParams) -> np.ndarray:
    """Rear-axle bicycle state (x, y, yaw, speed, steering, accel) from the log at step k."""
    rear = rear_axle_from_center(log.ego[max(k - 1, 0) : k + 2, :3], params)
    speed = float(np.hypot(*log.ego[k, 3:5]))
    yaw_rate = 0.0
    if len(rear) == 3:
        dyaw = math.remainder(rear[2, 2] - rear[0, 2], 2 * math.pi)
        yaw_rate = dyaw / (2 * log.dt)
    steering = float(steering_from_yaw_rate(yaw_rate, speed, params.wheelbase, speed_eps=0.0)) if speed > 0.5 else 0.0
    current = rear_axle_from_center(log.ego[k : k + 1, :3], params)[0]
    return np.array([current[0], current[1], current[2], speed, steering, 0.0])


def _advance(state: np.ndarray, plan_world: np.ndarray, tracker: LQRTracker, config: SimConfig, params: VehicleParams) -> np.ndarray:
    """The bicycle state one step later, tracking `plan_world` [T, 3] (centre poses from the next step)."""
    reference = rear_axle_from_center(plan_world, params)
    if config.tracker == "perfect":
        nxt = reference[0]
        speed = math.hypot(nxt[0] - state[0], nxt[1] - state[1]) / config.dt
        return np.array([nxt[0], nxt[1], nxt[2], speed, state[4], (speed - state[3]) / config.dt])
    reference = np.vstack([state[None, :3], reference])
    control = tracker.control(state, reference)
    return bicycle_step(state, control, config.dt, params, lags=config.lags)


class _ReactiveAgents:
    """Vehicles follow their logged paths at IDM speeds (ego and other vehicles ahead as leaders);
    everything else is replayed from the log."""

    def __init__(self, log: Scenario, start: int, params: IDMParams = IDMParams()):
        self.log, self.params = log, params
        self.agents = log.agents.copy()
        self.valid = log.agents_valid.copy()
        vehicle_types = {AgentType.CAR, AgentType.TRUCK, AgentType.BUS, AgentType.TRAILER, AgentType.CONSTRUCTION_VEHICLE}
        self.reactive = np.array([t in vehicle_types for t in log.agents_type]) & log.agents_valid[:, start]
        self.reactive &= np.array([t not in STATIC_AGENT_TYPES for t in log.agents_type])
        self.paths = [self._path(i) for i in range(log.num_agents)]
        self.s = np.zeros(log.num_agents)
        self.v = np.hypot(log.agents[:, start, 3], log.agents[:, start, 4])
        for i in np.nonzero(self.reactive)[0]:
            self.s[i] = self._station(i, log.agents[i, start, :2])

    def _path(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pts = self.log.agents[i, self.log.agents_valid[i], :2]
        if len(pts) < 2:
            return pts, np.zeros(len(pts))
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 0.05])
        pts = pts[keep]
        return pts, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])

    def _station(self, i: int, xy: np.ndarray) -> float:
        pts, s = self.paths[i]
        return float(s[np.argmin(np.hypot(*(pts - xy).T))]) if len(pts) else 0.0

    def step(self, k: int, ego: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        idx = np.nonzero(self.reactive)[0]
        if len(idx) == 0:
            return self.agents, self.valid
        pos = self.agents[idx, k, :2]
        heading = np.stack([np.cos(self.agents[idx, k, 2]), np.sin(self.agents[idx, k, 2])], -1)
        others = np.vstack([pos, ego[None, :2]])
        other_v = np.concatenate([self.v[idx], [math.hypot(ego[3], ego[4])]])
        rel = others[None, :, :] - pos[:, None, :]
        ahead = np.einsum("nmk,nk->nm", rel, heading)
        lateral = np.abs(rel[..., 0] * heading[:, None, 1] - rel[..., 1] * heading[:, None, 0])
        in_lane = (ahead > 0.1) & (lateral < 1.75)
        gap = np.where(in_lane, ahead - 5.0, np.inf).min(axis=1)
        lead = np.where(in_lane, ahead, np.inf).argmin(axis=1)
        a = idm_accel(self.v[idx], gap, other_v[lead], self.params)
        self.v[idx] = np.maximum(0.0, self.v[idx] + a * dt)
        self.s[idx] += self.v[idx] * dt
        for i in idx:
            pts, s = self.paths[i]
            if len(pts) < 2:
                continue
            x = np.interp(self.s[i], s, pts[:, 0])
            y = np.interp(self.s[i], s, pts[:, 1])
            seg = min(np.searchsorted(s, self.s[i]), len(s) - 1)
            yaw = math.atan2(pts[seg, 1] - pts[seg - 1, 1], pts[seg, 0] - pts[seg - 1, 0]) if seg > 0 else self.agents[i, k, 2]
            self.agents[i, k + 1] = [x, y, yaw, self.v[i] * math.cos(yaw), self.v[i] * math.sin(yaw)]
            self.valid[i, k + 1] = True
        return self.agents, self.valid
