"""driving_direction_compliance: how far the ego moves backwards along its lane within 1 s.

Per step the ego centre is matched to a lane (`MetricMap.nearest_lane`); its progress is the change of
its station along that lane's centre line since the previous matched step when both steps are on the
same lane, else 0 (also 0 off lanes). The progress is summed over the last 1 s (the step and the
int(1 s / dt) steps before it); with m the largest backward sum, the score is 1 if m < 2 m, 0.5 if
m < 6 m, else 0.

Simplification: after the ego moves onto a new lane, nuPlan's loop also zeroes the first step on it;
here that step already counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import check_dt, poses_batch
from boxplan.eval.metrics.map import MetricMap

DIRECTION_HORIZON = 1.0
COMPLIANCE_THRESHOLD = 2.0
VIOLATION_THRESHOLD = 6.0


@dataclass
class DirectionResult:
    """lane: [B, T] matched lane (-1 none); progress: [B, T] m along the lane at each step;
    window_progress: [B, T] progress summed over the last horizon; max_backward: [B] m (>= 0);
    score: [B] 1 / 0.5 / 0; passed: [B] score == 1."""

    lane: np.ndarray
    progress: np.ndarray
    window_progress: np.ndarray
    max_backward: np.ndarray
    score: np.ndarray
    passed: np.ndarray


def lane_progress(lane: np.ndarray, station: np.ndarray) -> np.ndarray:
    """Per-step progress along the matched lane.  lane [B, T] (-1 none), station [B, T] -> [B, T]."""
    b, t = lane.shape
    matched = lane >= 0
    index = np.where(matched, np.arange(t)[None], -1)
    last = np.maximum.accumulate(index, axis=1)  # latest matched step up to and including t
    prev = np.concatenate((np.full((b, 1), -1), last[:, :-1]), axis=1)
    rows = np.arange(b)[:, None]
    safe = np.maximum(prev, 0)
    same = matched & (prev >= 0) & (lane[rows, safe] == lane)
    return np.where(same, station - np.where(same, station[rows, safe], 0.0), 0.0)


def window_sum(x: np.ndarray, n: int) -> np.ndarray:
    """Sum of x over steps [max(0, t - n), t] along the last axis.  [B, T] -> [B, T]."""
    c = np.cumsum(x, axis=-1)
    shifted = np.concatenate((np.zeros(x.shape[:-1] + (n + 1,)), c[..., : -n - 1]), axis=-1)[..., : x.shape[-1]]
    return c - shifted


def driving_direction_compliance(
    ego_poses: np.ndarray,
    dt: float,
    lane_map: MetricMap,
    *,
    horizon: float = DIRECTION_HORIZON,
    compliance_threshold: float = COMPLIANCE_THRESHOLD,
    violation_threshold: float = VIOLATION_THRESHOLD,
    lanes: tuple[np.ndarray, np.ndarray] | None = None,
) -> DirectionResult:
    """ego_poses: [B, T, 3] centre poses (or [T, 3]); lanes: optional precomputed
    `lane_map.nearest_lane(ego_poses[..., :2], ego_poses[..., 2])[:2]` (lane, station), each [B, T]."""
    dt = check_dt(dt)
    poses = poses_batch(ego_poses, "ego_poses")
    lane, station = lanes if lanes is not None else lane_map.nearest_lane(poses[..., :2], poses[..., 2])[:2]
    progress = lane_progress(lane, station)
    windowed = window_sum(progress, int(horizon / dt + 1e-9))
    backward = np.maximum(0.0, -windowed.min(axis=-1))
    score = np.where(backward < compliance_threshold, 1.0, np.where(backward < violation_threshold, 0.5, 0.0))
    return DirectionResult(lane, progress, windowed, backward, score, score == 1.0)
