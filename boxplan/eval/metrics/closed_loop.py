"""Every closed-loop metric of B ego trajectories in one scene, sharing the work between them, and the CLS.

The speed comes once from `boxplan.kinematics.trajectory_derivatives`; the lane of every centre pose,
the corners and the in-lane test are computed once and passed to the metrics that use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import agents_batch, check_dt, poses_batch, series_batch
from boxplan.eval.metrics.collisions import CollisionResult, no_ego_at_fault_collisions
from boxplan.eval.metrics.comfort import MIN_STEPS, ComfortResult, comfort_from_signals
from boxplan.eval.metrics.direction import DirectionResult, driving_direction_compliance
from boxplan.eval.metrics.drivable import DrivableResult, drivable_area_compliance
from boxplan.eval.metrics.feasibility import FeasibilityResult, feasibility_from_derivatives
from boxplan.eval.metrics.geometry import box_corners
from boxplan.eval.metrics.map import MetricMap
from boxplan.eval.metrics.progress import ProgressResult, ego_progress_along_expert_route
from boxplan.eval.metrics.score import closed_loop_score
from boxplan.eval.metrics.speed_limit import SpeedLimitResult, speed_limit_compliance
from boxplan.eval.metrics.ttc import TTCResult, time_to_collision_within_bound
from boxplan.kinematics import Limits, VehicleParams, rear_axle_from_center, trajectory_derivatives
from boxplan.scene.scenario import Scenario

MULTIPLIER_SCORES = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress", "driving_direction_compliance",
)  # fmt: skip
"""The multiplier metrics among `ClosedLoopMetrics.scores()` (any of them 0 makes the score 0)."""


@dataclass
class ClosedLoopMetrics:
    """All closed-loop metrics for B trajectories; `score` [B] is the CLS of each."""

    comfort: ComfortResult
    feasibility: FeasibilityResult
    collisions: CollisionResult
    ttc: TTCResult
    drivable: DrivableResult
    direction: DirectionResult
    progress: ProgressResult
    speed_limit: SpeedLimitResult
    ego_in_lane: np.ndarray
    score: np.ndarray

    def scores(self) -> dict[str, np.ndarray]:
        """Metric name -> [B] score, in nuPlan's names (plus the CLS and our feasibility)."""
        return {
            "no_ego_at_fault_collisions": self.collisions.score,
            "drivable_area_compliance": self.drivable.score,
            "ego_is_making_progress": self.progress.making_progress_score,
            "driving_direction_compliance": self.direction.score,
            "ego_progress_along_expert_route": self.progress.ratio,
            "time_to_collision_within_bound": self.ttc.score,
            "speed_limit_compliance": self.speed_limit.score,
            "ego_is_comfortable": self.comfort.score,
            "kinematic_feasibility": self.feasibility.score,
            "score": self.score,
        }


def evaluate_closed_loop(
    ego_poses: np.ndarray,
    dt: float,
    agents: np.ndarray,
    agents_valid: np.ndarray,
    agents_size: np.ndarray,
    agents_type: np.ndarray,
    scene_map: MetricMap,
    expert_poses: np.ndarray,
    *,
    start: np.ndarray | None = None,
    ego_speed: np.ndarray | None = None,
    params: VehicleParams | None = None,
    limits: Limits | None = None,
) -> ClosedLoopMetrics:
    """All metrics and the CLS.

    ego_poses: [B, T, 3] ego centre poses at step dt (or [T, 3]), T >= 4; agents: [N, T, 5] or
    [B, N, T, 5] with agents_valid [N, T] or [B, N, T], agents_size [N, 2], agents_type [N];
    scene_map: the scene's lanes and drivable area; expert_poses: [T', 3] or [B, T', 3] the logged ego
    (for the route and its progress). start: optional [B, 5] (x, y, yaw, speed, lon_accel) one step
    before the first pose; ego_speed: optional [B, T] (a simulator's own speeds) instead of the
    speed derived from the poses, for collisions, TTC and speed limits (comfort and feasibility
    always differentiate the poses; call `comfort_from_signals` for a simulator's accelerations).
    """
    dt = check_dt(dt)
    poses = poses_batch(ego_poses, "ego_poses", MIN_STEPS)
    b, t = poses.shape[:2]
    agents_batch(b, t, agents, agents_valid, agents_size, agents_type)  # fail early on bad tracks
    params, limits = params or VehicleParams(), limits or Limits()
    d = trajectory_derivatives(poses, dt, params.wheelbase, start=None if start is None else np.asarray(start, float))
    speed = d.speed if ego_speed is None else np.array(series_batch(ego_speed, (b, t), "ego_speed"))
    corners = box_corners(poses, params.length, params.width)  # [B, T, 4, 2]
    in_lane = scene_map.in_lane(corners)
    in_crossing = scene_map.in_intersection(rear_axle_from_center(poses, params)[..., :2])
    lane, station, _ = scene_map.nearest_lane(poses[..., :2], poses[..., 2])
    tracks = (agents, agents_valid, agents_size, agents_type)

    collisions = no_ego_at_fault_collisions(poses, dt, *tracks, ego_speed=speed, ego_in_lane=in_lane, params=params)
    ttc = time_to_collision_within_bound(
        poses, dt, *tracks, collisions=collisions, ego_speed=speed, ego_in_lane=in_lane,
        ego_in_intersection=in_crossing, params=params,
    )  # fmt: skip
    comfort = comfort_from_signals(d.accel_lon, d.accel_lat, poses[..., 2], dt, limits)
    feasibility = feasibility_from_derivatives(d, params, limits)
    drivable = drivable_area_compliance(poses, scene_map, params=params, corners=corners)
    direction = driving_direction_compliance(poses, dt, scene_map, lanes=(lane, station))
    progress = ego_progress_along_expert_route(poses, expert_poses, scene_map)
    speed_limit = speed_limit_compliance(poses, dt, scene_map, ego_speed=speed, lanes=lane, params=params)
    score = closed_loop_score(
        no_at_fault_collisions=collisions.score,
        drivable_area=drivable.score,
        making_progress=progress.making_progress_score,
        driving_direction=direction.score,
        progress=progress.ratio,
        ttc=ttc.score,
        speed_limit=speed_limit.score,
        comfort=comfort.score,
    )
    return ClosedLoopMetrics(
        comfort=comfort,
        feasibility=feasibility,
        collisions=collisions,
        ttc=ttc,
        drivable=drivable,
        direction=direction,
        progress=progress,
        speed_limit=speed_limit,
        ego_in_lane=in_lane,
        score=score,
    )


def evaluate_scenario(
    scenario: Scenario,
    ego_poses: np.ndarray,
    start_index: int = 0,
    *,
    scene_map: MetricMap | None = None,
    ego_speed: np.ndarray | None = None,
    params: VehicleParams | None = None,
    limits: Limits | None = None,
) -> ClosedLoopMetrics:
    """All metrics of ego trajectories driven in a Scenario from step `start_index`.

    ego_poses: [B, T, 3] (or [T, 3]) centre poses at the scenario's steps start_index .. start_index
    + T - 1; the tracks are the scenario's agents on those steps, the expert its logged ego (valid
    steps of the same span). The scenario's ego size is ignored: `params` defines the ego box.
    """
    poses = poses_batch(ego_poses, "ego_poses", MIN_STEPS)
    t = poses.shape[1]
    stop = start_index + t
    if start_index < 0 or stop > scenario.num_steps:
        raise ValueError(
            f"ego_poses cover steps {start_index}..{stop - 1} but scenario {scenario.scenario_id!r} has "
            f"{scenario.num_steps} steps"
        )
    span = slice(start_index, stop)
    expert = scenario.ego[span][scenario.ego_valid[span], :3]
    return evaluate_closed_loop(
        poses,
        scenario.dt,
        scenario.agents[:, span],
        scenario.agents_valid[:, span],
        scenario.agents_size,
        scenario.agents_type,
        scene_map if scene_map is not None else MetricMap.from_scenario(scenario, near=poses[..., :2]),
        expert,
        ego_speed=ego_speed,
        params=params,
        limits=limits,
    )
