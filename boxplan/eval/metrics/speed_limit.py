"""speed_limit_compliance: time-integrated overspeed against the lanes' limits.

Per step the ego centre is matched to a lane (`MetricMap.nearest_lane`); overspeed is
max(0, |speed| - limit), 0 off lanes and on lanes without a limit. Score: 1 without overspeed,
else max(0, 1 - sum(overspeed) * dt / (2.23 m/s * duration)) with duration = (T - 1) dt
(1 when the duration is 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import check_dt, poses_batch, series_batch
from boxplan.eval.metrics.collisions import ego_speed_of
from boxplan.eval.metrics.map import MetricMap
from boxplan.kinematics import VehicleParams

MAX_OVERSPEED = 2.23
"""m/s (5 mph): the overspeed that, held for the whole scenario, scores 0."""


@dataclass
class SpeedLimitResult:
    """limit: [B, T] m/s (NaN: none known); overspeed: [B, T] m/s; score: [B]; passed: [B] no overspeed."""

    limit: np.ndarray
    overspeed: np.ndarray
    score: np.ndarray
    passed: np.ndarray


def speed_limit_compliance(
    ego_poses: np.ndarray,
    dt: float,
    lane_map: MetricMap,
    *,
    ego_speed: np.ndarray | None = None,
    start: np.ndarray | None = None,
    lanes: np.ndarray | None = None,
    params: VehicleParams | None = None,
    max_overspeed: float = MAX_OVERSPEED,
) -> SpeedLimitResult:
    """ego_poses: [B, T, 3] centre poses (or [T, 3]); ego_speed: [B, T] (default from the poses);
    lanes: optional precomputed [B, T] lane index per step (-1 none)."""
    dt = check_dt(dt)
    poses = poses_batch(ego_poses, "ego_poses")
    b, t = poses.shape[:2]
    params = params or VehicleParams()
    speed = ego_speed_of(poses, dt, params, start) if ego_speed is None else series_batch(ego_speed, (b, t), "ego_speed")
    if lanes is None:
        lanes = lane_map.nearest_lane(poses[..., :2], poses[..., 2])[0]
    limits = np.append(lane_map.lane_speed_limits, np.nan)[np.where(lanes >= 0, lanes, -1)]
    overspeed = np.where(np.isfinite(limits), np.maximum(0.0, np.abs(speed) - np.nan_to_num(limits)), 0.0)
    duration = (t - 1) * dt
    if duration <= 0:
        score = np.ones(b)
    else:
        loss = overspeed.sum(axis=-1) * dt / (max(max_overspeed, 1e-3) * duration)
        score = np.maximum(0.0, 1.0 - loss)
    passed = ~np.any(overspeed > 0, axis=-1)
    return SpeedLimitResult(limits, overspeed, np.where(passed, 1.0, score), passed)
