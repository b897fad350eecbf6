"""Scenario: one recorded or simulated drive in the world frame (numpy, fixed step, 10 Hz by default).

Every reader (ScenarioNet pickle, Argoverse 2, highway-env) produces this and nothing else. All boxes
(ego and agents) are referenced at their geometric centre. Construction validates shapes, dtypes,
finiteness where valid and increasing timestamps; a violation raises `ScenarioError` naming the field
and the expected shape.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class ScenarioError(ValueError):
    """A scenario (or the file it came from) breaks the Scenario contract."""


class AgentType(IntEnum):
    """Agent classes shared by all readers (fine enough for the paper's 10 detector classes)."""

    UNKNOWN = 0
    CAR = 1
    TRUCK = 2
    BUS = 3
    TRAILER = 4
    CONSTRUCTION_VEHICLE = 5
    PEDESTRIAN = 6
    BICYCLE = 7
    MOTORCYCLE = 8
    TRAFFIC_CONE = 9
    BARRIER = 10
    STATIC_OBJECT = 11


NUM_AGENT_TYPES = len(AgentType)
STATIC_AGENT_TYPES = frozenset({AgentType.TRAFFIC_CONE, AgentType.BARRIER, AgentType.STATIC_OBJECT})
VULNERABLE_AGENT_TYPES = frozenset({AgentType.PEDESTRIAN, AgentType.BICYCLE, AgentType.MOTORCYCLE})


class MapType(IntEnum):
    """Map element types. Lanes are centre lines; lane and road boundaries are separate polylines."""

    LANE = 0
    LANE_BOUNDARY = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    CROSSWALK = 4
    STOP_LINE = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7
    OTHER = 8


NUM_MAP_TYPES = len(MapType)


class TrafficLightState(IntEnum):
    UNKNOWN = 0
    GREEN = 1
    YELLOW = 2
    RED = 3


@dataclass(frozen=True)
class MapFeature:
    """One typed map element in the world frame.

    polyline: [P, 2] float64 (a centre line, line or edge; a polygon's outline for area features).
    polygon: [Q, 2] float64 or None (a lane's surface or a crosswalk's area, where the source has it).
    speed_limit: m/s or None.
    """

    id: str
    type: MapType
    polyline: np.ndarray
    polygon: np.ndarray | None = None
    speed_limit: float | None = None
    entry_lanes: tuple[str, ...] = ()
    exit_lanes: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrafficLight:
    """A traffic light controlling `lane_id`; state per scenario step.

    position: [2] float64 or None. state: [T] int8 of TrafficLightState.
    """

    lane_id: str
    position: np.ndarray | None
    state: np.ndarray


@dataclass(frozen=True)
class Scenario:
    """A drive in the world frame at a fixed step.

    timestamps:    [T] float64 seconds, strictly increasing.
    ego:           [T, 5] float64 (x, y, yaw, vx, vy) of the ego's box centre.
    ego_valid:     [T] bool.
    ego_size:      [2] float64 (length, width) in metres.
    agents:        [N, T, 5] float64 (x, y, yaw, vx, vy); arbitrary where not valid.
    agents_valid:  [N, T] bool.
    agents_size:   [N, 2] float64 (length, width).
    agents_type:   [N] int64 of AgentType.
    agent_ids:     N strings.
    map_features:  typed polylines and polygons.
    drivable_areas: polygons, each [Q, 2] float64.
    traffic_lights: per controlled lane, where the source has them.
    route:         ids of the LANE map features on the ego's route (boxplan.scene.route), None where the
                   source names none. Simulators keep it: `with_tracks` copies it.
    """

    scenario_id: str
    source: str
    timestamps: np.ndarray
    ego: np.ndarray
    ego_valid: np.ndarray
    ego_size: np.ndarray
    agents: np.ndarray
    agents_valid: np.ndarray
    agents_size: np.ndarray
    agents_type: np.ndarray
    agent_ids: tuple[str, ...]
    map_features: tuple[MapFeature, ...] = ()
    drivable_areas: tuple[np.ndarray, ...] = ()
    traffic_lights: tuple[TrafficLight, ...] = ()
    metadata: dict = field(default_factory=dict)
    route: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        _validate_tracks(self)
        _validate_map(self)
        if self.route is not None and (
            not isinstance(self.route, tuple) or not all(isinstance(r, str) for r in self.route)
        ):
            _fail(self, "route", "None or a tuple of map feature ids", type(self.route).__name__)

    def with_tracks(self, validate: bool = True, **arrays: np.ndarray) -> Scenario:
        """A copy with new track arrays (ego, ego_valid, agents, agents_valid, ...), validating only those:
        the map, already validated, is shared. For simulators that update the tracks every step.

        validate=False skips the check (about 1 ms on a nuScenes log): for a simulator's inner loop,
        which then calls `validate_tracks` on its last scene once."""
        allowed = {"timestamps", "ego", "ego_valid", "ego_size", "agents", "agents_valid", "agents_size",
                   "agents_type", "agent_ids"}  # fmt: skip
        unknown = sorted(set(arrays) - allowed)
        if unknown:
            raise ValueError(f"with_tracks: not track fields: {unknown}")
        new = copy.copy(self)
        for name, value in arrays.items():
            object.__setattr__(new, name, value)
        if validate:
            _validate_tracks(new)
        return new

    def validate_tracks(self) -> None:
        """Raise ValueError, naming the field, unless the track arrays are well formed (as on construction)."""
        _validate_tracks(self)

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agents.shape[0])

    @property
    def dt(self) -> float:
        """Mean step in seconds (readers resample to a fixed step)."""
        if self.num_steps < 2:
            return 0.1
        return float((self.timestamps[-1] - self.timestamps[0]) / (self.num_steps - 1))

    def index_at(self, t: float) -> int:
        """The step whose timestamp is nearest `t` (seconds, same clock as `timestamps`).

        Raises ScenarioError for a time outside the log (over half a step before its first or after its
        last step): a plan or a picture asked for another time is never moved to the log's end."""
        ts = self.timestamps
        half = 0.5 * float(np.min(np.diff(ts))) if len(ts) > 1 else 0.0
        if not (np.isfinite(t) and ts[0] - half <= t <= ts[-1] + half):
            raise ScenarioError(
                f"scenario {self.scenario_id!r} (from {self.source}): time {t!r} s is outside the log "
                f"({ts[0]:.2f} to {ts[-1]:.2f} s)"
            )
        return int(np.argmin(np.abs(ts - t)))


def _fail(scenario: Scenario, name: str, expected: str, got: object) -> None:
    raise ScenarioError(
        f"scenario {scenario.scenario_id!r} (from {scenario.source}): field '{name}' must be {expected}, got {got}"
    )


def _check_array(s: Scenario, name: str, shape: tuple, kind: str) -> np.ndarray:
    """Check `getattr(s, name)` is an ndarray of dtype kind `kind` and `shape` (None = any size)."""
    a = getattr(s, name)
    expected = f"an array of shape {_shape_text(shape)} and dtype kind '{kind}'"
    if not isinstance(a, np.ndarray):
        _fail(s, name, expected, type(a).__name__)
    if a.ndim != len(shape) or any(e is not None and e != g for e, g in zip(shape, a.shape)):
        _fail(s, name, expected, f"shape {a.shape}")
    if a.dtype.kind != kind:
        _fail(s, name, expected, f"dtype {a.dtype}")
    return a


def _shape_text(shape: tuple) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _validate_tracks(s: Scenario) -> None:
    ts = _check_array(s, "timestamps", (None,), "f")
    t = ts.shape[0]
    if t < 1:
        _fail(s, "timestamps", "non-empty", "0 steps")
    if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
        _fail(s, "timestamps", "finite and strictly increasing", "a non-increasing or non-finite series")
    ego = _check_array(s, "ego", (t, 5), "f")
    ego_valid = _check_array(s, "ego_valid", (t,), "b")
    if not ego_valid.any():
        _fail(s, "ego_valid", "true at one step at least", "no valid step")
    if not np.all(np.isfinite(ego[ego_valid])):
        _fail(s, "ego", f"[{t}, 5] finite where ego_valid", "NaN or inf at a valid step")
    size = _check_array(s, "ego_size", (2,), "f")
    if not np.all(np.isfinite(size)) or np.any(size <= 0):
        _fail(s, "ego_size", "[2] positive (length, width)", size)
    agents = _check_array(s, "agents", (None, t, 5), "f")
    n = agents.shape[0]
    valid = _check_array(s, "agents_valid", (n, t), "b")
    if not np.all(np.isfinite(agents[valid])):
        _fail(s, "agents", f"[{n}, {t}, 5] finite where agents_valid", "NaN or inf at a valid step")
    sizes = _check_array(s, "agents_size", (n, 2), "f")
    if not np.all(np.isfinite(sizes)) or np.any(sizes <= 0):
        _fail(s, "agents_size", f"[{n}, 2] positive (length, width)", "a non-positive or non-finite size")
    types = _check_array(s, "agents_type", (n,), "i")
    if n and (types.min() < 0 or types.max() >= NUM_AGENT_TYPES):
        _fail(s, "agents_type", f"[{n}] values of AgentType (0..{NUM_AGENT_TYPES - 1})", "out-of-range values")
    if len(s.agent_ids) != n:
        _fail(s, "agent_ids", f"{n} ids", len(s.agent_ids))
    for light in s.traffic_lights:
        if light.state.shape != (t,):
            _fail(s, f"traffic_lights[{light.lane_id}].state", f"[{t}]", light.state.shape)


def _validate_map(s: Scenario) -> None:
    for feature in s.map_features:
        _validate_polyline(s, f"map_features[{feature.id}].polyline", feature.polyline)
        if feature.polygon is not None:
            _validate_polyline(s, f"map_features[{feature.id}].polygon", feature.polygon)
    for i, area in enumerate(s.drivable_areas):
        _validate_polyline(s, f"drivable_areas[{i}]", area, min_points=3)


def _validate_polyline(s: Scenario, name: str, a: object, min_points: int = 1) -> None:
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < min_points:
        _fail(s, name, f"an array of shape [P >= {min_points}, 2]", getattr(a, "shape", type(a).__name__))
    if not np.all(np.isfinite(a)):
        _fail(s, name, "finite", "NaN or inf")
