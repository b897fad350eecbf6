"""The ego's route as lanes: which LANE map features a drive follows.

nuPlan hands every planner its mission as route roadblocks; a learned planner sees them as a flag on
the map elements (FeatureConfig.route). A log names no route, so the route of a log is the lanes its
logged driver passes through: lanes whose centre line comes within `radius` of a logged ego pose while
running the ego's way (within `max_angle` of its heading), over a stretch long enough that lanes
which only touch the path (a junction's other connectors) are left out. Only lane ids are kept, never the logged
poses, so a planner given the route still has to find the trajectory itself. highway-env recordings
carry the lanes of the planned route instead (boxplan.scene.highway_env_world).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from boxplan.scene.samples import densify_lines
from boxplan.scene.scenario import MapType, Scenario

ROUTE_RADIUS_M = 2.0
"""A lane is on the route where its centre line passes this close to a logged ego pose (half a lane)."""
ROUTE_MAX_ANGLE = math.pi / 4
"""... and runs within this angle of the ego's heading there (crossing and oncoming lanes are not)."""
ROUTE_MIN_COVER_M = 8.0
"""... for this long, or half the lane: connectors that only share a junction's first metres are not."""
COVER_SPACING_M = 1.0


def logged_route(
    scenario: Scenario,
    radius: float = ROUTE_RADIUS_M,
    max_angle: float = ROUTE_MAX_ANGLE,
    min_cover: float = ROUTE_MIN_COVER_M,
) -> tuple[str, ...]:
    """Ids of the LANE features the valid logged ego poses run along, in map order: lanes along which
    the logged ego path runs (within `radius`, heading within `max_angle`) for at least `min_cover`
    metres or half their length, whichever is less."""
    poses = scenario.ego[scenario.ego_valid, :3]
    if not len(poses):
        return ()
    heading = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=-1)
    out = []
    lanes = [f for f in scenario.map_features if f.type == MapType.LANE and len(f.polyline) >= 2]
    for feature, line in zip(lanes, densify_lines([f.polyline for f in lanes], COVER_SPACING_M)):
        covered = _covered(line, poses[:, :2], heading, radius, math.cos(max_angle))
        length = float(np.hypot(*np.diff(line, axis=0).T).sum())
        if covered > 0 and covered * COVER_SPACING_M >= min(min_cover, 0.5 * length):
            out.append(feature.id)
    return tuple(out)


def _covered(line: np.ndarray, xy: np.ndarray, heading: np.ndarray, radius: float, min_cos: float) -> int:
    """How many points of `line` [P, 2] have a pose xy [S, 2] within `radius` whose unit heading [S, 2]
    is within the angle of cosine `min_cos` of the line's direction there."""
    lo, hi = line.min(axis=0) - radius, line.max(axis=0) + radius
    near = np.all((xy >= lo) & (xy <= hi), axis=1)
    if not near.any():
        return 0
    xy, heading = xy[near], heading[near]
    tangent = np.gradient(line, axis=0)
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    dist = np.hypot(*(line[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))  # [P, S]
    agree = tangent @ heading.T >= min_cos
    return int(np.any((dist <= radius) & agree, axis=1).sum())


def with_logged_route(scenario: Scenario) -> Scenario:
    """`scenario` with its route set from its logged ego track, unless its source named one."""
    if scenario.route is not None:
        return scenario
    return replace(scenario, route=logged_route(scenario))

