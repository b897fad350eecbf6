"""drivable_area_compliance: the ego's four corners against the drivable area, with 0.3 m tolerance.

At every step each corner's distance to the union of the drivable polygons is measured (0 inside;
`shapely.contains_xy` first, `shapely.distance` only for the corners outside). The scenario fails
(score 0) when some corner is 0.3 m or more outside at some step (nuPlan's `>=`), else passes (1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import poses_batch
from boxplan.eval.metrics.geometry import box_corners
from boxplan.eval.metrics.map import MetricMap
from boxplan.kinematics import VehicleParams

DRIVABLE_TOLERANCE = 0.3


@dataclass
class DrivableResult:
    """corner_distance: [B, T, 4] m outside the drivable area (FL, RL, RR, FR; 0 inside);
    max_distance: [B, T]; corners_in_drivable: [B, T] all four inside; within: [B, T] max_distance <
    tolerance; passed: [B]; score: [B] 1.0 / 0.0."""

    corner_distance: np.ndarray
    max_distance: np.ndarray
    corners_in_drivable: np.ndarray
    within: np.ndarray
    passed: np.ndarray
    score: np.ndarray


def drivable_area_compliance(
    ego_poses: np.ndarray,
    drivable_map: MetricMap,
    *,
    params: VehicleParams | None = None,
    tolerance: float = DRIVABLE_TOLERANCE,
    corners: np.ndarray | None = None,
) -> DrivableResult:
    """ego_poses: [B, T, 3] centre poses (or [T, 3]); corners: optional precomputed [B, T, 4, 2]."""
    poses = poses_batch(ego_poses, "ego_poses")
    params = params or VehicleParams()
    if corners is None:
        corners = box_corners(poses, params.length, params.width)
    distance = drivable_map.drivable_distance(corners)
    worst = distance.max(axis=-1)
    within = worst < tolerance
    passed = within.all(axis=-1)
    return DrivableResult(
        corner_distance=distance,
        max_distance=worst,
        corners_in_drivable=worst <= 0.0,
        within=within,
        passed=passed,
        score=passed.astype(np.float64),
    )
