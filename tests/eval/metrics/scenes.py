"""Hand-made trajectories, tracks and maps for the metric tests (world frame, centre poses, 10 Hz)."""

from __future__ import annotations

import math

import numpy as np

from boxplan.eval.metrics import MetricMap
from boxplan.kinematics import VehicleParams
from boxplan.scene.scenario import AgentType

DT = 0.1
PARAMS = VehicleParams()
CAR = (4.5, 1.9)  # length, width of the test tracks


def straight(
    speed: float, steps: int, *, accel: float = 0.0, heading: float = 0.0, origin=(0.0, 0.0), t0: float = 0.0
) -> np.ndarray:
    """[T, 3] driving straight along `heading`, s = v t + a t^2 / 2 from `origin` (t from t0)."""
    t = t0 + np.arange(steps) * DT
    s = speed * (t - t0) + 0.5 * accel * (t - t0) ** 2
    return np.stack(
        [origin[0] + s * math.cos(heading), origin[1] + s * math.sin(heading), np.full(steps, heading)], axis=-1
    )


def circle(radius: float, speed: float, steps: int) -> np.ndarray:
    """[T, 3] a left-hand circle of `radius` at `speed`, from the origin heading +x."""
    yaw = speed / radius * np.arange(steps) * DT
    return np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.angle(np.exp(1j * yaw))], axis=-1)


def states(poses: np.ndarray, speed: float | np.ndarray) -> np.ndarray:
    """Track states [T, 5] (x, y, yaw, vx, vy) moving along their heading at `speed`."""
    v = np.broadcast_to(np.asarray(speed, dtype=float), poses.shape[:1])
    return np.column_stack([poses, v * np.cos(poses[:, 2]), v * np.sin(poses[:, 2])])


def tracks(*rows: np.ndarray, kinds=None, sizes=None) -> dict:
    """Keyword arguments (agents, agents_valid, agents_size, agents_type) for track states [T, 5] each."""
    a = np.stack(rows)
    n, t = a.shape[:2]
    return dict(
        agents=a,
        agents_valid=np.ones((n, t), dtype=bool),
        agents_size=np.tile(CAR, (n, 1)) if sizes is None else np.asarray(sizes, float),
        agents_type=np.full(n, int(AgentType.CAR)) if kinds is None else np.asarray([int(k) for k in kinds]),
    )


def road(
    lanes: int = 2, width: float = 3.5, length: float = 400.0, start: float = -100.0, *, polygons: bool = True,
    speed_limit: float | None = None, speed_limits: list[float | None] | None = None,
    intersections: list[np.ndarray] = (),
) -> MetricMap:
    """Straight parallel lanes along +x, lane i centred on y = i * width, drivable = the lanes;
    every lane limited to `speed_limit`, or lane i to `speed_limits[i]`."""
    x = np.linspace(start, start + length, 41)
    centres = [np.column_stack([x, np.full_like(x, i * width)]) for i in range(lanes)]
    rects = [
        np.array([[start, (i - 0.5) * width], [start + length, (i - 0.5) * width],
                  [start + length, (i + 0.5) * width], [start, (i + 0.5) * width]])
        for i in range(lanes)
    ]  # fmt: skip
    return MetricMap.build(
        centres,
        lane_polygons=rects if polygons else None,
        lane_speed_limits=[speed_limit] * lanes if speed_limits is None else speed_limits,
        drivable_polygons=rects,
        intersection_polygons=list(intersections),
        drivable_includes_lanes=False,
    )
