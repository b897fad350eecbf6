"""nuPlan-faithful metrics, numpy, vectorised over trajectories and steps ([B, T] arrays).

Definitions: ../shared/reference/nuplan-metrics.md. Each metric returns a small dataclass with its
score, its per-step series and pass / fail. Speeds, accelerations, jerk, yaw rate and curvature come
from `boxplan.kinematics.trajectory_derivatives`; `MetricMap` holds the scene's lanes and drivable area.
The plain per-step shapely re-implementation they are tested against is `tests/eval/metrics/loop.py`.
"""

from boxplan.eval.metrics.closed_loop import (
    MULTIPLIER_SCORES,
    ClosedLoopMetrics,
    evaluate_closed_loop,
    evaluate_scenario,
)
from boxplan.eval.metrics.collisions import (
    COLLISION_THRESHOLDS,
    CollisionClass,
    CollisionResult,
    CollisionType,
    collision_score,
    no_ego_at_fault_collisions,
)
from boxplan.eval.metrics.comfort import BoundCheck, ComfortResult, comfort_from_signals, ego_is_comfortable
from boxplan.eval.metrics.direction import DirectionResult, driving_direction_compliance
from boxplan.eval.metrics.drivable import DrivableResult, drivable_area_compliance
from boxplan.eval.metrics.feasibility import (
    FeasibilityResult,
    feasibility_from_derivatives,
    kinematic_feasibility,
)
from boxplan.eval.metrics.map import MetricMap
from boxplan.eval.metrics.open_loop import OpenLoopResult, open_loop_metrics
from boxplan.eval.metrics.progress import (
    ProgressResult,
    ego_is_making_progress,
    ego_progress_along_expert_route,
    progress_ratio,
)
from boxplan.eval.metrics.score import MULTIPLIERS, WEIGHTS, closed_loop_score, highway_score, mean_score
from boxplan.eval.metrics.speed_limit import SpeedLimitResult, speed_limit_compliance
from boxplan.eval.metrics.ttc import TTCResult, time_to_collision_within_bound

__all__ = [
    "COLLISION_THRESHOLDS",
    "MULTIPLIERS",
    "MULTIPLIER_SCORES",
    "WEIGHTS",
    "BoundCheck",
    "ClosedLoopMetrics",
    "CollisionClass",
    "CollisionResult",
    "CollisionType",
    "ComfortResult",
    "DirectionResult",
    "DrivableResult",
    "FeasibilityResult",
    "MetricMap",
    "OpenLoopResult",
    "ProgressResult",
    "SpeedLimitResult",
    "TTCResult",
    "closed_loop_score",
    "highway_score",
    "collision_score",
    "comfort_from_signals",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_is_comfortable",
    "ego_is_making_progress",
    "ego_progress_along_expert_route",
    "evaluate_closed_loop",
    "evaluate_scenario",
    "feasibility_from_derivatives",
    "kinematic_feasibility",
    "mean_score",
    "no_ego_at_fault_collisions",
    "open_loop_metrics",
    "progress_ratio",
    "speed_limit_compliance",
    "time_to_collision_within_bound",
]
