"""The closed-loop metrics again, the devkit's way: one trajectory at a time, one step at a time, one
shapely geometry per box, point and lane. Slow on purpose; it is the oracle the vectorised metrics are
tested against and the baseline `bench/eval.py` times them against.

It shares no geometry code with the vectorised modules (boxes are shapely polygons, lanes shapely
lines, TTC is nuPlan's step-by-step projection with its elongated-box pre-filter); it does share the
inputs' conventions, the kinematics derivatives, the comfort filtering (per trajectory in the devkit
too), the expert route construction and the score arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon

from boxplan.eval.metrics.collisions import (
    COLLISION_THRESHOLDS,
    CollisionType,
    collision_score,
    track_classes,
)
from boxplan.eval.metrics.comfort import comfort_from_signals
from boxplan.eval.metrics.map import MetricMap
from boxplan.eval.metrics.progress import expert_route, progress_ratio
from boxplan.eval.metrics.score import closed_loop_score
from boxplan.kinematics import Limits, VehicleParams, trajectory_derivatives
from boxplan.scene.scenario import STATIC_AGENT_TYPES


@dataclass
class LoopResult:
    """One trajectory's metrics: scores by nuPlan name, and per-step series [T]."""

    scores: dict[str, float]
    ttc: np.ndarray
    max_corner_distance: np.ndarray
    lane: np.ndarray
    direction_progress: np.ndarray
    overspeed: np.ndarray
    in_lane: np.ndarray
    collision_kind: dict[int, int]


def _box(x: float, y: float, yaw: float, length: float, width: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for lon, lat in ((1, 1), (-1, 1), (-1, -1), (1, -1)):  # FL, RL, RR, FR
        a, b = lon * length / 2, lat * width / 2
        pts.append((x + a * c - b * s, y + a * s + b * c))
    return Polygon(pts)


def _angle_to(ox: float, oy: float, heading: float, tx: float, ty: float) -> float:
    vx, vy = tx - ox, ty - oy
    norm = math.hypot(vx, vy)
    if norm == 0:
        return 0.0
    return math.acos(max(-1.0, min(1.0, (vx * math.cos(heading) + vy * math.sin(heading)) / norm)))


class _Lanes:
    def __init__(self, scene_map: MetricMap) -> None:
        self.map = scene_map
        self.lines = [LineString(_clean(c)) for c in scene_map.lane_centerlines]
        self.polys = None
        if scene_map.lane_polygons is not None:
            self.polys = [shapely.make_valid(Polygon(p)) for p in scene_map.lane_polygons]
        self.drivable = shapely.union_all([shapely.make_valid(Polygon(p)) for p in scene_map.drivable_polygons])

    def nearest(self, x: float, y: float, heading: float) -> tuple[int, float]:
        p = Point(x, y)
        best, best_cost = -1, math.inf
        for i, line in enumerate(self.lines):
            if self.polys is not None:
                if not self.polys[i].contains(p):
                    continue
            elif line.distance(p) > self.map.lane_match_distance:
                continue
            s = line.project(p)
            # direction of the segment holding the projection
            coords = np.asarray(line.coords)
            stations = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(coords, axis=0).T))))
            j = min(max(int(np.searchsorted(stations, s, side="right")) - 1, 0), len(coords) - 2)
            if j > 0 and s - stations[j] < 1e-9:  # on a vertex: the nearer of the two segments
                before = LineString(coords[j - 1 : j + 1]).distance(p)
                after = LineString(coords[j : j + 2]).distance(p)
                j = j - 1 if before <= after else j
            direction = math.atan2(coords[j + 1, 1] - coords[j, 1], coords[j + 1, 0] - coords[j, 0])
            cost = line.distance(p) + self.map.lane_heading_weight * (1.0 - math.cos(heading - direction))
            if cost < best_cost:
                best, best_cost = i, cost
        if best < 0:
            return -1, math.nan
        return best, self.lines[best].project(p)

    def in_lane(self, corners: list[tuple[float, float]]) -> bool:
        if self.polys is None:
            return True
        sets = [{i for i, poly in enumerate(self.polys) if poly.contains(Point(c))} for c in corners]
        for lane in range(len(self.polys)):
            group = set(np.flatnonzero(self.map.lane_connections[lane]).tolist())
            if all(s & group for s in sets):
                return True
        return False


def _clean(line: np.ndarray) -> np.ndarray:
    keep = np.concatenate(([True], np.any(np.abs(np.diff(line, axis=0)) > 1e-9, axis=1)))
    out = line[keep]
    return out if out.shape[0] >= 2 else np.vstack([out, out + 1e-6])


def evaluate_loop(
    ego_poses: np.ndarray,
    dt: float,
    agents: np.ndarray,
    agents_valid: np.ndarray,
    agents_size: np.ndarray,
    agents_type: np.ndarray,
    scene_map: MetricMap,
    expert_poses: np.ndarray,
    *,
    params: VehicleParams | None = None,
    limits: Limits | None = None,
) -> LoopResult:
    """All closed-loop metrics of ONE trajectory [T, 3] against tracks [N, T, 5], step by step."""
    params, limits = params or VehicleParams(), limits or Limits()
    poses = np.asarray(ego_poses, dtype=np.float64)
    t_steps, n = poses.shape[0], agents.shape[0]
    d = trajectory_derivatives(poses, dt, params.wheelbase)
    speed = d.speed
    lanes = _Lanes(scene_map)
    static = np.isin(agents_type, [int(k) for k in STATIC_AGENT_TYPES])
    classes = track_classes(agents_type)
    length, width = params.length, params.width

    collided: dict[int, int] = {}  # track -> step
    kinds: dict[int, int] = {}
    at_fault_steps: list[int] = []
    counts = np.zeros(3)
    in_lane = np.zeros(t_steps, dtype=bool)
    lane = np.full(t_steps, -1)
    station = np.full(t_steps, np.nan)
    max_dist = np.zeros(t_steps)
    crossing = np.zeros(t_steps, dtype=bool)
    for t in range(t_steps):
        x, y, yaw = poses[t]
        ego = _box(x, y, yaw, length, width)
        corners = list(ego.exterior.coords)[:4]
        in_lane[t] = lanes.in_lane(corners)
        lane[t], station[t] = lanes.nearest(x, y, yaw)
        max_dist[t] = max(lanes.drivable.distance(Point(c)) for c in corners)
        rx, ry = x - params.rear_axle_to_center * math.cos(yaw), y - params.rear_axle_to_center * math.sin(yaw)
        if scene_map.intersection_polygons:
            crossing[t] = any(Polygon(p).contains(Point(rx, ry)) for p in scene_map.intersection_polygons)
        for i in range(n):
            if i in collided or not agents_valid[i, t]:
                continue
            ax, ay, ayaw, vx, vy = agents[i, t]
            track = _box(ax, ay, ayaw, *agents_size[i])
            if not ego.intersects(track):
                continue
            collided[i] = t
            if abs(speed[t]) <= 0.05:
                kind = CollisionType.STOPPED_EGO
            elif static[i] or math.hypot(vx, vy) <= 0.05:
                kind = CollisionType.STOPPED_TRACK
            elif _angle_to(rx, ry, yaw, ax, ay) > math.radians(150):
                kind = CollisionType.ACTIVE_REAR
            elif LineString([corners[0], corners[3]]).intersects(track):
                kind = CollisionType.ACTIVE_FRONT
            else:
                kind = CollisionType.ACTIVE_LATERAL
            kinds[i] = int(kind)
            fault = kind in (CollisionType.STOPPED_TRACK, CollisionType.ACTIVE_FRONT) or (
                kind == CollisionType.ACTIVE_LATERAL and not in_lane[t]
            )
            if fault:
                at_fault_steps.append(t)
                counts[classes[i]] += 1

    ttc = np.array([
        _ttc_at(t, poses, speed, agents, agents_valid, agents_size, static, collided, at_fault_steps,
                in_lane[t] and not crossing[t], params)
        for t in range(t_steps)
    ])  # fmt: skip

    # driving direction, step by step
    progress = np.zeros(t_steps)
    last = -1
    for t in range(t_steps):
        if lane[t] < 0:
            continue
        if last >= 0 and lane[last] == lane[t]:
            progress[t] = station[t] - station[last]
        last = t
    horizon = int(1.0 / dt + 1e-9)
    windows = [sum(progress[max(0, t - horizon) : t + 1]) for t in range(t_steps)]
    backward = max(0.0, -min(windows))
    direction = 1.0 if backward < 2.0 else 0.5 if backward < 6.0 else 0.0

    # progress along the expert route
    route = expert_route(np.asarray(expert_poses, dtype=np.float64), scene_map)
    if route is None:
        ratio = 1.0
    else:
        line = LineString(route)
        ego_total = line.project(Point(poses[-1, :2])) - line.project(Point(poses[0, :2]))
        expert_total = line.project(Point(expert_poses[-1][:2])) - line.project(Point(expert_poses[0][:2]))
        ratio = float(progress_ratio(np.float64(ego_total), np.float64(expert_total)))

    # speed limit, step by step
    overspeed = np.zeros(t_steps)
    for t in range(t_steps):
        if lane[t] >= 0 and np.isfinite(scene_map.lane_speed_limits[lane[t]]):
            overspeed[t] = max(0.0, abs(speed[t]) - scene_map.lane_speed_limits[lane[t]])
    duration = (t_steps - 1) * dt
    speed_score = 1.0 if not np.any(overspeed > 0) or duration <= 0 else max(
        0.0, 1.0 - overspeed.sum() * dt / (2.23 * duration)
    )

    comfort = float(comfort_from_signals(d.accel_lon[None], d.accel_lat[None], poses[None, :, 2], dt, limits).score[0])
    scores = {
        "no_ego_at_fault_collisions": float(collision_score(counts, COLLISION_THRESHOLDS)),
        "drivable_area_compliance": float(np.all(max_dist < 0.3)),
        "ego_is_making_progress": float(ratio >= 0.2),
        "driving_direction_compliance": direction,
        "ego_progress_along_expert_route": ratio,
        "time_to_collision_within_bound": float(np.all(ttc > 0.95)),
        "speed_limit_compliance": speed_score,
        "ego_is_comfortable": comfort,
    }
    scores["score"] = float(
        closed_loop_score(
            no_at_fault_collisions=scores["no_ego_at_fault_collisions"],
            drivable_area=scores["drivable_area_compliance"],
            making_progress=scores["ego_is_making_progress"],
            driving_direction=direction,
            progress=ratio,
            ttc=scores["time_to_collision_within_bound"],
            speed_limit=speed_score,
            comfort=comfort,
        )
    )
    return LoopResult(scores, ttc, max_dist, lane, progress, overspeed, in_lane, kinds)


def _ttc_at(
    t: int,
    poses: np.ndarray,
    speed: np.ndarray,
    agents: np.ndarray,
    valid: np.ndarray,
    sizes: np.ndarray,
    static: np.ndarray,
    collided: dict[int, int],
    at_fault_steps: list[int],
    lane_keeping: bool,
    params: VehicleParams,
    step: float = 0.1,
    horizon: float = 3.0,
) -> float:
    """nuPlan's time to collision at one step (its loop, with its elongated-box pre-filter)."""
    if t in at_fault_steps:
        return 0.0
    x, y, yaw = poses[t]
    rx, ry = x - params.rear_axle_to_center * math.cos(yaw), y - params.rear_axle_to_center * math.sin(yaw)
    tracks = []
    for i in range(agents.shape[0]):
        if not valid[i, t] or (i in collided and collided[i] <= t):
            continue
        angle = _angle_to(rx, ry, yaw, agents[i, t, 0], agents[i, t, 1])
        if angle < math.radians(30) or (not lane_keeping and not angle > math.radians(150)):
            tracks.append(i)
    if not tracks or abs(speed[t]) <= 5e-3:
        return math.inf
    ex, ey = math.cos(yaw) * speed[t] * step, math.sin(yaw) * speed[t] * step
    n_steps = horizon / step
    ego_long = _box(x + n_steps / 2 * ex, y + n_steps / 2 * ey, yaw,
                    params.length + math.hypot(ex * n_steps, ey * n_steps), params.width)  # fmt: skip
    moving = []
    for i in tracks:
        ax, ay, ayaw, vx, vy = agents[i, t]
        v = 0.0 if static[i] else math.hypot(vx, vy)
        dx, dy = math.cos(ayaw) * v * step, math.sin(ayaw) * v * step
        long = _box(ax + n_steps / 2 * dx, ay + n_steps / 2 * dy, ayaw,
                    sizes[i, 0] + math.hypot(dx * n_steps, dy * n_steps), sizes[i, 1])  # fmt: skip
        if ego_long.intersects(long):
            moving.append((_box(ax, ay, ayaw, *sizes[i]), dx, dy))
    if not moving:
        return math.inf
    ego = _box(x, y, yaw, params.length, params.width)
    for k, time in enumerate(np.arange(step, horizon, step), start=1):
        projected = affinity.translate(ego, k * ex, k * ey)
        for box, dx, dy in moving:
            if projected.intersects(affinity.translate(box, k * dx, k * dy)):
                return float(time)
    return math.inf


def open_loop_loop(
    plan: np.ndarray,
    expert: np.ndarray,
    dt: float = 0.1,
    horizons: tuple[float, ...] = (3.0, 5.0, 8.0),
    miss_thresholds: tuple[float, ...] = (6.0, 8.0, 16.0),
) -> dict[str, float]:
    """One frame's open-loop errors and OLS, sample by sample ([T, 3] each, pose i at t0 + (i + 1) dt)."""
    per_second = int(round(1.0 / dt))
    disp, head = [], []
    for k in range(1, int(max(horizons)) + 1):
        p, e = plan[k * per_second - 1], expert[k * per_second - 1]
        disp.append(math.hypot(p[0] - e[0], p[1] - e[1]))
        head.append(abs(math.remainder(p[2] - e[2], 2 * math.pi)))
    values = {"ade": [], "fde": [], "ahe": [], "fhe": []}
    missed = False
    for h, thr in zip(horizons, miss_thresholds):
        n = int(h)
        values["ade"].append(sum(disp[:n]) / n)
        values["fde"].append(disp[n - 1])
        values["ahe"].append(sum(head[:n]) / n)
        values["fhe"].append(head[n - 1])
        missed = missed or max(disp[:n]) > thr  # one frame: its miss share is 0 or 1 (> 0.3)
    out = {name: sum(v) / len(v) for name, v in values.items()}
    s = {name: max(0.0, 1.0 - out[name] / (0.8 if name in ("ahe", "fhe") else 8.0)) for name in out}
    out["score"] = 0.0 if missed else (s["ade"] + 2 * s["ahe"] + s["fde"] + 2 * s["fhe"]) / 6.0
    return out
