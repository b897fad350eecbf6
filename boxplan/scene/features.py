"""PlanningSample -> padded feature arrays -> Batch.

Two agent representations:
- `bev`: x, y, cos yaw, sin yaw, vx, vy, length, width, type one-hot (ego frame at t0).
- `image_boxes` (the default, the paper's input): class + 2D mosaic box (class, x_tl, y_tl, w, h), each
  history step seen from the ego's own pose at that step through the 8-camera rig, then through the
  detector model and ByteTrack (boxplan.perception.detection_model). Agent rows are then tracks: row n
  of `agents` is track n while row n of `agents_future` (the collision loss's logged boxes) is logged
  object n; both are padded to the larger count.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from boxplan.checks import bool_field, choice_field, float_field, int_field, read_toml
from boxplan.kinematics.derivatives import curvature_of, step_along
from boxplan.perception.detection_model import DetectionModelConfig
from boxplan.perception.noise import NoiseConfig
from boxplan.perception.tracker import TrackerConfig
from boxplan.scene.batch import MAP_FEATURES, ROUTE_PATH_POINTS, ROUTE_PATH_SPACING, Batch
from boxplan.scene.samples import PlanningSample, SampleConfig, densify
from boxplan.scene.scenario import NUM_AGENT_TYPES, MapType

AGENT_REPRS = ("bev", "image_boxes")
BEV_FEATURES = 8 + NUM_AGENT_TYPES
IMAGE_BOX_FEATURES = 5
EGO_FIT_WINDOW = 1.5
"""Seconds of ego history that `ego_state` fits its lines to (FeatureConfig.ego_fit_window)."""


@dataclass(frozen=True)
class FeatureConfig:
    """Sample geometry plus the agent representation: together, the identity of a feature cache."""

    sample: SampleConfig = field(default_factory=SampleConfig)
    agent_repr: str = "image_boxes"
    detector: DetectionModelConfig = field(default_factory=DetectionModelConfig)
    """The detector model between the projection and the features (`image_boxes`; enabled False:
    perfect projected boxes with the logged identities)."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """ByteTrack's thresholds, assigning the identities of the detector model's boxes."""
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    """Ablation knobs on perfect boxes (`image_boxes` with the detector model off): jitter, missed
    detections, id switches."""
    noise_seed: int = 0
    ego_fit_window: float = EGO_FIT_WINDOW
    """Seconds of valid ego history behind the ego state's speed, acceleration and yaw rate (`ego_state`)."""
    route: bool = False
    """Add an "on the route" channel to every map point: 1 on the lanes of Scenario.route, else 0; and
    follow the route's lanes ahead of the ego in Batch.route_path (`route_path`; else straight ahead),
    the path of ModelConfig.prior = "route"."""

    def __post_init__(self) -> None:
        if not isinstance(self.sample, SampleConfig):
            raise ValueError(f"FeatureConfig.sample must be a SampleConfig, got {self.sample!r}")
        if not isinstance(self.noise, NoiseConfig):
            raise ValueError(f"FeatureConfig.noise must be a NoiseConfig, got {self.noise!r}")
        if not isinstance(self.detector, DetectionModelConfig):
            raise ValueError(f"FeatureConfig.detector must be a DetectionModelConfig, got {self.detector!r}")
        if not isinstance(self.tracker, TrackerConfig):
            raise ValueError(f"FeatureConfig.tracker must be a TrackerConfig, got {self.tracker!r}")
        choice_field(self, "agent_repr", AGENT_REPRS)
        if self.noise != NoiseConfig() and self.agent_repr != "image_boxes":
            raise ValueError("FeatureConfig.noise applies to agent_repr 'image_boxes' only")
        if self.noise != NoiseConfig() and self.tracked:
            raise ValueError("FeatureConfig.noise perturbs perfect boxes: set detector.enabled = false to use it")
        int_field(self, "noise_seed", low=0)
        float_field(self, "ego_fit_window", above=0.0)
        bool_field(self, "route")

    @property
    def tracked(self) -> bool:
        """Agents are the detector model's boxes grouped by ByteTrack (not the logged objects)."""
        return self.agent_repr == "image_boxes" and self.detector.enabled

    @property
    def agent_features(self) -> int:
        """Fa, the size of the last axis of Batch.agents."""
        return BEV_FEATURES if self.agent_repr == "bev" else IMAGE_BOX_FEATURES

    @property
    def map_features(self) -> int:
        """Fm, the size of the last axis of Batch.map_points (x, y, tangent, and the route flag)."""
        return MAP_FEATURES + int(self.route)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sample"]["map_types"] = [int(t) for t in self.sample.map_types]
        for name in ("false_positive_size_px", "false_positive_score"):  # as JSON reads them back
            d["detector"][name] = list(d["detector"][name])
        return d

    @staticmethod
    def from_dict(d: dict[str, Any], where: str = "feature config") -> FeatureConfig:
        """From `to_dict`'s layout ({"sample": {...}, "agent_repr": ...}); unknown keys are refused, and a
        bad value is refused naming `where` and the field."""
        tables = {"": d, "sample": d.get("sample", {}) if isinstance(d, dict) else None}
        kinds = {"noise": NoiseConfig, "detector": DetectionModelConfig, "tracker": TrackerConfig}
        for name in kinds:
            tables[name] = d.get(name, {}) if isinstance(d, dict) else None
        for name, table in tables.items():
            if not isinstance(table, dict):
                raise ValueError(f"{where}{' ' + name if name else ''} must be a table, got {table!r}")
        sample = tables["sample"]
        top = {"sample", "agent_repr", "noise_seed", "ego_fit_window", "route", *kinds}
        unknown = sorted(set(d) - top)
        unknown += [f"sample.{k}" for k in sorted(set(sample) - {f.name for f in fields(SampleConfig)})]
        for name, kind in kinds.items():
            unknown += [f"{name}.{k}" for k in sorted(set(tables[name]) - {f.name for f in fields(kind)})]
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}")
        try:
            return FeatureConfig(
                sample=SampleConfig(**sample),
                agent_repr=d.get("agent_repr", "image_boxes"),
                detector=DetectionModelConfig(**tables["detector"]),
                tracker=TrackerConfig(**tables["tracker"]),
                noise=NoiseConfig(**tables["noise"]),
                noise_seed=d.get("noise_seed", 0),
                ego_fit_window=d.get("ego_fit_window", EGO_FIT_WINDOW),
                route=d.get("route", False),
            )
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from e

    @staticmethod
    def from_toml(path: str | Path) -> FeatureConfig:
        """From the `[features]` table of a TOML file (`agent_repr`, and a `[features.sample]` table)."""
        return FeatureConfig.from_dict(read_toml(path).get("features", {}), f"{path} [features]")


def ego_features(sample: PlanningSample) -> np.ndarray:
    """[H, 6] x, y, cos yaw, sin yaw, vx, vy; zero where invalid."""
    s = sample.ego_history
    out = np.stack([s[:, 0], s[:, 1], np.cos(s[:, 2]), np.sin(s[:, 2]), s[:, 3], s[:, 4]], axis=-1)
    return np.where(sample.ego_history_valid[:, None], out, 0.0)


def ego_state(sample: PlanningSample, dt: float, window: float = EGO_FIT_WINDOW) -> np.ndarray:
    """[4] speed, longitudinal acceleration, yaw rate and curvature at t0, fitted to the valid history tail.

    Least-squares lines through the last `window` seconds of valid poses: through the step speeds
    (each step's displacement on its mid-step heading, at the step's midpoint) for speed and
    acceleration at t0, through the unwrapped heading for the yaw rate. Logged poses jitter: on the
    shared nuScenes logs, finite differences at t0 put |acceleration| above 35 m/s^2 in 1 % of the
    steps (420 at most), the lines over 1.5 s under 2.7 m/s^2 (6.9 at most). The refiner starts
    every plan from this acceleration, and its first jerk is measured from it.
    """
    valid = sample.ego_history_valid
    run = int(np.argmin(valid[::-1])) if not valid.all() else len(valid)
    n = min(run, max(3, int(round(window / dt)) + 1))
    if n < 3:
        speed = float(np.hypot(*sample.ego_history[-1, 3:5]))
        return np.array([speed, 0.0, 0.0, 0.0])
    poses = sample.ego_history[len(valid) - n :, :3]
    yaw = np.unwrap(poses[:, 2])
    speed, accel = _line_at_end(step_along(poses, yaw) / dt, dt, 0.5)
    _, yaw_rate = _line_at_end(yaw, dt, 0.0)
    return np.array([speed, accel, yaw_rate, curvature_of(yaw_rate, speed)], dtype=np.float64)


def _line_at_end(values: np.ndarray, dt: float, offset: float) -> tuple[float, float]:
    """Least-squares line through `values` [n] at times (i - n + 1 - offset) dt (the last `offset` steps
    before t0) -> (its value at t0, its slope)."""
    t = (np.arange(len(values)) - (len(values) - 1) - offset) * dt
    tc, vc = t - t.mean(), values - values.mean()
    slope = float(tc @ vc / (tc @ tc))
    return float(values.mean() - slope * t.mean()), slope


def bev_agent_features(sample: PlanningSample) -> np.ndarray:
    """[N, H, 8 + NUM_AGENT_TYPES]; zero where invalid."""
    s = sample.agents_history
    n, h = s.shape[:2]
    size = np.broadcast_to(sample.agents_size[:, None, :], (n, h, 2))
    onehot = np.zeros((n, h, NUM_AGENT_TYPES))
    onehot[np.arange(n), :, sample.agents_type] = 1.0
    out = np.concatenate(
        [s[..., :2], np.cos(s[..., 2:3]), np.sin(s[..., 2:3]), s[..., 3:5], size, onehot], axis=-1
    )
    return np.where(sample.agents_history_valid[..., None], out, 0.0)


def image_box_agent_features(
    sample: PlanningSample, config: FeatureConfig, report: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[K, H, 5] mosaic boxes, [K, H] visibility and [K] AgentType (see boxplan.scene.image_boxes): K
    tracks with the detector model on, else the N logged objects (and their logged types). `report`: a
    `PerceptionReport` to add the sample's switches and misses to."""
    from boxplan.scene.image_boxes import image_box_features, tracked_box_features

    if config.tracked:
        tracked = tracked_box_features(
            sample, config.detector, config.tracker, config.noise_seed, config.sample.max_agents
        )
        if report is not None:
            report.add(tracked)
        return tracked.features, tracked.visible, tracked.agent_type
    feats, vis = image_box_features(sample, config.noise, config.noise_seed)
    return feats, vis, sample.agents_type


def map_features(sample: PlanningSample, route: bool = False) -> np.ndarray:
    """[M, P, 4 + route] x, y, the unit tangent along the element and, with `route`, 1 on the lanes of
    the route (PlanningSample.map_on_route); zero where invalid."""
    pts = sample.map_polylines
    if pts.shape[1] > 1:
        tangent = np.gradient(pts, axis=1)
    else:
        tangent = np.zeros_like(pts)
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 1e-9)
    parts = [pts, tangent]
    if route:
        on = sample.map_on_route if sample.map_on_route is not None else np.zeros(len(pts), dtype=bool)
        parts.append(np.broadcast_to(on[:, None, None], pts.shape[:2] + (1,)).astype(np.float64))
    return np.where(sample.map_valid[..., None], np.concatenate(parts, axis=-1), 0.0)


ROUTE_START_RADIUS = 4.0
"""m: the ego is on the route where a route lane's centre line passes this close (a lane and a bit)."""
ROUTE_JOIN_RADIUS = 4.0
"""m: the next route lane is one that passes this close to where the current one ends (its successor
starts there; after a lane change the lane beside it)."""
ROUTE_GAP_RADIUS = 8.0
"""m: where no route lane goes on within ROUTE_JOIN_RADIUS, one that starts within this of the end (a
highway-env roundabout's entry lane ends 5.6 m from the ring lane it joins)."""
ROUTE_PATH_MAX_ANGLE = np.pi / 4
"""A route lane is followed only where it runs within this angle of the way the path goes."""
ROUTE_BLEND_M = 10.0
"""m of path over which the ego's own offset from the centre line fades to zero (the path starts at the
ego and joins the centre line)."""


def route_path(
    sample: PlanningSample, points: int = ROUTE_PATH_POINTS, spacing: float = ROUTE_PATH_SPACING
) -> np.ndarray:
    """[R, 2] the path ahead along the sample's route lanes (LANE elements with map_on_route), in the ego
    frame at t0, from the origin, points `spacing` apart by arc length.

    The walk starts on the route lane nearest the ego (within ROUTE_START_RADIUS, running the ego's way),
    follows it to its end, then the nearest unvisited route lane near that end (ROUTE_JOIN_RADIUS, or
    ROUTE_GAP_RADIUS where none is that near) running on the same way, and so on; the ego's offset from the first centre line fades out over
    ROUTE_BLEND_M. Where the lanes end (the map crop) the path goes on straight along its last
    direction; with no route lane near the ego it is straight ahead along +x. Only the map and the
    route's lane ids are read, never the logged future.
    """
    lanes = []
    if sample.map_on_route is not None:
        for line, valid, kind, on in zip(sample.map_polylines, sample.map_valid, sample.map_types, sample.map_on_route):
            if on and kind == MapType.LANE and valid.sum() >= 2:
                lanes.append(_dedup(line[valid]))
    centre = _route_centreline([lane for lane in lanes if len(lane) >= 2], points * spacing)
    if centre is None:
        return straight_ahead(points, spacing)
    centre = densify(centre, 0.5 * spacing)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(centre, axis=0).T))])
    fade = np.clip(1.0 - arc / ROUTE_BLEND_M, 0.0, 1.0)
    return _resample_ahead(centre - centre[0] * fade[:, None], points, spacing)


def straight_ahead(points: int = ROUTE_PATH_POINTS, spacing: float = ROUTE_PATH_SPACING) -> np.ndarray:
    """[R, 2] the path along +x from the origin (no route to follow)."""
    return np.stack([np.arange(points) * spacing, np.zeros(points)], axis=-1)


def _dedup(line: np.ndarray) -> np.ndarray:
    """`line` [P, 2] without points that repeat the one before."""
    keep = np.concatenate([[True], np.hypot(*np.diff(line, axis=0).T) > 1e-6])
    return line[keep]


def _project(line: np.ndarray, point: np.ndarray) -> tuple[int, np.ndarray, float, np.ndarray]:
    """The nearest point of polyline `line` [P, 2] to `point` [2]: (its segment index, the point [2], its
    distance, the segment's unit direction [2])."""
    a, d = line[:-1], np.diff(line, axis=0)
    length2 = np.maximum((d * d).sum(axis=1), 1e-12)
    u = np.clip(((point - a) * d).sum(axis=1) / length2, 0.0, 1.0)
    near = a + u[:, None] * d
    dist = np.hypot(*(near - point).T)
    j = int(np.argmin(dist))
    return j, near[j], float(dist[j]), d[j] / np.sqrt(length2[j])


def _route_centreline(lanes: list[np.ndarray], length: float) -> np.ndarray | None:
    """The chained centre line [K, 2] from the ego's projection onto the nearest route lane, up to about
    `length` m where the lanes reach that far; None when no lane is near the ego (see route_path).

    Where several route lanes go on from one place (a junction the log passes twice, or a connector
    that shares a lane's first metres), the one the route goes on furthest through is taken, then the
    nearest."""
    pieces = _chain(lanes, np.zeros(2), np.array([1.0, 0.0]), ROUTE_START_RADIUS, length, frozenset())[1]
    return _dedup(np.vstack(pieces)) if pieces else None


def _chain(
    lanes: list[np.ndarray], here: np.ndarray, heading: np.ndarray, radius: float, length: float,
    visited: frozenset[int],
) -> tuple[float, list[np.ndarray]]:
    """(length, pieces [K_i, 2]) of the longest walk along unvisited `lanes` from `here` (within
    `radius`, running within ROUTE_PATH_MAX_ANGLE of unit `heading`), stopping once `length` is reached."""
    min_cos = np.cos(ROUTE_PATH_MAX_ANGLE)
    options = []
    for i, lane in enumerate(lanes):
        if i in visited:
            continue
        j, point, dist, direction = _project(lane, here)
        if dist <= radius and direction @ heading >= min_cos and np.hypot(*(lane[-1] - point)) > 0.5:
            options.append((dist, i, j, point))
    if not options and visited and radius == ROUTE_JOIN_RADIUS:  # a join, not the start
        return _chain(lanes, here, heading, ROUTE_GAP_RADIUS, length, visited)
    best: tuple[float, list[np.ndarray]] = (0.0, [])
    for _, i, j, point in sorted(options, key=lambda o: o[0]):
        piece = np.vstack([point, lanes[i][j + 1 :]])
        run = float(np.hypot(*np.diff(piece, axis=0).T).sum())
        step = piece[-1] - piece[-2]
        rest = (0.0, [])
        if run < length:
            rest = _chain(lanes, piece[-1], step / max(np.hypot(*step), 1e-9), ROUTE_JOIN_RADIUS, length - run,
                          visited | {i})
        total = min(run + rest[0], length)
        if total > best[0] + 1e-6:  # sorted by distance: a tie keeps the nearer
            best = (total, [piece] + rest[1])
    return best


def _resample_ahead(line: np.ndarray, points: int, spacing: float) -> np.ndarray:
    """`line` [K >= 2, 2] at arc lengths 0, spacing, ... ([points, 2]), straight on along its last
    segment past its end."""
    line = _dedup(line)
    if len(line) < 2:
        return np.stack([line[0, 0] + np.arange(points) * spacing, np.full(points, line[0, 1])], axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    s = np.arange(points) * spacing
    out = np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], axis=-1)
    beyond = s > arc[-1]
    last = (line[-1] - line[-2]) / np.hypot(*(line[-1] - line[-2]))
    out[beyond] = line[-1] + (s[beyond] - arc[-1])[:, None] * last
    return out


AgentRows = tuple[np.ndarray, np.ndarray, np.ndarray]
"""An agent representation's rows: features [K, H, Fa], visible [K, H] bool, type [K] int64."""


def sample_arrays(
    sample: PlanningSample, config: FeatureConfig, report: Any = None, agents: AgentRows | None = None
) -> dict[str, np.ndarray]:
    """The Batch fields of one sample, unpadded (leading N and M are the sample's own counts); `report`:
    see `image_box_agent_features`. `agents`: rows made elsewhere in `config`'s representation (a closed
    loop's tracks, `image_boxes.ClosedLoopTracks`), used instead of the sample's own."""
    if agents is not None:
        agents, agents_mask, agents_type = agents
    elif config.agent_repr == "bev":
        agents, agents_mask, agents_type = bev_agent_features(sample), sample.agents_history_valid, sample.agents_type
    else:
        agents, agents_mask, agents_type = image_box_agent_features(sample, config, report)
    fut = sample.agents_future
    size = np.broadcast_to(sample.agents_size[:, None, :], fut.shape[:2] + (2,))
    agents_future = np.where(sample.agents_future_valid[..., None], np.concatenate([fut[..., :3], size], -1), 0.0)
    agents_future_mask = sample.agents_future_valid
    # Tracks and logged objects differ in number: both padded to the larger.
    rows = max(len(agents), len(agents_future))
    agents, agents_mask, agents_type = (_pad(a, rows) for a in (agents, agents_mask, agents_type))
    agents_future, agents_future_mask = _pad(agents_future, rows), _pad(agents_future_mask, rows)
    return {
        "ego_history": ego_features(sample),
        "ego_history_mask": sample.ego_history_valid,
        "ego_state": ego_state(sample, config.sample.dt, config.ego_fit_window),
        "agents": agents,
        "agents_mask": agents_mask,
        "agents_type": agents_type,
        "agents_future": agents_future,
        "agents_future_mask": agents_future_mask,
        "map_points": map_features(sample, config.route),
        "map_mask": sample.map_valid,
        "map_type": sample.map_types,
        "target": sample.expert_future,
        "target_mask": sample.expert_future_valid,
        "route_path": route_path(sample) if config.route else straight_ahead(),
    }


# Fields padded along the agent axis (axis 0 of a sample) and along the map axis.
AGENT_FIELDS = ("agents", "agents_mask", "agents_type", "agents_future", "agents_future_mask")
MAP_FIELDS = ("map_points", "map_mask", "map_type")


def stack_arrays(items: list[dict[str, np.ndarray]], num_agents: int | None = None, num_map: int | None = None):
    """Stack per-sample arrays into [B, ...] arrays, zero-padding agents to `num_agents` and map elements
    to `num_map` (default: the largest in `items`, at least 1 so every tensor has a real axis)."""
    n = num_agents or max(1, max(len(it["agents_type"]) for it in items))
    m = num_map or max(1, max(len(it["map_type"]) for it in items))
    out: dict[str, np.ndarray] = {}
    for name in items[0]:
        pad_to = n if name in AGENT_FIELDS else m if name in MAP_FIELDS else None
        out[name] = np.stack([_pad(it[name], pad_to) for it in items])
    return out


def _pad(a: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or len(a) == size:
        return a
    if len(a) > size:
        raise ValueError(f"cannot pad an axis of {len(a)} down to {size}")
    return np.concatenate([a, np.zeros((size - len(a),) + a.shape[1:], dtype=a.dtype)])


def batch_from_arrays(arrays: dict[str, np.ndarray]) -> Batch:
    """A Batch from stacked arrays: masks bool, types int64, everything else float32."""
    tensors = {}
    for name, a in arrays.items():
        if name.endswith("_mask"):
            tensors[name] = torch.from_numpy(np.ascontiguousarray(a, dtype=bool))
        elif name.endswith("_type"):
            tensors[name] = torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))
        else:
            tensors[name] = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return Batch(**tensors)


def collate(samples: list[PlanningSample], config: FeatureConfig = FeatureConfig()) -> Batch:
    """Samples -> one padded Batch."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    return batch_from_arrays(stack_arrays([sample_arrays(s, config) for s in samples]))
