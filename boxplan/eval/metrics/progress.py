"""ego_progress_along_expert_route and ego_is_making_progress.

Route: the lanes under the expert's centre poses (`MetricMap.nearest_lane`), in the order first
visited, chained into one centre line (`MetricMap.route_line`) and extended 100 m backwards so that
backing up measures negative progress. Progress of a trajectory: station of its last centre minus
station of its first along that line (the sum of its per-step progress; nuPlan sums per-frame
progress along each roadblock's baseline, which this chained line stands in for where a source has
no roadblocks).

ratio = 0 if ego progress < -thr, else min(1, max(ego, thr) / max(expert, thr)), thr = 2 m; 1 when
no lane lies under the expert (nuPlan: no route, the planner keeps the score).
ego_is_making_progress: ratio >= 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import poses_batch
from boxplan.eval.metrics.map import MetricMap, polyline_station

PROGRESS_THRESHOLD = 2.0
MIN_PROGRESS_RATIO = 0.2
BACKWARD_EXTENSION = 100.0


@dataclass
class ProgressResult:
    """progress: [B, T] m along the route since the first step; ego_total: [B]; expert_total: [B];
    ratio: [B] (the progress score); making_progress: [B] ratio >= 0.2 (its score: [B] 1.0 / 0.0);
    route_found: [B] a lane lay under the expert."""

    progress: np.ndarray
    ego_total: np.ndarray
    expert_total: np.ndarray
    ratio: np.ndarray
    making_progress: np.ndarray
    making_progress_score: np.ndarray
    route_found: np.ndarray


def expert_route(expert_poses: np.ndarray, lane_map: MetricMap) -> np.ndarray | None:
    """The route line [P, 2] under one expert trajectory [T, 3] (or [T, 2]), None without lanes."""
    expert_poses = np.asarray(expert_poses, dtype=np.float64)
    headings = expert_poses[:, 2] if expert_poses.shape[1] > 2 else None
    lanes = lane_map.nearest_lane(expert_poses[:, :2], headings)[0]
    lanes = lanes[lanes >= 0]
    if lanes.size == 0:
        return None
    _, first = np.unique(lanes, return_index=True)
    route = lane_map.route_line(lanes[np.sort(first)])
    if route.shape[0] < 2:
        return None
    direction = route[1] - route[0]
    norm = np.hypot(*direction)
    if norm > 0:
        route = np.vstack([route[:1] - BACKWARD_EXTENSION * direction / norm, route])
    return route


def progress_ratio(ego: np.ndarray, expert: np.ndarray, threshold: float = PROGRESS_THRESHOLD) -> np.ndarray:
    """nuPlan's ego-to-expert progress ratio.  [...], [...] -> [...] in [0, 1]."""
    ratio = np.minimum(1.0, np.maximum(ego, threshold) / np.maximum(expert, threshold))
    return np.where(ego < -threshold, 0.0, ratio)


def ego_is_making_progress(ratio: np.ndarray, min_ratio: float = MIN_PROGRESS_RATIO) -> np.ndarray:
    """nuPlan's making-progress multiplier from the progress ratio: [...] -> bool [...] ratio >= 0.2."""
    return np.asarray(ratio) >= min_ratio


def ego_progress_along_expert_route(
    ego_poses: np.ndarray,
    expert_poses: np.ndarray,
    lane_map: MetricMap,
    *,
    threshold: float = PROGRESS_THRESHOLD,
    min_ratio: float = MIN_PROGRESS_RATIO,
) -> ProgressResult:
    """ego_poses: [B, T, 3] centre poses (or [T, 3]); expert_poses: [T', 3] shared by the batch, or
    [B, T', 3] one expert per trajectory."""
    poses = poses_batch(ego_poses, "ego_poses")
    b, t = poses.shape[:2]
    expert = np.asarray(expert_poses, dtype=np.float64)
    if expert.ndim == 2:
        expert = expert[None]
    if expert.ndim != 3 or expert.shape[-1] not in (2, 3) or expert.shape[0] not in (1, b):
        raise ValueError(f"expert_poses must have shape [T', 3] or [B, T', 3] with B = {b}, got {np.shape(expert_poses)}")
    progress = np.zeros((b, t))
    expert_total = np.zeros(b)
    found = np.zeros(b, dtype=bool)
    groups = [slice(0, b)] if expert.shape[0] == 1 else [slice(i, i + 1) for i in range(b)]
    for i, rows in enumerate(groups):
        route = expert_route(expert[i], lane_map)
        if route is None:
            continue
        station = polyline_station(route, poses[rows, :, :2])
        progress[rows] = station - station[:, :1]
        ends = polyline_station(route, expert[i, [0, -1], :2])
        expert_total[rows] = ends[1] - ends[0]
        found[rows] = True
    ego_total = progress[:, -1]
    ratio = np.where(found, progress_ratio(ego_total, expert_total, threshold), 1.0)
    making = ego_is_making_progress(ratio, min_ratio)
    return ProgressResult(progress, ego_total, expert_total, ratio, making, making.astype(np.float64), found)
