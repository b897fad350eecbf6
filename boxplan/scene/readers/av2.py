"""Argoverse 2 -> Scenario: motion-forecasting scenarios and sensor logs, with their map JSON.

Motion forecasting (one folder per scenario): `scenario_<id>.parquet` with one row per track and
step (`track_id, object_type, timestep, position_x/y, heading, velocity_x/y`, ...) at 10 Hz, and
`log_map_archive_<id>.json`. The ego is `track_id == "AV"`. The files carry no box sizes: agents
get `MF_DEFAULT_SIZES` of their type, the ego `AV2_EGO_SIZE`.

Sensor logs (one folder per log): `annotations*.feather` (3D cuboids per lidar sweep, **in the ego
frame of that sweep**), `city_SE3_egovehicle.feather` (ego pose in the city frame at ~200 Hz) and
`map/log_map_archive_*.json`. Each cuboid is taken to the city frame with the ego pose at its sweep
(translation interpolated linearly, rotation of the nearest pose; the pose table holds every
sweep's timestamp, so both are exact there), yaw is read off the composed 3D rotation, and every
track is resampled linearly (yaw along the short arc) onto a uniform 10 Hz grid that starts at the
first sweep. A track is valid at a grid step when it was annotated at both sweeps around it (or at
a sweep within 1 ms of it). Velocities are differences of the resampled positions
(`_common.masked_velocity`). The ego box: the `EGO_VEHICLE` cuboid where the annotations carry one
(its size and its offset from the ego-frame origin), else `AV2_EGO_SIZE` centred at the origin, as
in the dataset's own EGO_VEHICLE cuboids.

Map: every lane segment gives a `MapType.LANE` (centre line: the file's `centerline` where present,
else the mean of its left and right boundaries resampled to a common number of points by arc
length; polygon: left boundary then right boundary reversed; entry/exit lanes: predecessors /
successors) and two `MapType.LANE_BOUNDARY` polylines (`<id>:left`, `<id>:right`); every pedestrian
crossing a `MapType.CROSSWALK` (polygon: edge1 then edge2 reversed; polyline: its closed outline);
drivable areas become `Scenario.drivable_areas`. z is dropped everywhere.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from boxplan.extras import require
from boxplan.scene.frames import wrap_angle
from boxplan.scene.readers._common import (
    DEFAULT_AGENT_SIZES,
    closed_outline,
    default_sizes,
    link_outside,
    mark_nonfinite_invalid,
    masked_velocity,
    median_sizes,
    quaternion_to_rotation,
    real_array,
    resample_polyline,
    rotation_yaw,
    sub_folders,
)
from boxplan.scene.scenario import AgentType, MapFeature, MapType, Scenario, ScenarioError

if TYPE_CHECKING:
    import pandas as pd

STEP_S = 0.1
STEP_NS = 100_000_000
# A grid step within this of a sweep may use that sweep alone (track ends, the first step).
SWEEP_MATCH_NS = 1_000_000

# Argo AI's ego vehicle (length, width) in metres, as in the AV2 EGO_VEHICLE cuboids.
AV2_EGO_SIZE = (4.877, 2.0)
# Motion-forecasting tracks carry no sizes: these per-type defaults (see DEFAULT_AGENT_SIZES).
MF_DEFAULT_SIZES = DEFAULT_AGENT_SIZES
EGO_TRACK_ID = "AV"

MF_OBJECT_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.CAR,
    "bus": AgentType.BUS,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.BICYCLE,
    "motorcyclist": AgentType.MOTORCYCLE,
    "riderless_bicycle": AgentType.BICYCLE,
    "static": AgentType.STATIC_OBJECT,
    "construction": AgentType.BARRIER,  # construction-zone objects (cones, barrels, barriers)
    "background": AgentType.UNKNOWN,
    "unknown": AgentType.UNKNOWN,
}

SENSOR_CATEGORIES: dict[str, AgentType] = {
    "REGULAR_VEHICLE": AgentType.CAR,
    "LARGE_VEHICLE": AgentType.TRUCK,
    "BOX_TRUCK": AgentType.TRUCK,
    "TRUCK": AgentType.TRUCK,
    "TRUCK_CAB": AgentType.TRUCK,
    "BUS": AgentType.BUS,
    "SCHOOL_BUS": AgentType.BUS,
    "ARTICULATED_BUS": AgentType.BUS,
    "RAILED_VEHICLE": AgentType.BUS,
    "VEHICULAR_TRAILER": AgentType.TRAILER,
    "MESSAGE_BOARD_TRAILER": AgentType.TRAILER,
    "TRAFFIC_LIGHT_TRAILER": AgentType.TRAILER,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "OFFICIAL_SIGNALER": AgentType.PEDESTRIAN,
    "STROLLER": AgentType.PEDESTRIAN,
    "WHEELCHAIR": AgentType.PEDESTRIAN,
    "BICYCLE": AgentType.BICYCLE,
    "BICYCLIST": AgentType.BICYCLE,
    "WHEELED_DEVICE": AgentType.BICYCLE,
    "WHEELED_RIDER": AgentType.BICYCLE,
    "MOTORCYCLE": AgentType.MOTORCYCLE,
    "MOTORCYCLIST": AgentType.MOTORCYCLE,
    "CONSTRUCTION_CONE": AgentType.TRAFFIC_CONE,
    "CONSTRUCTION_BARREL": AgentType.TRAFFIC_CONE,
    "BOLLARD": AgentType.BARRIER,
    "STOP_SIGN": AgentType.STATIC_OBJECT,
    "SIGN": AgentType.STATIC_OBJECT,
    "MOBILE_PEDESTRIAN_SIGN": AgentType.STATIC_OBJECT,
    "DOG": AgentType.UNKNOWN,
    "ANIMAL": AgentType.UNKNOWN,
}
EGO_CATEGORY = "EGO_VEHICLE"

MF_COLUMNS = (
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
)
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m")
ANNOTATION_COLUMNS += ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
POSE_FILE = "city_SE3_egovehicle.feather"
# Columns that must hold numbers: integers (steps, nanoseconds: never through float64) and reals.
INTEGER_COLUMNS = frozenset({"timestep", "num_timestamps", "timestamp_ns"})
REAL_COLUMNS = frozenset({"position_x", "position_y", "heading", "velocity_x", "velocity_y", "length_m",
                          "width_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"})


# ----------------------------------------------------------------------------- dispatch


def is_av2_motion_forecasting(folder: Path) -> bool:
    return any(folder.glob("scenario_*.parquet"))


def is_av2_sensor_log(folder: Path) -> bool:
    return (folder / POSE_FILE).is_file()


def _collect(folder: Path, root: Path, seen: set[Path]) -> list[Scenario]:
    if is_av2_motion_forecasting(folder):
        files = sorted(folder.glob("scenario_*.parquet"))
        for refusal in filter(None, (link_outside(p, root) for p in files)):
            raise ScenarioError(refusal)
        return [read_av2_motion_forecasting(p) for p in files]
    if is_av2_sensor_log(folder):
        return [read_av2_sensor_log(folder)]
    out: list[Scenario] = []
    for sub in sub_folders(folder, root, seen):
        out.extend(_collect(sub, root, seen))
    return out


def read_av2(path: str | Path) -> list[Scenario]:
    """Every Argoverse 2 scenario at `path`: a motion-forecasting folder or parquet file, a sensor-log
    folder, or any folder holding such folders (searched recursively, in sorted order)."""
    p = Path(path)
    if p.is_file():
        if p.suffix == ".parquet":
            return [read_av2_motion_forecasting(p)]
        if p.suffix == ".feather" and is_av2_sensor_log(p.parent):
            return [read_av2_sensor_log(p.parent)]
        raise ScenarioError(f"{p}: not an Argoverse 2 scenario parquet or sensor-log feather file")
    if not p.is_dir():
        raise ScenarioError(f"{p}: no such file or folder")
    root = p.resolve()
    scenarios = _collect(p, root, {root})
    if not scenarios:
        raise ScenarioError(
            f"{p}: no Argoverse 2 data found (expected scenario_*.parquet motion-forecasting folders or "
            f"sensor-log folders with {POSE_FILE})"
        )
    return scenarios


# ----------------------------------------------------------------------------- tables


def _pandas():  # noqa: ANN202
    """pandas (and pyarrow, which reads the files), imported when a table is read: boxplan[av2]."""
    require("av2")
    import pandas

    return pandas


def _read_table(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    pd = _pandas()
    try:
        df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_feather(path)
    except Exception as exc:  # pyarrow raises several types for truncated/corrupt files
        raise ScenarioError(f"{path}: cannot read table ({type(exc).__name__}: {exc})") from exc
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ScenarioError(f"{path}: missing column(s) {missing} (expected {list(columns)})")
    for name in df.columns:
        if name in INTEGER_COLUMNS:
            df[name] = _integer_column(df[name], f"{path}: column '{name}'")
        elif name in REAL_COLUMNS:
            df[name] = real_array(df[name].to_numpy(), f"{path}: column '{name}'", "real numbers")
    return df


def _integer_column(column: pd.Series, where: str) -> np.ndarray:
    """A column of whole numbers as int64; text, fractions and missing values are refused by name."""
    values = column.to_numpy()
    if values.dtype.kind in "iu":
        return values.astype(np.int64)
    a = real_array(values, where, "integers")
    if not (np.all(np.isfinite(a)) and np.all(a == np.round(a))):
        raise ScenarioError(f"{where}: expected integers, got {float(a[~(np.isfinite(a) & (a == np.round(a)))][0])!r}")
    return a.astype(np.int64)


def _map_file(folder: Path) -> Path:
    found = sorted(folder.glob("log_map_archive_*.json"))
    if not found:
        raise ScenarioError(f"{folder}: no map file log_map_archive_*.json")
    return found[0]


# ----------------------------------------------------------------------------- map


def _points(pts: Any, where: str) -> np.ndarray:
    """AV2 point list [{x, y, z}, ...] -> [P, 2] float64."""
    try:
        pairs = [(p["x"], p["y"]) for p in pts]
    except (TypeError, KeyError) as exc:
        raise ScenarioError(f"{where}: expected a list of points {{x, y, z}}") from exc
    a = real_array(pairs, where, "a list of points {x, y, z} of numbers").reshape(-1, 2)
    if not np.all(np.isfinite(a)):
        raise ScenarioError(f"{where}: non-finite point coordinates")
    return a


def _field(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ScenarioError(f"{where}: missing key '{key}'")
    return d[key]


def _centre_line(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Mean of the two boundaries, each resampled to the larger point count by arc length."""
    n = max(len(left), len(right), 2)
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def _ids(values: Any) -> tuple[str, ...]:
    return tuple(str(v) for v in (values or ()))


def read_av2_map(path: str | Path) -> tuple[tuple[MapFeature, ...], tuple[np.ndarray, ...]]:
    """An AV2 `log_map_archive_*.json` -> (map features, drivable-area polygons), see module doc."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"{path}: cannot read map JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ScenarioError(
            f"{path}: expected a JSON object with lane_segments, pedestrian_crossings, drivable_areas"
        )
    features: list[MapFeature] = []
    for key, lane in (data.get("lane_segments") or {}).items():
        where = f"{path}: lane_segments['{key}']"
        left = _points(_field(lane, "left_lane_boundary", where), where + ".left_lane_boundary")
        right = _points(_field(lane, "right_lane_boundary", where), where + ".right_lane_boundary")
        if not len(left) or not len(right):
            raise ScenarioError(f"{where}: empty lane boundary")
        lane_id = str(lane.get("id", key))
        if lane.get("centerline"):
            centre = _points(lane["centerline"], where + ".centerline")
        else:
            centre = _centre_line(left, right)
        features.append(
            MapFeature(
                id=lane_id,
                type=MapType.LANE,
                polyline=centre,
                polygon=np.concatenate([left, right[::-1]], axis=0),
                entry_lanes=_ids(lane.get("predecessors")),
                exit_lanes=_ids(lane.get("successors")),
            )
        )
        features.append(MapFeature(id=f"{lane_id}:left", type=MapType.LANE_BOUNDARY, polyline=left))
        features.append(MapFeature(id=f"{lane_id}:right", type=MapType.LANE_BOUNDARY, polyline=right))
    for key, crossing in (data.get("pedestrian_crossings") or {}).items():
        where = f"{path}: pedestrian_crossings['{key}']"
        edge1 = _points(_field(crossing, "edge1", where), where + ".edge1")
        edge2 = _points(_field(crossing, "edge2", where), where + ".edge2")
        polygon = np.concatenate([edge1, edge2[::-1]], axis=0)
        features.append(
            MapFeature(
                id=str(crossing.get("id", key)),
                type=MapType.CROSSWALK,
                polyline=closed_outline(polygon),
                polygon=polygon,
            )
        )
    areas = []
    for key, area in (data.get("drivable_areas") or {}).items():
        where = f"{path}: drivable_areas['{key}']"
        boundary = _points(_field(area, "area_boundary", where), where + ".area_boundary")
        if len(boundary) >= 3:
            areas.append(boundary)
    return tuple(features), tuple(areas)


# ----------------------------------------------------------------------------- motion forecasting


def read_av2_motion_forecasting(path: str | Path) -> Scenario:
    """One motion-forecasting scenario: its `scenario_*.parquet` (or the folder holding it) and the
    folder's map JSON -> Scenario at 10 Hz, timestamps in seconds from the first step."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("scenario_*.parquet"))
        if not found:
            raise ScenarioError(f"{path}: no scenario_*.parquet")
        path = found[0]
    df = _read_table(path, MF_COLUMNS)
    source = str(path)
    if df.empty:
        raise ScenarioError(f"{path}: no rows")
    step = df["timestep"].to_numpy(dtype=np.int64)
    if step.min() < 0:
        raise ScenarioError(f"{path}: column 'timestep' must be >= 0")
    n_steps = int(step.max()) + 1
    if "num_timestamps" in df.columns:
        n_steps = max(n_steps, int(df["num_timestamps"].iloc[0]))
    codes, track_ids = _pandas().factorize(df["track_id"].astype(str))
    track_ids = [str(t) for t in track_ids]
    if EGO_TRACK_ID not in track_ids:
        raise ScenarioError(f"{path}: no track with track_id '{EGO_TRACK_ID}' (the ego)")
    states = np.zeros((len(track_ids), n_steps, 5))
    valid = np.zeros((len(track_ids), n_steps), dtype=bool)
    cols = ["position_x", "position_y", "heading", "velocity_x", "velocity_y"]
    states[codes, step] = df[cols].to_numpy(dtype=np.float64)
    valid[codes, step] = True
    states, valid, bad = mark_nonfinite_invalid(states, valid)
    object_types = df.groupby(codes, sort=True)["object_type"].first().astype(str).to_numpy()

    ego_i = track_ids.index(EGO_TRACK_ID)
    keep = np.array([i for i in range(len(track_ids)) if i != ego_i], dtype=np.int64)
    types = np.array(
        [MF_OBJECT_TYPES.get(t.lower(), AgentType.UNKNOWN) for t in object_types[keep]], dtype=np.int64
    )
    features, areas = read_av2_map(_map_file(path.parent))
    first = df.iloc[0]
    metadata: dict[str, Any] = {
        "format": "av2-motion-forecasting",
        "agent_categories": tuple(object_types[keep]),
        "nonfinite_steps_marked_invalid": bad,
        "default_sizes": True,
    }
    for key in ("city", "focal_track_id", "start_timestamp"):
        if key in df.columns:
            metadata[key] = first[key].item() if hasattr(first[key], "item") else first[key]
    if "observed" in df.columns:
        observed = df["observed"].to_numpy(dtype=bool)
        metadata["num_observed_steps"] = int(step[observed].max()) + 1 if observed.any() else 0
    scenario_id = (
        str(first["scenario_id"]) if "scenario_id" in df.columns else path.stem.removeprefix("scenario_")
    )
    return Scenario(
        scenario_id=scenario_id,
        source=source,
        timestamps=np.arange(n_steps, dtype=np.float64) * STEP_S,
        ego=states[ego_i],
        ego_valid=valid[ego_i],
        ego_size=np.array(AV2_EGO_SIZE, dtype=np.float64),
        agents=states[keep],
        agents_valid=valid[keep],
        agents_size=default_sizes(types),
        agents_type=types,
        agent_ids=tuple(track_ids[i] for i in keep),
        map_features=features,
        drivable_areas=areas,
        metadata=metadata,
    )


# ----------------------------------------------------------------------------- sensor logs


def _brackets(times: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For int64 ns `query` [Q] in sorted `times` [S]: indices i, j = i + 1 around each query and the
    weight w of j (w outside [0, 1] extrapolates linearly past the ends). With one time, i = j = 0."""
    if len(times) == 1:
        zero = np.zeros(len(query), dtype=np.int64)
        return zero, zero, np.zeros(len(query))
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    j = i + 1
    w = (query - times[i]).astype(np.float64) / (times[j] - times[i]).astype(np.float64)
    return i, j, w


def _lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * w


def _annotation_file(folder: Path) -> Path:
    found = sorted(folder.glob("annotations*.feather"))
    if not found:
        raise ScenarioError(f"{folder}: no annotations*.feather")
    with_ego = [p for p in found if p.name == "annotations_with_ego.feather"]
    return with_ego[0] if with_ego else found[0]


def _ego_poses(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """city_SE3_egovehicle -> sorted timestamps [P] int64 ns, translations [P, 3], rotations [P, 3, 3]."""
    poses = _read_table(path, POSE_COLUMNS).sort_values("timestamp_ns", kind="stable")
    t = poses["timestamp_ns"].to_numpy(dtype=np.int64)
    keep = np.concatenate([[True], np.diff(t) > 0])  # drop duplicate timestamps
    xyz = poses[["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)[keep]
    quat = poses[["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64)[keep]
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(quat))):
        raise ScenarioError(f"{path}: non-finite ego poses")
    return t[keep], xyz, quaternion_to_rotation(quat)


def _resample_tracks(
    sweeps: np.ndarray, values: np.ndarray, present: np.ndarray, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Tracks at sweeps -> uniform grid.

    sweeps: [S] int64 ns; values: [N, S, 3] (x, y, yaw); present: [N, S] bool; grid: [K] int64 ns.
    Returns ([N, K, 3], valid [N, K]).
    """
    i, j, w = _brackets(sweeps, grid)
    near_i = np.abs(grid - sweeps[i]) <= SWEEP_MATCH_NS
    near_j = np.abs(grid - sweeps[j]) <= SWEEP_MATCH_NS
    a, b = values[:, i], values[:, j]
    out = np.empty(a.shape)
    out[..., :2] = _lerp(a[..., :2], b[..., :2], w[None, :, None])
    out[..., 2] = a[..., 2] + wrap_angle(b[..., 2] - a[..., 2]) * w[None, :]
    both = present[:, i] & present[:, j]
    only_i = present[:, i] & near_i[None, :] & ~both
    only_j = present[:, j] & near_j[None, :] & ~both & ~only_i
    out = np.where(only_i[..., None], a, out)
    out = np.where(only_j[..., None], b, out)
    return out, both | only_i | only_j


def read_av2_sensor_log(folder: str | Path) -> Scenario:
    """One AV2 sensor log folder -> Scenario on a 10 Hz grid (see module doc)."""
    folder = Path(folder)
    ann_path = _annotation_file(folder)
    ann = _read_table(ann_path, ANNOTATION_COLUMNS)
    if ann.empty:
        raise ScenarioError(f"{ann_path}: no annotations (the sweep timestamps come from them)")
    pose_t, pose_xyz, pose_r = _ego_poses(folder / POSE_FILE)
    sweeps = np.unique(ann["timestamp_ns"].to_numpy(dtype=np.int64))
    if sweeps[0] < pose_t[0] - SWEEP_MATCH_NS or sweeps[-1] > pose_t[-1] + SWEEP_MATCH_NS:
        raise ScenarioError(f"{folder / POSE_FILE}: ego poses do not cover the annotated sweeps")

    is_ego = (ann["category"] == EGO_CATEGORY).to_numpy()
    ego_rows, ann = ann[is_ego], ann[~is_ego]
    n_grid = int(round((sweeps[-1] - sweeps[0]) / STEP_NS)) + 1
    grid = sweeps[0] + np.arange(n_grid, dtype=np.int64) * STEP_NS

    # Ego poses on the grid: translation and yaw interpolated, the box centre offset applied.
    pi, pj, pw = _brackets(pose_t, grid)
    ego_xy = _lerp(pose_xyz[pi, :2], pose_xyz[pj, :2], pw[:, None])
    pose_yaw = rotation_yaw(pose_r)
    ego_yaw = wrap_angle(pose_yaw[pi] + wrap_angle(pose_yaw[pj] - pose_yaw[pi]) * pw)
    if len(ego_rows):
        offset = ego_rows[["tx_m", "ty_m"]].median().to_numpy(dtype=np.float64, copy=True)
        ego_size = ego_rows[["length_m", "width_m"]].median().to_numpy(dtype=np.float64, copy=True)
    else:
        offset, ego_size = np.zeros(2), np.array(AV2_EGO_SIZE, dtype=np.float64)
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    ego_xy = ego_xy + np.stack([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]], axis=1)
    ego_valid = np.ones(n_grid, dtype=bool)
    ego_v = masked_velocity(ego_xy[None], ego_valid[None], STEP_S)[0]
    ego = np.concatenate([ego_xy, ego_yaw[:, None], ego_v], axis=1)

    # Cuboids: ego frame of their sweep -> city frame.
    t = ann["timestamp_ns"].to_numpy(dtype=np.int64)
    ai, aj, aw = _brackets(pose_t, t)
    r_city_ego = pose_r[np.where(aw < 0.5, ai, aj)]
    t_city_ego = _lerp(pose_xyz[ai], pose_xyz[aj], aw[:, None])
    p_ego = ann[["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)
    p_city = np.einsum("nij,nj->ni", r_city_ego, p_ego) + t_city_ego
    r_obj = quaternion_to_rotation(ann[["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64))
    yaw_city = rotation_yaw(r_city_ego @ r_obj)

    codes, track_ids = _pandas().factorize(ann["track_uuid"].astype(str))
    n = len(track_ids)
    sweep_i = np.searchsorted(sweeps, t)
    values = np.zeros((n, len(sweeps), 3))
    present = np.zeros((n, len(sweeps)), dtype=bool)
    values[codes, sweep_i] = np.concatenate([p_city[:, :2], yaw_city[:, None]], axis=1)
    present[codes, sweep_i] = True
    finite = np.isfinite(values).all(axis=-1)
    bad = int(np.count_nonzero(present & ~finite))
    present &= finite
    values[~present] = 0.0
    poses, valid = _resample_tracks(sweeps, values, present, grid)
    velocity = masked_velocity(poses[..., :2], valid, STEP_S)
    agents, valid, _ = mark_nonfinite_invalid(np.concatenate([poses, velocity], axis=-1), valid)

    categories = ann.groupby(codes, sort=True)["category"].first().astype(str).to_numpy()
    types = np.array([SENSOR_CATEGORIES.get(c, AgentType.UNKNOWN) for c in categories], dtype=np.int64)
    lengths = np.full((n, len(sweeps)), np.nan)
    widths = np.full((n, len(sweeps)), np.nan)
    lengths[codes, sweep_i] = ann["length_m"].to_numpy(dtype=np.float64)
    widths[codes, sweep_i] = ann["width_m"].to_numpy(dtype=np.float64)
    sizes = median_sizes(lengths, widths, present, types)

    features, areas = read_av2_map(_map_file(folder / "map"))
    return Scenario(
        scenario_id=folder.name,
        source=str(folder),
        timestamps=(grid - grid[0]).astype(np.float64) * 1e-9,
        ego=ego,
        ego_valid=ego_valid,
        ego_size=ego_size,
        agents=agents,
        agents_valid=valid,
        agents_size=sizes,
        agents_type=types,
        agent_ids=tuple(str(x) for x in track_ids),
        map_features=features,
        drivable_areas=areas,
        metadata={
            "format": "av2-sensor",
            "start_timestamp_ns": int(grid[0]),
            "num_sweeps": int(len(sweeps)),
            "agent_categories": tuple(categories),
            "ego_box_from_annotations": bool(len(ego_rows)),
            "nonfinite_steps_marked_invalid": bad,
        },
    )
