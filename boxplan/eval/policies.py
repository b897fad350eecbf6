"""Ego policies for closed-loop runs: the learned planner (with or without the refiner) and the baselines
(log replay of the expert, constant velocity, an IDM lane follower). Each maps a scene at one step to a
[T, 3] plan of the ego's centre in the ego frame at that step. A simulator also hands every policy the
vehicle's current state (an EgoState); the learned planner starts from it, the baselines ignore it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from boxplan.eval.metrics.measured import measured_track
from boxplan.guard import objects_in_view
from boxplan.kinematics.control import extend_reference
from boxplan.planner import EgoState, Observation, Plan
from boxplan.scene.features import AgentRows
from boxplan.scene.frames import ego_from_world, transform_points, transform_poses, transform_vectors
from boxplan.scene.image_boxes import ClosedLoopTracks, rows_together
from boxplan.scene.scenario import MapType, Scenario


@dataclass
class PolicyOutput:
    """trajectory: [T, 3] to track; raw: [T, 3] before refinement (the same when there is none)."""

    trajectory: np.ndarray
    raw: np.ndarray
    status: str
    seconds: float = 0.0


class Policy(Protocol):
    name: str

    def plan(self, scene: Scenario, step: int, ego_state: EgoState | None = None) -> PolicyOutput:
        """Plan at `step` of `scene`, whose ego track holds the simulated past up to `step`;
        `ego_state` is the vehicle's state at `step` where the caller knows it (None in open loop)."""
        ...


class PlannerPolicy:
    """The learned planner through boxplan.planner.Planner (refined when it has a refiner).

    On tracked image boxes (`FeatureConfig.tracked`) the agents the planner reads come from one
    `ClosedLoopTracks` per run: its tracker is carried from step to step and fed only each step's new
    detections; a plan at a step that does not follow the last one (a new scenario, open loop) starts
    it again from the sample's history window, as the cache builds a sample.
    """

    def __init__(self, planner, name: str | None = None):
        self.planner = planner
        self.name = name or ("planner" if planner.refiner is not None else "planner-raw")
        f = planner.features
        self.tracks = ClosedLoopTracks(f.detector, f.tracker, f.noise_seed, f.sample.max_agents) if f.tracked else None
        self.speeds: list[float] = []  # the car's recent speeds (GuardConfig.resume_window)

    def plan(self, scene: Scenario, step: int, ego_state: EgoState | None = None) -> PolicyOutput:
        """The refiner starts from `ego_state` when given, else from the planner's estimate."""
        observation, agents = self.observe(scene, step)
        # The simulator tracks the plan from its own exact vehicle state: the planner's controls
        # would be thrown away. Its world's objects within the guard's view are what the stack sees.
        return self.output(self.planner.plan(observation, ego_state, controls=False, agents=agents,
                                             objects=objects_in_view(scene, step), resume=self.resume(ego_state)))

    def resume(self, ego_state: EgoState | None) -> float:
        """The fastest of the car's speeds over the guard's resume_window (0 without one), this step's
        included: what the guard may bring a plan it slowed back up to. Call it once per step: it records
        the speed."""
        guard = self.planner.guard
        if guard is None or guard.resume_window <= 0 or ego_state is None:
            return 0.0
        self.speeds.append(max(ego_state.speed, 0.0))
        del self.speeds[: max(0, len(self.speeds) - int(round(guard.resume_window / self.planner.dt)))]
        return max(self.speeds)

    def observe(self, scene: Scenario, step: int) -> tuple[Observation, AgentRows | None]:
        """What the planner is handed at `step`: the observation, and the agent rows of this run's
        tracker (None without one). Call it once per step: it steps the tracker."""
        observation: Observation = (scene, float(scene.timestamps[step]))
        if self.tracks is None:
            return observation, None
        sample = self.planner.sample(observation)
        return sample, self.tracks.rows(sample)

    @staticmethod
    def observe_many(
        policies: list[PlannerPolicy], scenes: list[Scenario], steps: list[int]
    ) -> list[tuple[Observation, AgentRows | None]]:
        """`policies[i].observe(scenes[i], steps[i])` for every run of a lockstep batch, the same
        observations and rows, with the t0 frames of the tracked runs that go on projected in one
        call (`scene.image_boxes.rows_together`)."""
        out: list[tuple[Observation, AgentRows | None]] = [
            ((scene, float(scene.timestamps[step])), None) for scene, step in zip(scenes, steps)
        ]
        tracked = [i for i, p in enumerate(policies) if p.tracks is not None]
        samples = [policies[i].planner.sample(out[i][0]) for i in tracked]
        rows = rows_together([policies[i].tracks for i in tracked], samples)  # type: ignore[misc]
        for i, sample, agents in zip(tracked, samples, rows):
            out[i] = (sample, agents)
        return out

    @staticmethod
    def output(plan: Plan) -> PolicyOutput:
        return PolicyOutput(plan.trajectory, plan.raw, plan.status, plan.timings.get("total", 0.0))


class ExpertPolicy:
    """Log replay: the logged ego future, seen from the simulated ego (nuPlan's log-future planner).

    measured True (closed loop): the logged poses are measured motion, and their jitter is filtered
    (`measured_track`) before the tracker follows them, so that the replayed expert drives what the
    human drove, not the noise of the localisation. False: the poses exactly as logged (open loop,
    where the expert's plan is the target itself).
    """

    name = "expert"

    def __init__(self, log: Scenario, horizon: int = 80, measured: bool = True):
        self.log = log
        self.horizon = horizon
        self.track = measured_track(log.ego, log.ego_valid, log.dt) if measured else log.ego

    def plan(self, scene: Scenario, step: int, ego_state: EgoState | None = None) -> PolicyOutput:
        """The log from step + 1 on; past the log's end it goes on at the last logged speed and yaw rate."""
        x, y, yaw = scene.ego[step, :3]
        logged = self.track[step : step + 1 + self.horizon, :3]
        logged = extend_reference(logged, self.horizon + 1 - len(logged))[1:]
        future = transform_poses(ego_from_world(x, y, yaw), logged)
        return PolicyOutput(future, future, "log")


class ConstantVelocityPolicy:
    """A straight line at constant velocity, the heading held.

    window_s None (closed loop, where the simulator's state is exact): straight ahead along the ego's
    heading at the current step's speed |(vx, vy)|.
    window_s > 0 (open loop on logs, `boxplan evaluate`): the velocity of the last `window_s` of the ego
    track, (position(t0) - position(t0 - window_s)) / window_s, along that displacement's direction; the
    current step's (vx, vy) where that stretch of track is not all valid.
    """

    name = "constant-velocity"

    def __init__(self, horizon: int = 80, dt: float = 0.1, window_s: float | None = None):
        if window_s is not None and not window_s > 0:
            raise ValueError(f"window_s: expected seconds > 0 or None, got {window_s!r}")
        self.horizon, self.dt, self.window_s = horizon, dt, window_s

    def velocity(self, scene: Scenario, step: int) -> np.ndarray:
        """[2] the ego's velocity at `step` in its own frame (x ahead)."""
        x, y, yaw = scene.ego[step, :3]
        if self.window_s is None:
            return np.array([float(np.hypot(*scene.ego[step, 3:5])), 0.0])
        first = step - max(1, int(round(self.window_s / scene.dt)))
        if first >= 0 and scene.ego_valid[first : step + 1].all():
            world = (scene.ego[step, :2] - scene.ego[first, :2]) / (scene.timestamps[step] - scene.timestamps[first])
        else:
            world = scene.ego[step, 3:5]
        return transform_vectors(ego_from_world(x, y, yaw), world)

    def plan(self, scene: Scenario, step: int, ego_state: EgoState | None = None) -> PolicyOutput:
        t = self.dt * np.arange(1, self.horizon + 1)
        plan = np.column_stack([np.outer(t, self.velocity(scene, step)), np.zeros_like(t)])
        return PolicyOutput(plan, plan, "ok")


@dataclass(frozen=True)
class IDMParams:
    """nuPlan's reactive-agent IDM: target 10 m/s, min gap 1 m, headway 1.5 s, accel 1, decel 2 m/s^2."""

    target_speed: float = 10.0
    min_gap: float = 1.0
    headway: float = 1.5
    max_accel: float = 1.0
    max_decel: float = 2.0
    exponent: float = 4.0


def idm_accel(speed: np.ndarray, gap: np.ndarray, lead_speed: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM acceleration for followers at `speed` behind leaders at `gap` metres moving at `lead_speed`
    (gap = inf: free road)."""
    closing = speed - lead_speed
    desired = p.min_gap + np.maximum(0.0, speed * p.headway + speed * closing / (2 * math.sqrt(p.max_accel * p.max_decel)))
    free = 1.0 - (np.maximum(speed, 0.0) / p.target_speed) ** p.exponent
    interaction = np.where(np.isfinite(gap), (desired / np.maximum(gap, 0.1)) ** 2, 0.0)
    return p.max_accel * (free - interaction)


class IDMPolicy:
    """An IDM lane follower: along the lane centre line nearest the ego, at the IDM speed behind the
    nearest agent on that path."""

    name = "idm"

    def __init__(self, horizon: int = 80, dt: float = 0.1, params: IDMParams = IDMParams(), lane_width: float = 3.5):
        self.horizon, self.dt, self.params, self.lane_width = horizon, dt, params, lane_width

    def plan(self, scene: Scenario, step: int, ego_state: EgoState | None = None) -> PolicyOutput:
        x, y, yaw = scene.ego[step, :3]
        e_from_w = ego_from_world(x, y, yaw)
        path = self._path(scene, e_from_w)
        speed = float(np.hypot(*scene.ego[step, 3:5]))
        gap, lead_speed = self._leader(scene, step, e_from_w, path)
        s, v = 0.0, speed
        stations = np.empty(self.horizon)
        for k in range(self.horizon):
            a = float(idm_accel(np.array(v), np.array(gap - s + lead_speed * k * self.dt), np.array(lead_speed), self.params))
            v = max(0.0, v + a * self.dt)
            s += v * self.dt
            stations[k] = s
        plan = _along(path, stations)
        return PolicyOutput(plan, plan, "ok")

    def _path(self, scene: Scenario, e_from_w: np.ndarray) -> np.ndarray:
        """The lane centre line ahead that best matches the ego's position and heading, in the ego frame,
        starting at the ego's projection onto it (a straight line ahead when there is none)."""
        best, best_cost = None, math.inf
        for f in scene.map_features:
            if f.type != MapType.LANE or len(f.polyline) < 2:
                continue
            local = transform_points(e_from_w, f.polyline)
            seg = np.diff(local, axis=0)
            length2 = np.maximum((seg**2).sum(-1), 1e-12)
            u = np.clip(-(local[:-1] * seg).sum(-1) / length2, 0.0, 1.0)  # projection of the origin
            foot = local[:-1] + seg * u[:, None]
            d = np.hypot(foot[:, 0], foot[:, 1])
            i = int(np.argmin(d))
            heading = math.atan2(seg[i, 1], seg[i, 0])
            cost = d[i] + 5.0 * abs(heading)
            if abs(heading) < math.pi / 3 and d[i] < self.lane_width and cost < best_cost:
                best, best_cost = np.vstack([foot[i], local[i + 1 :]]), cost
        if best is None:
            return np.column_stack([np.linspace(0, 200, 50), np.zeros(50)])
        return best

    def _leader(self, scene: Scenario, step: int, e_from_w: np.ndarray, path: np.ndarray) -> tuple[float, float]:
        """(gap in m, speed) of the nearest valid agent ahead on the path, or (inf, 0)."""
        valid = scene.agents_valid[:, step]
        if not valid.any():
            return math.inf, 0.0
        pos = transform_points(e_from_w, scene.agents[valid, step, :2])
        seg = np.diff(path, axis=0)
        s_nodes = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        d = np.hypot(pos[:, None, 0] - path[None, :, 0], pos[:, None, 1] - path[None, :, 1])
        nearest = np.argmin(d, axis=1)
        on_path = (d[np.arange(len(pos)), nearest] < self.lane_width / 2) & (s_nodes[nearest] > 0.5)
        if not on_path.any():
            return math.inf, 0.0
        k = int(np.argmin(np.where(on_path, s_nodes[nearest], np.inf)))
        half = 0.5 * (scene.agents_size[valid][k, 0] + scene.ego_size[0])
        speed = float(np.hypot(*scene.agents[valid][k, step, 3:5]))
        return float(s_nodes[nearest[k]] - half), speed


def _along(path: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """Poses [S, 3] at arc lengths `stations` along `path` [P, 2] (extended straight past its end)."""
    seg = np.diff(path, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    keep = length > 1e-6
    seg, length = seg[keep], length[keep]
    if len(seg) == 0:
        return np.column_stack([stations, np.zeros_like(stations), np.zeros_like(stations)])
    s_nodes = np.concatenate([[0.0], np.cumsum(length)])
    i = np.clip(np.searchsorted(s_nodes, stations, side="right") - 1, 0, len(seg) - 1)
    frac = (stations - s_nodes[i]) / length[i]
    start = path[:-1][keep]
    xy = start[i] + seg[i] * frac[:, None]
    yaw = np.arctan2(seg[i, 1], seg[i, 0])
    return np.column_stack([xy, yaw])
