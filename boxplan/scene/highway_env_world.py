"""highway-env as a 10 Hz world: a headless env whose ego is driven by its own expert or by continuous
controls, recorded step by step into a Scenario.

Supported: highway-v0, merge-v0, roundabout-v0, intersection-v0 (highway-env 1.12.1).

Frame. highway-env's (x, y, heading) are used as they are, as a right-handed world frame. That is
consistent: its bicycle model integrates x' = v cos(psi + beta), y' = v sin(psi + beta), so heading
is measured from +x towards +y and the velocity is speed * (cos psi, sin psi). Only its renderer
draws y downwards; seen with y up the world is mirrored (its right-hand traffic looks left-hand),
which changes no kinematics. A positive steering angle turns towards +y (counter-clockwise).

Control. The env is always configured with `ContinuousAction`: an action in [-1, 1]^2 maps linearly
to acceleration in [-5, 5] m/s^2 and front-wheel steering in [-pi/4, pi/4] rad, applied for one
0.1 s step (simulation frequency = policy frequency = 10 Hz). In expert mode the ego is replaced by
highway-env's `IDMVehicle` (IDM car following + MOBIL lane changes, with a route where the env
defines one) and is stepped with no action; a hand-over puts a plain `Vehicle` back in its place,
and the continuous action drives it from there.

Two highway-env quirks handled here, never by editing the package:
- merge-v0 and roundabout-v0 evaluate `action in [0, 2]` in their reward, which raises for an
  ndarray action (already inside `reset()`): the env classes are subclassed so their reward hooks
  see `None` instead of an array.
- intersection-v0 writes IDM constants (jam distance, comfort accelerations) onto the shared
  `IDMVehicle` class when it resets, which would change every later highway env in the process:
  each world resets from the defaults and steps with its own env's values, and both happen inside
  `idm_constants`, which puts the classes back as they were afterwards. So a recording does not
  depend on what ran before it, and the process's `IDMVehicle` is never left changed.

Nothing here changes the process at import: no environment variable is set (the envs are made with
render_mode=None and offscreen rendering, so pygame never opens a window).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from boxplan.extras import environment_kept, require

require("sim")  # before the imports below: a missing package is named with its pip line

with environment_kept():  # highway-env sets PYGAME_HIDE_SUPPORT_PROMPT when imported
    import gymnasium
    import highway_env  # noqa: F401  (registers the envs)
import numpy as np  # noqa: E402
from highway_env import utils as he_utils  # noqa: E402
from highway_env.envs import IntersectionEnv, RoundaboutEnv  # noqa: E402
from highway_env.envs.common.abstract import AbstractEnv  # noqa: E402
from highway_env.road.lane import AbstractLane, LineType, StraightLane  # noqa: E402
from highway_env.road.road import RoadNetwork  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402
from highway_env.vehicle.objects import Obstacle  # noqa: E402

from boxplan.scene.frames import wrap_angle  # noqa: E402
from boxplan.scene.scenario import AgentType, MapFeature, MapType, Scenario  # noqa: E402

SUPPORTED_ENVS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
FREQUENCY_HZ = 10
STEP_S = 1.0 / FREQUENCY_HZ
ACCELERATION_RANGE = (-5.0, 5.0)
"""m/s^2 for action[0] = -1 .. 1 (highway-env's ContinuousAction default)."""
STEERING_RANGE = (-math.pi / 4, math.pi / 4)
"""rad for action[1] = -1 .. 1."""
LANE_SPACING_M = 2.0
"""Arc length between map polyline samples."""
OFF_ROAD_MARGIN_M = 1.0
"""An episode ends off road once the ego centre is this far outside every lane surface. The expert
itself strays up to ~0.75 m outside: roundabout-v0's entries meet its ring with gaps of up to 5.6 m."""

# Config keys a caller may not override: they define the 10 Hz continuous-control contract.
_FIXED_KEYS = ("simulation_frequency", "policy_frequency", "action", "observation")
# The IDM class constants intersection-v0 rewrites, with IDMVehicle's own defaults.
_IDM_DEFAULTS = {"DISTANCE_WANTED": 5.0 + Vehicle.LENGTH, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0}
# Where roundabout-v0 sends its own ego (intersection-v0 takes its config's "destination").
_ROUNDABOUT_DESTINATION = "nxs"


# ----------------------------------------------------------------------------------------------
# Env construction
# ----------------------------------------------------------------------------------------------


class _ArraySafeRewards:
    """Reward hooks that pass `None` for an ndarray action (merge/roundabout test `action in [0, 2]`)."""

    def _reward(self, action: Any) -> float:
        return super()._reward(_discrete_safe(action))  # type: ignore[misc]

    def _rewards(self, action: Any) -> dict[str, float]:
        return super()._rewards(_discrete_safe(action))  # type: ignore[misc]


def _discrete_safe(action: Any) -> Any:
    return None if isinstance(action, np.ndarray) else action


@functools.cache
def _env_class(env_name: str) -> type[AbstractEnv]:
    """The registered env class of `env_name`, subclassed with array-safe reward hooks."""
    entry_point = gymnasium.spec(env_name).entry_point
    if not isinstance(entry_point, str):  # every highway-env id registers a "module:Class" string
        raise TypeError(f"{env_name}: expected a 'module:Class' entry point, got {entry_point!r}")
    module_name, class_name = entry_point.split(":")
    base = getattr(importlib.import_module(module_name), class_name)
    return type(f"ArraySafe{base.__name__}", (_ArraySafeRewards, base), {})


def check_env_name(env_name: str) -> None:
    if env_name not in SUPPORTED_ENVS:
        raise ValueError(f"env_name: expected one of {', '.join(SUPPORTED_ENVS)}, got {env_name!r}")


def env_config(duration_s: float, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The config every world uses: 10 Hz, continuous control, a free observation, `duration_s`."""
    config: dict[str, Any] = {
        "simulation_frequency": FREQUENCY_HZ,
        "policy_frequency": FREQUENCY_HZ,
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        # We read the world ourselves; the default Kinematics observation costs a DataFrame per step.
        "observation": {"type": "AttributesObservation", "attributes": ["time"]},
        "duration": float(duration_s),
        "offscreen_rendering": True,
    }
    for key, value in (overrides or {}).items():
        if key in _FIXED_KEYS:
            raise ValueError(f"config[{key!r}]: fixed by boxplan (10 Hz continuous control), cannot override")
        config[key] = value
    return config


def make_env(env_name: str, duration_s: float = 20.0, config: Mapping[str, Any] | None = None) -> AbstractEnv:
    """A headless (render_mode=None) env of `env_name` at 10 Hz with continuous actions.

    `config` overrides env settings (e.g. {"vehicles_count": 0}); the frequencies, action and
    observation are fixed. Reset it with `reset_env` to get the IDM-constant isolation.
    """
    check_env_name(env_name)
    _check_duration(duration_s)
    with idm_constants([IDMVehicle], {IDMVehicle: dict(_IDM_DEFAULTS)}):  # the env may read them when built
        return _env_class(env_name)(config=env_config(duration_s, config), render_mode=None)


def _check_duration(duration_s: float) -> None:
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s >= STEP_S):
        raise ValueError(f"duration_s: expected a finite number of seconds >= {STEP_S}, got {duration_s!r}")


def _idm_classes(env: AbstractEnv) -> list[type]:
    classes = [IDMVehicle]
    other = he_utils.class_from_path(env.config["other_vehicles_type"])
    if isinstance(other, type) and issubclass(other, IDMVehicle) and other is not IDMVehicle:
        classes.append(other)
    return classes


def _idm_snapshot(env: AbstractEnv) -> dict[type, dict[str, float]]:
    return {cls: {k: getattr(cls, k) for k in _IDM_DEFAULTS} for cls in _idm_classes(env)}


def _apply_idm_constants(profile: Mapping[type, Mapping[str, float]]) -> None:
    for cls, values in profile.items():
        for key, value in values.items():
            setattr(cls, key, value)


def _restore_idm_defaults(env: AbstractEnv) -> None:
    """IDMVehicle's own constants back; its subclasses (none set these) inherit them again."""
    _apply_idm_constants({IDMVehicle: dict(_IDM_DEFAULTS)})
    for cls in _idm_classes(env)[1:]:
        for key in _IDM_DEFAULTS:
            if key in vars(cls):
                delattr(cls, key)


_UNSET = object()


@contextlib.contextmanager
def idm_constants(classes: list[type], profile: Mapping[type, Mapping[str, float]] | None = None) -> Iterator[None]:
    """Inside the block the IDM classes hold `profile` (when given) and whatever the env writes;
    afterwards each class's own attributes are exactly what they were before (set or inherited)."""
    saved = {cls: {k: vars(cls).get(k, _UNSET) for k in _IDM_DEFAULTS} for cls in classes}
    try:
        if profile:
            _apply_idm_constants(profile)
        yield
    finally:
        for cls, values in saved.items():
            for key, value in values.items():
                if value is _UNSET:
                    if key in vars(cls):
                        delattr(cls, key)
                else:
                    setattr(cls, key, value)


def reset_env(env: AbstractEnv, seed: int) -> dict[type, dict[str, float]]:
    """`env.reset(seed=seed)` from IDM defaults; returns the env's IDM constants, for `step_env`.
    The classes are left as they were before the call."""
    with idm_constants(_idm_classes(env)):
        _restore_idm_defaults(env)
        env.reset(seed=int(seed))
        return _idm_snapshot(env)


def step_env(env: AbstractEnv, action: np.ndarray | None, profile: Mapping[type, Mapping[str, float]]) -> None:
    """`env.step(action)` with the env's own IDM constants (`reset_env`'s answer), the classes left
    as they were before the call."""
    with idm_constants(list(profile), profile):
        env.step(action)


def install_expert(env: AbstractEnv) -> IDMVehicle:
    """Replace the ego by an `IDMVehicle` at the same state (in place in the road's vehicle list, so
    the update order is kept), with the env's destination where it has one; returns it."""
    ego = env.vehicle
    expert = IDMVehicle(env.road, ego.position.copy(), heading=float(ego.heading), speed=float(ego.speed))
    destination = _expert_destination(env)
    if destination is not None:
        expert.plan_route_to(destination)
    _replace_ego(env, expert)
    return expert


def install_controlled(env: AbstractEnv) -> Vehicle:
    """Replace the ego by the continuous action's plain `Vehicle` at the same state, holding the
    steering and acceleration it last drove with (in place, like `install_expert`); returns it."""
    ego = env.vehicle
    vehicle = env.action_type.vehicle_class(
        env.road, ego.position.copy(), heading=float(ego.heading), speed=float(ego.speed)
    )
    vehicle.action = {k: float(ego.action[k]) for k in ("steering", "acceleration")}
    _replace_ego(env, vehicle)
    return vehicle


def _replace_ego(env: AbstractEnv, vehicle: Vehicle) -> None:
    ego = env.vehicle
    index = next(i for i, v in enumerate(env.road.vehicles) if v is ego)
    env.road.vehicles[index] = vehicle
    env.controlled_vehicles = [vehicle]


def _expert_destination(env: AbstractEnv) -> str | None:
    if isinstance(env, IntersectionEnv):
        return env.config["destination"] or "o" + str(env.np_random.integers(1, 4))
    if isinstance(env, RoundaboutEnv):
        return _ROUNDABOUT_DESTINATION
    return None


# ----------------------------------------------------------------------------------------------
# Controls
# ----------------------------------------------------------------------------------------------


ROUTE_EDGES = 12
"""Roads the planned route follows at most (a roundabout's ring would otherwise loop)."""


def planned_route(env: AbstractEnv) -> tuple[str, ...]:
    """Lane feature ids of the ego's planned route: every lane of the road the ego is on and of the
    roads after it, along the expert's route to its destination where it has one, then straight on (the
    next road within 90 degrees of the lane's end heading, the straightest first). Lanes of a road are
    all on the route, as nuPlan's route roadblocks are: the expert changes lanes within a road."""
    network = env.road.network
    ego = env.vehicle
    planned = [index[:2] for index in (getattr(ego, "route", None) or [])]
    road = ego.lane_index[:2]
    roads = [road]
    while len(roads) < ROUTE_EDGES:
        nxt = _next_road(network, road, planned)
        if nxt is None or nxt in roads:
            break
        roads.append(nxt)
        road = nxt
    return tuple(lane_feature_id((a, b, i)) for a, b in roads for i in range(len(network.graph[a][b])))


def _next_road(network: RoadNetwork, road: tuple[str, str], planned: list[tuple[str, str]]) -> tuple[str, str] | None:
    if road in planned and planned.index(road) + 1 < len(planned):
        return planned[planned.index(road) + 1]
    lane = network.graph[road[0]][road[1]][0]
    heading = lane.heading_at(lane.length)
    best, turn = None, math.pi / 2
    for to, group in network.graph.get(road[1], {}).items():
        change = abs(wrap_angle(group[0].heading_at(0.0) - heading))
        if change < turn:
            best, turn = (road[1], to), change
    return best


def action_from_controls(acceleration: float, steering: float) -> np.ndarray:
    """Acceleration (m/s^2) and front-wheel steering (rad) -> the env action [2] in [-1, 1], clipped
    to [-5, 5] m/s^2 and [-pi/4, pi/4] rad."""
    if not (math.isfinite(acceleration) and math.isfinite(steering)):
        raise ValueError(f"controls must be finite, got acceleration={acceleration!r}, steering={steering!r}")
    u = np.array([acceleration / ACCELERATION_RANGE[1], steering / STEERING_RANGE[1]], dtype=np.float64)
    return np.clip(u, -1.0, 1.0)


def controls_from_action(action: np.ndarray) -> tuple[float, float]:
    """The env action [2] -> (acceleration m/s^2, steering rad), clipped as the env clips it."""
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
    return float(a[0] * ACCELERATION_RANGE[1]), float(a[1] * STEERING_RANGE[1])


# ----------------------------------------------------------------------------------------------
# Reading the world
# ----------------------------------------------------------------------------------------------


def object_state(obj: Any) -> np.ndarray:
    """[5] (x, y, yaw, vx, vy) of a highway-env vehicle or object at its box centre; yaw wrapped."""
    heading = float(obj.heading)
    speed = float(obj.speed)
    return np.array(
        [
            obj.position[0],
            obj.position[1],
            wrap_angle(heading),
            speed * math.cos(heading),
            speed * math.sin(heading),
        ]
    )


def world_objects(env: AbstractEnv) -> list[Any]:
    """Everything with a box except the ego: the road's vehicles, then its solid obstacles."""
    ego = env.vehicle
    others = [v for v in env.road.vehicles if v is not ego]
    return others + [o for o in env.road.objects if isinstance(o, Obstacle) and o.solid]


def _agent_type(obj: Any) -> AgentType:
    return AgentType.CAR if isinstance(obj, Vehicle) else AgentType.STATIC_OBJECT


class TrackRecorder:
    """Collects ego and agent states step by step. Agents are keyed by object identity (the
    recorder keeps them alive, so an id() is never reused) and numbered in order of appearance."""

    def __init__(self) -> None:
        self._index: dict[Any, int] = {}
        self._ids: list[str] = []
        self._sizes: list[tuple[float, float]] = []
        self._types: list[int] = []
        self._ego: list[np.ndarray] = []
        self._ego_size: np.ndarray | None = None
        self._steps: list[tuple[np.ndarray, np.ndarray]] = []  # per step: agent indices [k], states [k, 5]

    @property
    def num_steps(self) -> int:
        return len(self._ego)

    def record(self, env: AbstractEnv) -> None:
        """Append the current state of `env` as the next step."""
        ego = env.vehicle
        self._ego.append(object_state(ego))
        if self._ego_size is None:
            self._ego_size = np.array([ego.LENGTH, ego.WIDTH], dtype=np.float64)
        objects = world_objects(env)
        indices = np.array([self._agent_index(o) for o in objects], dtype=np.int64)
        states = np.array([object_state(o) for o in objects]).reshape(len(objects), 5)
        self._steps.append((indices, states))

    def _agent_index(self, obj: Any) -> int:
        index = self._index.get(obj)
        if index is None:
            index = self._index[obj] = len(self._ids)
            kind = "vehicle" if isinstance(obj, Vehicle) else "obstacle"
            self._ids.append(f"{kind}-{index}")
            self._sizes.append((float(obj.LENGTH), float(obj.WIDTH)))
            self._types.append(int(_agent_type(obj)))
        return index

    def arrays(self) -> dict[str, Any]:
        """The recorded tracks as Scenario fields (timestamps k * 0.1 s from 0)."""
        if not self._ego:
            raise ValueError("TrackRecorder: nothing recorded yet")
        t, n = len(self._ego), len(self._ids)
        agents = np.zeros((n, t, 5))
        valid = np.zeros((n, t), dtype=bool)
        for step, (indices, states) in enumerate(self._steps):
            agents[indices, step] = states
            valid[indices, step] = True
        return {
            "timestamps": np.arange(t, dtype=np.float64) / FREQUENCY_HZ,
            "ego": np.stack(self._ego),
            "ego_valid": np.ones(t, dtype=bool),
            "ego_size": self._ego_size,
            "agents": agents,
            "agents_valid": valid,
            "agents_size": np.array(self._sizes, dtype=np.float64).reshape(n, 2),
            "agents_type": np.array(self._types, dtype=np.int64),
            "agent_ids": tuple(self._ids),
        }


# ----------------------------------------------------------------------------------------------
# Reading the map
# ----------------------------------------------------------------------------------------------


def lane_feature_id(index: tuple[str, str, int]) -> str:
    return f"lane:{index[0]}>{index[1]}>{index[2]}"


@dataclass(frozen=True)
class _LaneSamples:
    index: tuple[str, str, int]
    lane: AbstractLane
    s: np.ndarray  # [P] arc lengths
    centre: np.ndarray  # [P, 2]
    sides: tuple[np.ndarray, np.ndarray]  # [P, 2] at lateral -w/2 (line_types[0]) and +w/2 (line_types[1])
    box: np.ndarray  # [4] xmin, ymin, xmax, ymax of the lane surface


def _sample_lane(
    index: tuple[str, str, int], lane: AbstractLane, bounds: np.ndarray | None
) -> _LaneSamples | None:
    """The lane sampled every ~2 m along its length, cropped to `bounds` (xmin, ymin, xmax, ymax)."""
    n = max(2, int(math.ceil(lane.length / LANE_SPACING_M)) + 1)
    s = np.linspace(0.0, float(lane.length), n)
    centre = _centre_points(lane, s)
    if bounds is not None:
        inside = np.nonzero(
            (centre[:, 0] >= bounds[0])
            & (centre[:, 1] >= bounds[1])
            & (centre[:, 0] <= bounds[2])
            & (centre[:, 1] <= bounds[3])
        )[0]
        if len(inside) == 0:
            return None
        lo, hi = int(inside[0]), int(inside[-1])
        lo, hi = (lo, hi) if hi > lo else (max(0, lo - 1), min(n - 1, lo + 1))
        s, centre = s[lo : hi + 1], centre[lo : hi + 1]
    half = np.array([lane.width_at(si) / 2.0 for si in s])
    left = np.array([lane.position(si, -hi_) for si, hi_ in zip(s, half)])
    right = np.array([lane.position(si, hi_) for si, hi_ in zip(s, half)])
    both = np.vstack([left, right])
    box = np.concatenate([both.min(axis=0), both.max(axis=0)])
    return _LaneSamples(index, lane, s, centre, (left, right), box)


def _centre_points(lane: AbstractLane, s: np.ndarray) -> np.ndarray:
    """lane.position(s, 0) for every s [P] -> [P, 2]; vectorised for straight lanes (highway-v0's are
    10 km long)."""
    if type(lane) is StraightLane:
        return lane.start[None, :] + s[:, None] * lane.direction[None, :]
    return np.array([lane.position(si, 0.0) for si in s])


def _on_lane_surface(lanes: list[_LaneSamples], skip: _LaneSamples, point: np.ndarray) -> bool:
    """Whether `point` lies on the surface (0 <= s <= length, |r| <= w/2) of a lane other than `skip`."""
    for other in lanes:
        if other is skip:
            continue
        b = other.box
        if not (b[0] <= point[0] <= b[2] and b[1] <= point[1] <= b[3]):
            continue
        s, r = other.lane.local_coordinates(point)
        if 0.0 <= s <= other.lane.length and abs(r) <= other.lane.width_at(s) / 2.0:
            return True
    return False


def _boundary_type(lanes: list[_LaneSamples], sample: _LaneSamples, side: int, probes: int = 16) -> MapType:
    """ROAD_EDGE when most points 1 m beyond this side lie on no other lane, else ROAD_LINE."""
    sign = -1.0 if side == 0 else 1.0
    picks = np.unique(np.linspace(0, len(sample.s) - 1, min(probes, len(sample.s))).round().astype(int))
    hits = 0
    for i in picks:
        s = float(sample.s[i])
        point = np.asarray(sample.lane.position(s, sign * (sample.lane.width_at(s) / 2.0 + 1.0)))
        hits += _on_lane_surface(lanes, sample, point)
    return MapType.ROAD_LINE if hits * 2 > len(picks) else MapType.ROAD_EDGE


def read_map(
    network: RoadNetwork, bounds: np.ndarray | None = None
) -> tuple[tuple[MapFeature, ...], tuple[np.ndarray, ...]]:
    """Map features and drivable areas of a highway-env road network.

    Per lane (`network.graph[from][to][i]`): a LANE feature (centre line [P, 2] sampled every ~2 m via
    `lane.position(s, 0)`, polygon [2P, 2] = side at -w/2 forward + side at +w/2 backward, speed limit,
    entry/exit lanes), and one boundary polyline [P, 2] per side whose line type is drawn (striped or
    continuous): ROAD_EDGE where no other lane lies beyond it, ROAD_LINE otherwise. Drivable areas are
    the lane polygons. `bounds` [4] (xmin, ymin, xmax, ymax) crops lanes to their part inside it
    (highway-v0's lanes are 10 km long).
    """
    lanes = []
    for from_, to_dict in network.graph.items():
        for to_, group in to_dict.items():
            for i, lane in enumerate(group):
                sampled = _sample_lane((from_, to_, i), lane, bounds)
                if sampled is not None:
                    lanes.append(sampled)
    kept = {sample.index[:2] for sample in lanes}
    features: list[MapFeature] = []
    areas: list[np.ndarray] = []
    for sample in lanes:
        polygon = np.vstack([sample.sides[0], sample.sides[1][::-1]])
        from_, to_, _ = sample.index
        entry = tuple(
            lane_feature_id((a, from_, j))
            for a, tos in network.graph.items()
            if from_ in tos and (a, from_) in kept
            for j in range(len(tos[from_]))
        )
        exits = tuple(
            lane_feature_id((to_, b, j))
            for b, group in network.graph.get(to_, {}).items()
            if (to_, b) in kept
            for j in range(len(group))
        )
        limit = sample.lane.speed_limit
        features.append(
            MapFeature(
                id=lane_feature_id(sample.index),
                type=MapType.LANE,
                polyline=sample.centre,
                polygon=polygon,
                speed_limit=None if limit is None else float(limit),
                entry_lanes=entry,
                exit_lanes=exits,
            )
        )
        areas.append(polygon)
        for side in (0, 1):
            if sample.lane.line_types[side] == LineType.NONE:
                continue
            kind = _boundary_type(lanes, sample, side)
            name = "left" if side == 0 else "right"
            features.append(
                MapFeature(
                    id=f"{lane_feature_id(sample.index)}:{name}", type=kind, polyline=sample.sides[side]
                )
            )
    return tuple(features), tuple(areas)


def on_any_lane(network: RoadNetwork, position: np.ndarray, margin: float = 0.0) -> bool:
    """Whether `position` [2] lies on some lane's surface grown by `margin` metres
    (-margin <= s <= length + margin, |r| <= w/2 + margin); with margin 0, inside the drivable areas
    `read_map` writes. (highway-env's own `on_road` asks only the closest lane.)"""
    for to_dict in network.graph.values():
        for group in to_dict.values():
            for lane in group:
                s, r = lane.local_coordinates(position)
                if -margin <= s <= lane.length + margin and abs(r) <= lane.width_at(s) / 2.0 + margin:
                    return True
    return False


def at_dead_end(env: AbstractEnv) -> bool:
    """Whether the ego is at the end of its lane and no lane leaving the end node goes on the same way
    (within 90 degrees): highway-env would otherwise drive it off the map or, in intersection-v0, turn
    it back onto the incoming lane beside it. (Entries join roundabout-v0's ring 5.6 m and 0.8 rad off.)"""
    ego = env.vehicle
    network = env.road.network
    lane = network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    if s <= lane.length - Vehicle.LENGTH / 2:
        return False
    heading = lane.heading_at(lane.length)
    for group in network.graph.get(ego.lane_index[1], {}).values():
        for nxt in group:
            if abs(wrap_angle(nxt.heading_at(0.0) - heading)) < math.pi / 2:
                return False
    return True


# ----------------------------------------------------------------------------------------------
# The world
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepInfo:
    """After a step: time since reset, whether the ego crashed, whether its centre is on some lane's
    surface (inside the recorded drivable areas), and why the episode ended (None while it runs)."""

    time_s: float
    crashed: bool
    on_road: bool
    end_reason: str | None


class HighwayWorld:
    """One highway-env env, reset per episode, stepped at 0.1 s and recorded into a Scenario.

    expert=True: the ego is highway-env's IDMVehicle and `step()` takes no action; `hand_over()` then
    gives the ego to external control for the rest of the episode (until the next reset).
    expert=False: the ego is a plain kinematic bicycle driven by `step(action)` or `step_controls(a, delta)`.
    An episode ends on an ego crash, when the ego leaves the road or reaches a dead end
    (`stop_off_road`), or after `duration_s`; the env's own terminations (merge-v0 past x = 370 m,
    intersection-v0 arrival) are ignored. The map is read once per reset, cropped to the initial
    agents' box grown by `map_margin_m` plus the distance at the top speed in `duration_s`.
    """

    def __init__(
        self,
        env_name: str,
        *,
        expert: bool = False,
        duration_s: float = 20.0,
        config: Mapping[str, Any] | None = None,
        map_margin_m: float = 100.0,
        stop_off_road: bool = True,
    ) -> None:
        self.env_name = env_name
        self.expert = expert  # whether highway-env's expert drives the ego now; reset restores it
        self._starts_expert = expert
        self._handed_over_at: int | None = None
        self.duration_s = float(duration_s)
        self.map_margin_m = float(map_margin_m)
        self.stop_off_road = stop_off_road
        self.env = make_env(env_name, duration_s, config)
        self.seed: int | None = None
        self._max_steps = int(round(self.duration_s * FREQUENCY_HZ))
        self._idm: dict[type, dict[str, float]] = {}
        self._recorder = TrackRecorder()
        self._map: tuple[tuple[MapFeature, ...], tuple[np.ndarray, ...]] = ((), ())
        self._end_reason: str | None = None
        self._steps = 0
        self._route: tuple[str, ...] = ()

    def reset(self, seed: int) -> StepInfo:
        """Start an episode from `seed` and record its first state."""
        self.seed = int(seed)
        self._idm = reset_env(self.env, self.seed)
        self.expert = self._starts_expert
        self._handed_over_at = None
        if self.expert:
            install_expert(self.env)
        self._route = planned_route(self.env)
        self._recorder = TrackRecorder()
        self._recorder.record(self.env)
        self._map = read_map(self.env.road.network, self._map_bounds())
        self._steps = 0
        self._end_reason = None
        return self._info()

    def _map_bounds(self) -> np.ndarray:
        points = np.array([self.env.vehicle.position] + [o.position for o in world_objects(self.env)])
        grow = self.map_margin_m + Vehicle.MAX_SPEED * self.duration_s
        return np.concatenate([points.min(axis=0) - grow, points.max(axis=0) + grow])

    @property
    def ego(self) -> Vehicle:
        return self.env.vehicle

    @property
    def steps(self) -> int:
        """Steps taken since the last reset."""
        return self._steps

    @property
    def time_s(self) -> float:
        return self._steps / FREQUENCY_HZ

    @property
    def steering(self) -> float:
        """The front-wheel steering angle (rad) the ego drove its last step with (no steering lag)."""
        return float(self.ego.action["steering"])

    @property
    def handed_over_at(self) -> int | None:
        """The step at which `hand_over()` took the ego from the expert, None if it has not."""
        return self._handed_over_at

    @property
    def done(self) -> bool:
        return self._end_reason is not None

    @property
    def end_reason(self) -> str | None:
        """'crash', 'off_road', 'dead_end' or 'duration' once the episode is over, else None."""
        return self._end_reason

    def step(self, action: np.ndarray | None = None) -> StepInfo:
        """Advance 0.1 s: the expert drives itself (action must be None); otherwise `action` [2] in
        [-1, 1] (acceleration, steering), see `action_from_controls`."""
        if self.seed is None:
            raise RuntimeError("HighwayWorld.step: call reset(seed) first")
        if self.done:
            raise RuntimeError(f"HighwayWorld.step: the episode is over ({self._end_reason})")
        if self.expert and action is not None:
            raise ValueError("action: the expert ego drives itself, pass None")
        if not self.expert:
            action = self._check_action(action)
        step_env(self.env, action, self._idm)
        self._steps += 1
        self._recorder.record(self.env)
        self._end_reason = self._why_over()
        return self._info()

    def hand_over(self) -> Vehicle:
        """From now on the ego takes actions: highway-env's expert, which drove it since the reset, is
        replaced by a plain kinematic bicycle at the same state (same place in the update order), so
        the episode goes on from where the expert left it. Returns the new ego."""
        if not self.expert:
            raise RuntimeError("HighwayWorld.hand_over: the ego is not driven by the expert")
        if self.seed is None or self.done:
            raise RuntimeError("HighwayWorld.hand_over: no episode is running (call reset(seed) first)")
        self.expert = False
        self._handed_over_at = self._steps
        return install_controlled(self.env)

    def step_controls(self, acceleration: float, steering: float) -> StepInfo:
        """Advance 0.1 s with acceleration (m/s^2) and front-wheel steering (rad) for the ego."""
        return self.step(action_from_controls(acceleration, steering))

    @staticmethod
    def _check_action(action: np.ndarray | None) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64) if action is not None else None
        if a is None or a.shape != (2,) or not np.all(np.isfinite(a)):
            shape = None if a is None else a.shape
            raise ValueError(
                f"action: expected a finite array of shape [2] (acceleration, steering) in [-1, 1], got {shape}"
            )
        return a

    def _why_over(self) -> str | None:
        ego = self.ego
        if ego.crashed:
            return "crash"
        if self.stop_off_road and not on_any_lane(self.env.road.network, ego.position, OFF_ROAD_MARGIN_M):
            return "off_road"
        if self.stop_off_road and at_dead_end(self.env):
            return "dead_end"
        if self._steps >= self._max_steps:
            return "duration"
        return None

    def _info(self) -> StepInfo:
        ego = self.ego
        on_road = on_any_lane(self.env.road.network, ego.position)
        return StepInfo(self.time_s, bool(ego.crashed), on_road, self._end_reason)

    def close(self) -> None:
        self.env.close()

    def run_expert(self) -> str:
        """Step the expert until the episode ends; returns the end reason."""
        if not self.expert:
            raise RuntimeError("HighwayWorld.run_expert: this world was made with expert=False")
        while not self.done:
            self.step()
        return str(self._end_reason)

    def scenario(self, scenario_id: str | None = None, metadata: Mapping[str, Any] | None = None) -> Scenario:
        """Everything recorded since the last reset, as a Scenario (valid at every recorded step)."""
        if self.seed is None:
            raise RuntimeError("HighwayWorld.scenario: call reset(seed) first")
        features, areas = self._map
        info = {
            "env": self.env_name,
            "reset_seed": self.seed,
            "expert": "highway_env IDMVehicle" if self._starts_expert else None,
            "expert_until_step": self._handed_over_at,
            "end_reason": self._end_reason,
            "crashed": bool(self.ego.crashed),
            "highway_env_version": highway_env.__version__,
            "frame": "highway-env x, y, heading as-is (heading from +x towards +y)",
        }
        info.update(metadata or {})
        return Scenario(
            scenario_id=scenario_id or f"highway-env/{self.env_name}/reset-seed-{self.seed}",
            source=f"highway-env:{self.env_name}",
            map_features=features,
            drivable_areas=areas,
            metadata=info,
            route=self._route,
            **self._recorder.arrays(),
        )
