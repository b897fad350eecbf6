"""ScenarioNet scenario pickles -> Scenario.

ScenarioNet (metadriverse/scenarionet) stores one scenario per pickle: `metadata` (with `sdc_id`,
`sample_rate`, `ts`), `tracks {id: {type, state {position [T, 2|3], heading [T], velocity [T, 2],
length/width [T] or [T, 1], valid [T]}, metadata {type: fine category}}}`, `map_features {id:
{type, polyline and/or polygon, entry_lanes, exit_lanes, speed_limit_kmh|mph, ...}}` and
`dynamic_map_states` (traffic lights). A database is a folder of such pickles, optionally indexed
by `dataset_summary.pkl` (file -> summary) and `dataset_mapping.pkl` (file -> sub-folder).

Every file goes through the restricted unpickler of `safe_pickle`. Conversion choices:
- the ego is the track `metadata["sdc_id"]` (not among the agents); an ego box logged with
  length < width (ScenarioNet's nuScenes converter swaps them) is swapped back, and
  `metadata['ego_size_swapped']` says so;
- agent types come from the per-track fine category (nuScenes `vehicle.bus.rigid`, Lyft `bus`, ...)
  where it is one we know, else from the coarse track type (`VEHICLE`, `CYCLIST`, ...);
- sizes are per-track medians over valid steps (defaults by type when a track has none); z is
  dropped everywhere;
- velocities are the logged ones (differenced from positions when a track has none);
- a valid step with NaN/inf position, heading or velocity becomes invalid (documented fallback;
  `metadata['nonfinite_steps_marked_invalid']` counts them); invalid steps are zeroed;
- drivable areas: ScenarioNet has no drivable-area layer, so the lane polygons (where present)
  stand for it (their union is the drivable surface);
- stop signs (points) become `MapType.STOP_LINE` features with a one-point polyline (MapType has no
  stop-sign type); map points that are not finite are dropped, and features left with no point are
  skipped (`metadata['skipped_map_features']`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.scene.readers._common import (
    closed_outline,
    default_sizes,
    link_outside,
    mark_nonfinite_invalid,
    masked_velocity,
    median_sizes,
    points_xy,
    real_array,
    real_number,
    str_tuple,
    sub_folders,
)
from boxplan.scene.readers.safe_pickle import safe_load
from boxplan.scene.scenario import (
    AgentType,
    MapFeature,
    MapType,
    Scenario,
    ScenarioError,
    TrafficLight,
    TrafficLightState,
)

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
INDEX_FILES = (SUMMARY_FILE, MAPPING_FILE)

# Coarse ScenarioNet / MetaDrive track types.
TRACK_TYPES: dict[str, AgentType] = {
    "VEHICLE": AgentType.CAR,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.BICYCLE,
    "TRAFFIC_CONE": AgentType.TRAFFIC_CONE,
    "TRAFFIC_BARRIER": AgentType.BARRIER,
    "TRAFFIC_OBJECT": AgentType.STATIC_OBJECT,
    "OTHER": AgentType.UNKNOWN,
    "UNSET": AgentType.UNKNOWN,
}

# Fine categories in track metadata['type'], matched as a dotted prefix; the first match wins, so
# specific entries come before general ones. The nuScenes taxonomy, then Lyft Level 5's flat names
# (ScenarioNet converts Lyft with its nuScenes converter) where they say more than the coarse type;
# Lyft's car, other_vehicle, emergency_vehicle, pedestrian and bicycle get the coarse type.
FINE_CATEGORIES: tuple[tuple[str, AgentType], ...] = (
    ("vehicle.car", AgentType.CAR),
    ("vehicle.truck", AgentType.TRUCK),
    ("vehicle.bus", AgentType.BUS),
    ("vehicle.trailer", AgentType.TRAILER),
    ("vehicle.construction", AgentType.CONSTRUCTION_VEHICLE),
    ("vehicle.motorcycle", AgentType.MOTORCYCLE),
    ("vehicle.bicycle", AgentType.BICYCLE),
    ("vehicle.emergency.ambulance", AgentType.TRUCK),
    ("vehicle.emergency.police", AgentType.CAR),
    ("human.pedestrian", AgentType.PEDESTRIAN),
    ("movable_object.trafficcone", AgentType.TRAFFIC_CONE),
    ("movable_object.barrier", AgentType.BARRIER),
    ("movable_object", AgentType.STATIC_OBJECT),
    ("static_object", AgentType.STATIC_OBJECT),
    ("animal", AgentType.UNKNOWN),
    ("bus", AgentType.BUS),
    ("truck", AgentType.TRUCK),
    ("motorcycle", AgentType.MOTORCYCLE),
)

# Traffic-light states (Waymo-style lane states and MetaDrive's simplified ones).
LIGHT_STATES: dict[str, TrafficLightState] = {
    "LANE_STATE_STOP": TrafficLightState.RED,
    "LANE_STATE_ARROW_STOP": TrafficLightState.RED,
    "LANE_STATE_FLASHING_STOP": TrafficLightState.RED,  # flashing red: stop, as at a stop sign
    "TRAFFIC_LIGHT_RED": TrafficLightState.RED,
    "LANE_STATE_CAUTION": TrafficLightState.YELLOW,
    "LANE_STATE_ARROW_CAUTION": TrafficLightState.YELLOW,
    "LANE_STATE_FLASHING_CAUTION": TrafficLightState.YELLOW,
    "TRAFFIC_LIGHT_YELLOW": TrafficLightState.YELLOW,
    "LANE_STATE_GO": TrafficLightState.GREEN,
    "LANE_STATE_ARROW_GO": TrafficLightState.GREEN,
    "TRAFFIC_LIGHT_GREEN": TrafficLightState.GREEN,
}

AREA_MAP_TYPES = frozenset({MapType.CROSSWALK, MapType.SPEED_BUMP, MapType.DRIVEWAY})


def agent_type(coarse: object, fine: object = None) -> AgentType:
    """AgentType from a coarse ScenarioNet track type and an optional fine category."""
    if isinstance(fine, str):
        for prefix, kind in FINE_CATEGORIES:
            if fine == prefix or fine.startswith(prefix + "."):
                return kind
    return TRACK_TYPES.get(str(coarse), AgentType.UNKNOWN)


def map_type(name: str) -> MapType:
    """MapType of a ScenarioNet map-feature type string."""
    if name.startswith("LANE_"):
        return MapType.LANE
    if name.startswith("ROAD_LINE_") or name == "UNKNOWN_LINE":
        return MapType.ROAD_LINE
    if name.startswith("ROAD_EDGE_") or name == "UNKNOWN":
        return MapType.ROAD_EDGE
    return {
        "CROSSWALK": MapType.CROSSWALK,
        "STOP_SIGN": MapType.STOP_LINE,
        "SPEED_BUMP": MapType.SPEED_BUMP,
        "DRIVEWAY": MapType.DRIVEWAY,
    }.get(name, MapType.OTHER)


# ----------------------------------------------------------------------------- files


def _load_index(path: Path) -> dict:
    index = safe_load(path)
    if not isinstance(index, dict) or not all(isinstance(k, str) for k in index):
        raise ScenarioError(f"{path}: expected a dict of file name -> entry, got {type(index).__name__}")
    return index


def _database_files(folder: Path) -> list[Path]:
    """Scenario pickles of one database folder, following its index files when present."""
    summary_path, mapping_path = folder / SUMMARY_FILE, folder / MAPPING_FILE
    if not summary_path.is_file() and not mapping_path.is_file():
        return _bare_database_files(folder)
    mapping = _load_index(mapping_path) if mapping_path.is_file() else {}
    names = list(_load_index(summary_path)) if summary_path.is_file() else list(mapping)
    index_path = mapping_path if mapping_path.is_file() else summary_path
    root = folder.resolve()
    files = []
    for name in names:
        sub = mapping.get(name, "")
        if not isinstance(sub, str):
            raise ScenarioError(f"{mapping_path}: entry {name!r} must map to a folder name, got {sub!r}")
        candidate = folder / sub / name
        if not candidate.resolve().is_relative_to(root):
            raise ScenarioError(
                f"{index_path}: entry {name!r} -> {sub!r} points to {candidate}, outside the database "
                f"folder {folder}; refused"
            )
        if not candidate.is_file():
            raise ScenarioError(f"{index_path}: lists {name!r} but {candidate} does not exist")
        files.append(candidate)
    return files


def _bare_database_files(folder: Path) -> list[Path]:
    """The pickles of a database without index files; a link to a file outside it is refused, as the
    same link listed in an index is."""
    root = folder.resolve()
    files = sorted(p for p in folder.glob("*.pkl") if p.is_file() and p.name not in INDEX_FILES)
    for file in files:
        refusal = link_outside(file, root, "database folder")
        if refusal is not None:
            raise ScenarioError(refusal)
    return files


def is_scenarionet_database(folder: Path) -> bool:
    return any((folder / n).is_file() for n in INDEX_FILES) or any(p.is_file() for p in folder.glob("*.pkl"))


def _collect(folder: Path, root: Path, seen: set[Path]) -> list[Path]:
    if is_scenarionet_database(folder):
        return _database_files(folder)
    files: list[Path] = []
    for sub in sub_folders(folder, root, seen):
        files.extend(_collect(sub, root, seen))
    return files


def scenarionet_files(path: str | Path) -> list[Path]:
    """The scenario pickles at `path`: one `.pkl`, a database folder (with or without
    `dataset_summary.pkl` / `dataset_mapping.pkl`), or a folder of database folders."""
    p = Path(path)
    if p.is_file():
        return _database_files(p.parent) if p.name in INDEX_FILES else [p]
    if not p.is_dir():
        raise ScenarioError(f"{p}: no such file or folder")
    root = p.resolve()
    files = _collect(p, root, {root})
    if not files:
        raise ScenarioError(f"{p}: no ScenarioNet scenario pickles (*.pkl) found in it or its sub-folders")
    return files


def iter_scenarionet(path: str | Path) -> Iterator[Scenario]:
    """Yield one Scenario per scenario pickle at `path` (see `scenarionet_files`)."""
    for file in scenarionet_files(path):
        yield read_scenarionet_file(file)


def read_scenarionet(path: str | Path) -> list[Scenario]:
    """All scenarios at `path` (one `.pkl`, a database folder, or a folder of databases)."""
    return list(iter_scenarionet(path))


def read_scenarionet_file(path: str | Path) -> Scenario:
    """One ScenarioNet pickle -> Scenario (restricted unpickler)."""
    path = Path(path)
    return scenario_from_scenarionet(safe_load(path), str(path))


# ----------------------------------------------------------------------------- conversion


def _require(d: Any, key: str, source: str, where: str = "") -> Any:
    if not isinstance(d, dict):
        raise ScenarioError(f"{source}: '{where or '<top level>'}' must be a dict, got {type(d).__name__}")
    if key not in d:
        raise ScenarioError(f"{source}: missing key '{where}{'.' if where else ''}{key}'")
    return d[key]


def _per_step(state: dict, key: str, n_steps: int, where: str, width: int | None) -> np.ndarray:
    """state[key] as float64 [T] (width None) or [T, width] (extra columns dropped)."""
    shape = f"[{n_steps}] or [{n_steps}, 1]" if width is None else f"[{n_steps}, >={width}]"
    a = real_array(state[key], f"{where}.{key}", f"numbers of shape {shape}")
    if width is None:
        if a.ndim == 0:
            a = np.full(n_steps, float(a))
        elif a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.shape != (n_steps,):
            raise ScenarioError(f"{where}.{key}: expected shape [{n_steps}] or [{n_steps}, 1], got {a.shape}")
        return a
    if a.ndim != 2 or a.shape[0] != n_steps or a.shape[1] < width:
        raise ScenarioError(f"{where}.{key}: expected shape [{n_steps}, >={width}], got {a.shape}")
    return a[:, :width]


def _track_arrays(track: Any, tid: str, n_steps: int, source: str) -> tuple[np.ndarray, ...]:
    """One track -> states [T, 5], valid [T], has_velocity, lengths [T], widths [T]."""
    state = _require(track, "state", source, f"tracks['{tid}']")
    where = f"{source}: tracks['{tid}'].state"
    for key in ("position", "heading", "valid"):
        _require(state, key, source, f"tracks['{tid}'].state")
    pos = _per_step(state, "position", n_steps, where, 2)
    heading = _per_step(state, "heading", n_steps, where, None)
    valid = _per_step(state, "valid", n_steps, where, None)
    valid = np.nan_to_num(valid) > 0.5
    has_velocity = "velocity" in state
    vel = _per_step(state, "velocity", n_steps, where, 2) if has_velocity else np.zeros((n_steps, 2))
    nan = np.full(n_steps, np.nan)
    lengths = _per_step(state, "length", n_steps, where, None) if "length" in state else nan
    widths = _per_step(state, "width", n_steps, where, None) if "width" in state else nan
    states = np.concatenate([pos, heading[:, None], vel], axis=1)
    return states, valid, np.bool_(has_velocity), lengths, widths


def _timestamps(metadata: dict, n_steps: int, source: str) -> np.ndarray:
    """metadata['ts'] when it is a strictly increasing series of T values, else T steps of sample_rate.

    Text or complex values in either field are refused by name; a ts of another length or order
    falls back to sample_rate.
    """
    rate = 0.1
    if metadata.get("sample_rate") is not None:
        rate = real_number(metadata["sample_rate"], f"{source}: metadata.sample_rate (step in s)", low=0.0)
        if rate == 0.0:
            raise ScenarioError(f"{source}: metadata.sample_rate (step in s): expected a number > 0, got 0.0")
    ts = metadata.get("ts")
    if ts is not None:
        a = real_array(ts, f"{source}: metadata.ts", f"[{n_steps}] increasing times in s").ravel()
        if a.shape == (n_steps,) and np.all(np.isfinite(a)) and np.all(np.diff(a) > 0):
            return a
    return np.arange(n_steps, dtype=np.float64) * rate


def _speed_limit(raw: dict, where: str) -> float | None:
    """The lane's speed limit in m/s from speed_limit_kmh or speed_limit_mph (None when neither)."""
    for key, to_si in (("speed_limit_kmh", 1 / 3.6), ("speed_limit_mph", 0.44704)):
        if raw.get(key) is not None:
            return real_number(raw[key], f"{where}.{key}", low=0.0) * to_si
    return None


def _finite_points(value: object, where: str) -> np.ndarray:
    pts = points_xy(value, where)
    return pts[np.isfinite(pts).all(axis=1)]


def _map_feature(fid: str, raw: Any, source: str) -> MapFeature | None:
    """One map feature; None when it has no usable geometry."""
    where = f"{source}: map_features['{fid}']"
    name = str(_require(raw, "type", source, f"map_features['{fid}']"))
    kind = map_type(name)
    polyline = (
        _finite_points(raw["polyline"], where + ".polyline") if raw.get("polyline") is not None else None
    )
    polygon = _finite_points(raw["polygon"], where + ".polygon") if raw.get("polygon") is not None else None
    if polygon is not None and len(polygon) < 3:
        polygon = None
    if (polyline is None or not len(polyline)) and raw.get("position") is not None:  # stop signs
        polyline = _finite_points(raw["position"], where + ".position")
    if kind in AREA_MAP_TYPES and polygon is not None:
        polyline = closed_outline(polygon)
    if (polyline is None or not len(polyline)) and polygon is not None:
        polyline = closed_outline(polygon)
    if polyline is None or not len(polyline):
        return None
    speed = _speed_limit(raw, where) if kind == MapType.LANE else None
    return MapFeature(
        id=fid,
        type=kind,
        polyline=polyline,
        polygon=polygon,
        speed_limit=speed,
        entry_lanes=str_tuple(raw.get("entry_lanes")),
        exit_lanes=str_tuple(raw.get("exit_lanes")),
    )


def _light_state(value: object) -> int:
    return int(LIGHT_STATES.get(str(value), TrafficLightState.UNKNOWN))


def _traffic_lights(states: Any, n_steps: int, source: str) -> tuple[TrafficLight, ...]:
    if not states:
        return ()
    if not isinstance(states, dict):
        raise ScenarioError(f"{source}: 'dynamic_map_states' must be a dict, got {type(states).__name__}")
    lights = []
    for key, raw in states.items():
        if not isinstance(raw, dict):
            raise ScenarioError(f"{source}: dynamic_map_states['{key}'] must be a dict")
        series = (raw.get("state") or {}).get("object_state")
        if series is None:
            raise ScenarioError(f"{source}: missing key 'dynamic_map_states['{key}'].state.object_state'")
        codes = np.full(n_steps, int(TrafficLightState.UNKNOWN), dtype=np.int8)
        values = [_light_state(s) for s in list(series)[:n_steps]]
        codes[: len(values)] = values
        position = None
        if raw.get("stop_point") is not None:
            where = f"{source}: dynamic_map_states['{key}'].stop_point"
            p = real_array(raw["stop_point"], where, "a point [2] or [3] (x, y[, z])").ravel()[:2]
            position = p if p.shape == (2,) and np.all(np.isfinite(p)) else None
        lights.append(TrafficLight(lane_id=str(raw.get("lane", key)), position=position, state=codes))
    return tuple(lights)


def _num_steps(data: dict, ego_pos: Any, source: str) -> int:
    """The scenario's step count: its 'length' field, else the ego track's length."""
    if not data.get("length"):
        return len(ego_pos)
    steps = real_number(data["length"], f"{source}: length (number of steps)", low=1.0)
    if steps != int(steps):
        raise ScenarioError(f"{source}: length (number of steps): expected an integer >= 1, got {steps!r}")
    return int(steps)


def scenario_from_scenarionet(data: Any, source: str) -> Scenario:
    """A loaded ScenarioNet scenario dict -> Scenario; `source` names the file in errors."""
    metadata = _require(data, "metadata", source)
    tracks = _require(data, "tracks", source)
    sdc_id = _require(metadata, "sdc_id", source, "metadata")
    if not isinstance(tracks, dict):
        raise ScenarioError(f"{source}: 'tracks' must be a dict of id -> track, got {type(tracks).__name__}")
    ids = {str(k): k for k in tracks}
    if str(sdc_id) not in ids:
        raise ScenarioError(f"{source}: metadata.sdc_id = {sdc_id!r} names no track in 'tracks'")
    ego_key = ids[str(sdc_id)]
    ego_state = _require(tracks[ego_key], "state", source, f"tracks['{sdc_id}']")
    ego_pos = _require(ego_state, "position", source, f"tracks['{sdc_id}'].state")
    n_steps = _num_steps(data, ego_pos, source)
    timestamps = _timestamps(metadata, n_steps, source)
    dt = float(np.median(np.diff(timestamps))) if n_steps > 1 else 0.1

    # Ego.
    ego, ego_valid, ego_has_vel, ego_len, ego_wid = _track_arrays(
        tracks[ego_key], str(sdc_id), n_steps, source
    )
    if not ego_has_vel:
        ego[:, 3:5] = masked_velocity(ego[None, :, :2], ego_valid[None], dt)[0]
    ego, ego_valid, bad = mark_nonfinite_invalid(ego, ego_valid)
    size = median_sizes(ego_len[None], ego_wid[None], ego_valid[None], np.array([AgentType.CAR]))[0]
    swapped = bool(size[0] < size[1])
    ego_size = size[::-1].copy() if swapped else size

    # Agents.
    agent_keys = [k for k in tracks if k != ego_key]
    n = len(agent_keys)
    agents = np.zeros((n, n_steps, 5))
    valid = np.zeros((n, n_steps), dtype=bool)
    lengths = np.full((n, n_steps), np.nan)
    widths = np.full((n, n_steps), np.nan)
    types = np.zeros(n, dtype=np.int64)
    categories = []
    no_velocity = np.zeros(n, dtype=bool)
    for i, key in enumerate(agent_keys):
        track = tracks[key]
        agents[i], valid[i], has_vel, lengths[i], widths[i] = _track_arrays(track, str(key), n_steps, source)
        no_velocity[i] = not has_vel
        fine = track.get("metadata", {}).get("type") if isinstance(track.get("metadata"), dict) else None
        coarse = track.get("type")
        types[i] = agent_type(coarse, fine)
        categories.append(str(fine if fine is not None else coarse))
    if no_velocity.any():
        agents[no_velocity, :, 3:5] = masked_velocity(agents[no_velocity, :, :2], valid[no_velocity], dt)
    agents, valid, bad_agents = mark_nonfinite_invalid(agents, valid)
    sizes = median_sizes(lengths, widths, valid, types) if n else default_sizes(types)

    # Map.
    raw_map = data.get("map_features") or {}
    if not isinstance(raw_map, dict):
        raise ScenarioError(f"{source}: 'map_features' must be a dict of id -> feature")
    features = []
    for fid, raw in raw_map.items():
        feature = _map_feature(str(fid), raw, source)
        if feature is not None:
            features.append(feature)
    drivable = tuple(f.polygon for f in features if f.type == MapType.LANE and f.polygon is not None)

    scenario_id = str(metadata.get("scenario_id") or data.get("id") or Path(source).stem)
    return Scenario(
        scenario_id=scenario_id,
        source=source,
        timestamps=timestamps,
        ego=ego,
        ego_valid=ego_valid,
        ego_size=ego_size,
        agents=agents,
        agents_valid=valid,
        agents_size=sizes,
        agents_type=types,
        agent_ids=tuple(str(k) for k in agent_keys),
        map_features=tuple(features),
        drivable_areas=drivable,
        traffic_lights=_traffic_lights(data.get("dynamic_map_states"), n_steps, source),
        metadata={
            "format": "scenarionet",
            "dataset": metadata.get("dataset"),
            "map": metadata.get("map"),
            "sdc_id": str(sdc_id),
            "agent_categories": tuple(categories),
            "ego_size_swapped": swapped,
            "nonfinite_steps_marked_invalid": bad + bad_agents,
            "skipped_map_features": len(raw_map) - len(features),
        },
    )
