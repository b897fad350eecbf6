"""Argoverse 2 reader (motion forecasting and sensor logs), format detection, and shared helpers."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from boxplan.scene.frames import ego_from_world, transform_points, transform_poses, world_from_pose
from boxplan.scene.readers import read_av2, read_av2_map, read_scenarios
from boxplan.scene.readers._common import (
    DEFAULT_AGENT_SIZES,
    masked_velocity,
    quaternion_to_rotation,
    rotation_yaw,
)
from boxplan.scene.readers.av2 import AV2_EGO_SIZE, MF_OBJECT_TYPES, SENSOR_CATEGORIES
from boxplan.scene.scenario import AgentType, MapType, Scenario, ScenarioError
from tests.conftest import shared_data
from tests.scene.test_scenarionet import _scenario_dict

BASE_NS = 315_000_000_000_000_000


def _angle_err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz) of a rotation about z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


# ----------------------------------------------------------------------------- map JSON


def _pts(xy) -> list[dict]:
    return [{"x": float(x), "y": float(y), "z": 3.0} for x, y in xy]


def _map_json(with_centerline: bool = False) -> dict:
    lane = {
        "id": 7,
        "is_intersection": False,
        "lane_type": "VEHICLE",
        "left_lane_boundary": _pts([(0, 1.75), (10, 1.75)]),
        "right_lane_boundary": _pts([(0, -1.75), (4, -1.75), (10, -1.75)]),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_mark_type": "SOLID_WHITE",
        "predecessors": [6],
        "successors": [8, 9],
        "left_neighbor_id": None,
        "right_neighbor_id": None,
    }
    if with_centerline:
        lane["centerline"] = _pts([(0, 0.1), (10, 0.1)])
    return {
        "lane_segments": {"7": lane},
        "pedestrian_crossings": {
            "20": {"id": 20, "edge1": _pts([(2, -2), (2, 2)]), "edge2": _pts([(5, -2), (5, 2)])}
        },
        "drivable_areas": {
            "30": {"id": 30, "area_boundary": _pts([(-1, -3), (11, -3), (11, 3), (-1, 3)])},
            "31": {"id": 31, "area_boundary": _pts([(0, 0), (1, 1)])},  # degenerate: skipped
        },
    }


def test_map_lanes_crossings_and_areas(tmp_path: Path) -> None:
    path = tmp_path / "log_map_archive_x.json"
    path.write_text(json.dumps(_map_json()))
    features, areas = read_av2_map(path)
    by_id = {f.id: f for f in features}
    assert set(by_id) == {"7", "7:left", "7:right", "20"}
    lane = by_id["7"]
    assert lane.type == MapType.LANE
    # Centre line = mean of the boundaries resampled to 3 points by arc length.
    np.testing.assert_allclose(lane.polyline, [[0, 0], [5, 0], [10, 0]], atol=1e-12)
    np.testing.assert_allclose(lane.polygon, [[0, 1.75], [10, 1.75], [10, -1.75], [4, -1.75], [0, -1.75]])
    assert lane.entry_lanes == ("6",) and lane.exit_lanes == ("8", "9")
    assert by_id["7:left"].type == MapType.LANE_BOUNDARY and by_id["7:right"].polyline.shape == (3, 2)
    walk = by_id["20"]
    assert walk.type == MapType.CROSSWALK
    np.testing.assert_allclose(walk.polygon, [[2, -2], [2, 2], [5, 2], [5, -2]])
    np.testing.assert_allclose(walk.polyline, [[2, -2], [2, 2], [5, 2], [5, -2], [2, -2]])
    assert len(areas) == 1 and areas[0].shape == (4, 2)


def test_map_centerline_from_file_when_present(tmp_path: Path) -> None:
    path = tmp_path / "log_map_archive_x.json"
    path.write_text(json.dumps(_map_json(with_centerline=True)))
    features, _ = read_av2_map(path)
    np.testing.assert_allclose(features[0].polyline, [[0, 0.1], [10, 0.1]])


def test_empty_map_gives_no_features(tmp_path: Path) -> None:
    path = tmp_path / "log_map_archive_x.json"
    path.write_text("{}")
    assert read_av2_map(path) == ((), ())


def test_bad_map_json(tmp_path: Path) -> None:
    path = tmp_path / "log_map_archive_x.json"
    data = _map_json()
    del data["lane_segments"]["7"]["right_lane_boundary"]
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError, match=r"lane_segments\['7'\]: missing key 'right_lane_boundary'"):
        read_av2_map(path)
    path.write_text('{"lane_segments": {')
    with pytest.raises(ScenarioError, match="cannot read map JSON"):
        read_av2_map(path)


# ----------------------------------------------------------------------------- motion forecasting


def _mf_rows() -> pd.DataFrame:
    rows = []
    for step in range(4):
        rows.append(("AV", "vehicle", step, 1.0 * step, 0.0, 0.0, 10.0, 0.0, step < 2))
    for step in (1, 2, 3):
        rows.append(("a1", "construction", step, 5.0, 5.0, 0.0, 0.0, 0.0, step < 2))
    for step in (0, 1, 2, 3):
        rows.append(("a2", "bus", step, 0.0, 2.0 * step, np.pi / 2, 0.0, 20.0, step < 2))
    cols = ["track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x",
            "velocity_y", "observed"]  # fmt: skip
    df = pd.DataFrame(rows, columns=cols)
    df["scenario_id"] = "mf-toy"
    df["city"] = "pittsburgh"
    df["num_timestamps"] = 4
    return df


def _write_mf(folder: Path, df: pd.DataFrame, map_json: dict | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "scenario_mf-toy.parquet"
    df.to_parquet(path)
    (folder / "log_map_archive_mf-toy.json").write_text(
        json.dumps(map_json if map_json is not None else _map_json())
    )
    return path


def test_mf_known_answers(tmp_path: Path) -> None:
    (s,) = read_av2(_write_mf(tmp_path / "mf", _mf_rows()))
    assert s.scenario_id == "mf-toy" and s.agent_ids == ("a1", "a2")
    np.testing.assert_allclose(s.timestamps, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(s.ego[:, 0], [0, 1, 2, 3])
    np.testing.assert_allclose(s.ego_size, AV2_EGO_SIZE)
    assert s.agents_valid.tolist() == [[False, True, True, True], [True, True, True, True]]
    assert [AgentType(t) for t in s.agents_type] == [AgentType.BARRIER, AgentType.BUS]
    np.testing.assert_allclose(
        s.agents_size, [DEFAULT_AGENT_SIZES[AgentType.BARRIER], DEFAULT_AGENT_SIZES[AgentType.BUS]]
    )
    np.testing.assert_allclose(s.agents[1, :, 1], [0, 2, 4, 6])
    assert np.all(s.agents[0, 0] == 0.0)
    assert s.metadata["num_observed_steps"] == 2 and s.metadata["city"] == "pittsburgh"
    assert len(s.map_features) == 4 and len(s.drivable_areas) == 1


def test_mf_nan_at_valid_row_becomes_invalid(tmp_path: Path) -> None:
    df = _mf_rows()
    df.loc[(df.track_id == "a2") & (df.timestep == 2), "position_x"] = np.nan
    (s,) = read_av2(_write_mf(tmp_path / "mf", df))
    assert s.agents_valid[1].tolist() == [True, True, False, True]
    assert s.metadata["nonfinite_steps_marked_invalid"] == 1 and np.all(np.isfinite(s.agents))


def test_mf_only_the_ego(tmp_path: Path) -> None:
    df = _mf_rows()
    (s,) = read_av2(_write_mf(tmp_path / "mf", df[df.track_id == "AV"]))
    assert s.num_agents == 0 and s.agents.shape == (0, 4, 5)


def test_mf_bad_input(tmp_path: Path) -> None:
    df = _mf_rows()
    with pytest.raises(ScenarioError, match="no track with track_id 'AV'"):
        read_av2(_write_mf(tmp_path / "noego", df[df.track_id != "AV"]))
    with pytest.raises(ScenarioError, match=r"missing column\(s\) \['heading'\]"):
        read_av2(_write_mf(tmp_path / "nohead", df.drop(columns=["heading"])))
    path = _write_mf(tmp_path / "cut", df)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ScenarioError, match="scenario_mf-toy.parquet: cannot read table"):
        read_av2(path)
    nomap = _write_mf(tmp_path / "nomap", df)
    (nomap.parent / "log_map_archive_mf-toy.json").unlink()
    with pytest.raises(ScenarioError, match="no map file"):
        read_av2(nomap)


def test_mf_empty_map(tmp_path: Path) -> None:
    (s,) = read_av2(_write_mf(tmp_path / "mf", _mf_rows(), map_json={}))
    assert s.map_features == () and s.drivable_areas == ()


# ----------------------------------------------------------------------------- sensor logs (synthetic)

SWEEPS = 16


def _sweep_ns() -> np.ndarray:
    """Sweeps 100 ms apart on average, odd ones 0.5 ms early (as real sweeps jitter)."""
    k = np.arange(SWEEPS)
    return BASE_NS + k * 100_000_000 - (k % 2) * 500_000


def _write_sensor_log(
    folder: Path,
    *,
    yaw0: float = 0.5,
    yaw_rate: float = 0.0,
    speed: float = 10.0,
    tilt: tuple[float, float] = (0.0, 0.0),
    drop: tuple[str, int] | None = None,
    nan: tuple[str, int] | None = None,
    with_ego: bool = False,
) -> dict:
    """A log with an ego driving from (100, 200) at `speed` along yaw0 (+ yaw_rate t), a car riding along
    at (10, 2, 0.5) in the ego frame turned by 0.2 rad, and a pedestrian standing at city (130, 230)."""
    folder.mkdir(parents=True, exist_ok=True)
    sweeps = _sweep_ns()
    pose_t = np.union1d(BASE_NS - 20_000_000 + np.arange(0, 1_700_000_000, 5_000_000), sweeps)
    t = (pose_t - BASE_NS) * 1e-9

    def ego_at(ts):
        yaw = yaw0 + yaw_rate * ts
        if yaw_rate == 0:
            xy = np.stack([100 + speed * ts * np.cos(yaw0), 200 + speed * ts * np.sin(yaw0)], -1)
        else:
            r = speed / yaw_rate
            xy = np.stack(
                [100 + r * (np.sin(yaw) - np.sin(yaw0)), 200 - r * (np.cos(yaw) - np.cos(yaw0))], -1
            )
        return xy, yaw

    xy, yaw = ego_at(t)
    rot = Rotation.from_euler(
        "ZYX", np.stack([yaw, np.full_like(yaw, tilt[0]), np.full_like(yaw, tilt[1])], -1)
    )
    q = rot.as_quat()  # x, y, z, w
    pd.DataFrame(
        {
            "timestamp_ns": pose_t,
            "qw": q[:, 3],
            "qx": q[:, 0],
            "qy": q[:, 1],
            "qz": q[:, 2],
            "tx_m": xy[:, 0],
            "ty_m": xy[:, 1],
            "tz_m": np.full(len(t), -20.0),
        }  # fmt: skip
    ).to_feather(folder / "city_SE3_egovehicle.feather")

    rows = []
    ped_city = np.array([130.0, 230.0, -20.0])
    pose_rot = {ts: rot[i] for i, ts in enumerate(pose_t)}
    pose_xyz = {ts: np.array([xy[i, 0], xy[i, 1], -20.0]) for i, ts in enumerate(pose_t)}
    for k, ts in enumerate(sweeps):
        r = pose_rot[ts]
        car_q = _yaw_quat(0.2)
        ped_ego = r.inv().apply(ped_city - pose_xyz[ts])
        for tid, cat, p, qq, size in (
            ("car", "REGULAR_VEHICLE", (10.0, 2.0, 0.5), car_q, (4.0 + 0.1 * (k % 3), 1.9)),
            ("ped", "PEDESTRIAN", tuple(ped_ego), _yaw_quat(0.0), (0.6, 0.7)),
        ):
            if drop == (tid, k):
                continue
            p = list(p)
            if nan == (tid, k):
                p[0] = np.nan
            rows.append((ts, tid, cat, size[0], size[1], 1.5, *qq, *p, 10))
        if with_ego:
            rows.append((ts, "me", "EGO_VEHICLE", 4.877, 2.0, 1.47, 1.0, 0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 1))
    cols = ["timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz",
            "tx_m", "ty_m", "tz_m", "num_interior_pts"]  # fmt: skip
    pd.DataFrame(rows, columns=cols).to_feather(folder / "annotations.feather")
    (folder / "map").mkdir(exist_ok=True)
    (folder / "map" / "log_map_archive_x.json").write_text(json.dumps(_map_json()))
    return {"ego_at": ego_at, "sweeps": sweeps, "rot": pose_rot, "xyz": pose_xyz}


def test_sensor_log_straight_drive_known_answers(tmp_path: Path) -> None:
    truth = _write_sensor_log(tmp_path / "log", speed=10.0, yaw0=0.5)
    (s,) = read_av2(tmp_path / "log")
    assert s.num_steps == SWEEPS and s.scenario_id == "log"
    np.testing.assert_allclose(s.timestamps, np.arange(SWEEPS) * 0.1, atol=1e-12)
    g = s.timestamps
    ego_xy, _ = truth["ego_at"](g)
    heading = np.array([np.cos(0.5), np.sin(0.5)])
    np.testing.assert_allclose(s.ego[:, :2], ego_xy, atol=1e-6)
    np.testing.assert_allclose(s.ego[:, 2], 0.5, atol=1e-9)
    np.testing.assert_allclose(s.ego[:, 3:5], np.tile(10 * heading, (SWEEPS, 1)), atol=1e-5)
    car, ped = s.agent_ids.index("car"), s.agent_ids.index("ped")
    rot = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    # Linear motion: interpolating the jittered sweeps onto the grid is exact.
    np.testing.assert_allclose(s.agents[car, :, :2], ego_xy + rot @ [10.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(s.agents[car, :, 2], 0.7, atol=1e-9)
    np.testing.assert_allclose(s.agents[car, :, 3:5], np.tile(10 * heading, (SWEEPS, 1)), atol=1e-5)
    np.testing.assert_allclose(s.agents[ped, :, :2], np.tile([130.0, 230.0], (SWEEPS, 1)), atol=1e-6)
    np.testing.assert_allclose(s.agents[ped, :, 3:5], 0.0, atol=1e-5)
    assert s.agents_valid.all()
    np.testing.assert_allclose(s.agents_size[car], [4.1, 1.9])  # median of 4.0, 4.1, 4.2 repeating
    assert (
        AgentType(s.agents_type[car]) == AgentType.CAR
        and AgentType(s.agents_type[ped]) == AgentType.PEDESTRIAN
    )
    np.testing.assert_allclose(s.ego_size, AV2_EGO_SIZE)
    assert s.metadata["ego_box_from_annotations"] is False and s.metadata["num_sweeps"] == SWEEPS


def test_sensor_log_turning_tilted_ego_matches_scipy(tmp_path: Path) -> None:
    truth = _write_sensor_log(tmp_path / "log", yaw0=-2.0, yaw_rate=0.8, speed=8.0, tilt=(0.03, -0.02))
    (s,) = read_av2(tmp_path / "log")
    car = s.agent_ids.index("car")
    sweeps = truth["sweeps"]
    for k in range(0, SWEEPS, 2):  # even sweeps fall exactly on the grid
        r, t = truth["rot"][sweeps[k]], truth["xyz"][sweeps[k]]
        expected = r.apply([10.0, 2.0, 0.5]) + t
        np.testing.assert_allclose(s.agents[car, k, :2], expected[:2], atol=1e-9)
        yaw = (r * Rotation.from_euler("z", 0.2)).as_euler("ZYX")[0]
        assert _angle_err(s.agents[car, k, 2], yaw) < 1e-9
        assert _angle_err(s.ego[k, 2], r.as_euler("ZYX")[0]) < 1e-9


def test_sensor_log_gaps_nan_and_ego_box(tmp_path: Path) -> None:
    truth = _write_sensor_log(tmp_path / "log", drop=("car", 7), nan=("ped", 3), with_ego=True)
    (s,) = read_av2(tmp_path / "log")
    car, ped = s.agent_ids.index("car"), s.agent_ids.index("ped")
    assert "me" not in s.agent_ids and s.num_agents == 2
    assert np.flatnonzero(~s.agents_valid[car]).tolist() == [7]
    assert np.flatnonzero(~s.agents_valid[ped]).tolist() == [3]
    assert s.metadata["nonfinite_steps_marked_invalid"] == 1 and np.all(np.isfinite(s.agents))
    # Velocities beside the gap come from one-sided differences: still exact for linear motion.
    heading = np.array([np.cos(0.5), np.sin(0.5)])
    np.testing.assert_allclose(s.agents[car, [6, 8], 3:5], np.tile(10 * heading, (2, 1)), atol=1e-5)
    # The EGO_VEHICLE cuboid sits 1.5 m ahead of the ego-frame origin: that is the box centre.
    ego_xy, _ = truth["ego_at"](s.timestamps)
    np.testing.assert_allclose(s.ego[:, :2], ego_xy + 1.5 * heading, atol=1e-6)
    np.testing.assert_allclose(s.ego_size, [4.877, 2.0])


def test_sensor_log_bad_input(tmp_path: Path) -> None:
    _write_sensor_log(tmp_path / "log")
    ann = pd.read_feather(tmp_path / "log" / "annotations.feather")
    ann.drop(columns=["qz"]).to_feather(tmp_path / "log" / "annotations.feather")
    with pytest.raises(ScenarioError, match=r"annotations.feather: missing column\(s\) \['qz'\]"):
        read_av2(tmp_path / "log")
    ann.iloc[:0].to_feather(tmp_path / "log" / "annotations.feather")
    with pytest.raises(ScenarioError, match="no annotations"):
        read_av2(tmp_path / "log")
    ann[ann.timestamp_ns > ann.timestamp_ns.min()].reset_index(drop=True).assign(
        timestamp_ns=lambda d: d.timestamp_ns + 10**10
    ).to_feather(tmp_path / "log" / "annotations.feather")
    with pytest.raises(ScenarioError, match="ego poses do not cover the annotated sweeps"):
        read_av2(tmp_path / "log")
    poses = tmp_path / "log" / "city_SE3_egovehicle.feather"
    poses.write_bytes(poses.read_bytes()[:64])
    with pytest.raises(ScenarioError, match="city_SE3_egovehicle.feather: cannot read table"):
        read_av2(tmp_path / "log")


# ----------------------------------------------------------------------------- read_scenarios


def test_read_scenarios_detects_formats(tmp_path: Path) -> None:
    (tmp_path / "sn" / "db").mkdir(parents=True)
    (tmp_path / "sn" / "db" / "x.pkl").write_bytes(pickle.dumps(_scenario_dict()))
    _write_mf(tmp_path / "av" / "mf", _mf_rows())
    _write_sensor_log(tmp_path / "av" / "logs" / "log1")
    got = read_scenarios(tmp_path)
    assert [s.metadata["format"] for s in got] == ["av2-sensor", "av2-motion-forecasting", "scenarionet"]
    assert [s.scenario_id for s in read_scenarios(tmp_path / "sn" / "db" / "x.pkl")] == ["toy-1"]
    assert [s.scenario_id for s in read_scenarios(tmp_path / "av" / "mf" / "scenario_mf-toy.parquet")] == [
        "mf-toy"
    ]


def test_read_scenarios_unknown_paths(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such file or folder"):
        read_scenarios(tmp_path / "missing")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "notes.txt").write_text("hello")
    with pytest.raises(ScenarioError, match="no scenarios found"):
        read_scenarios(tmp_path / "docs")
    with pytest.raises(ScenarioError, match="unknown scenario file type"):
        read_scenarios(tmp_path / "docs" / "notes.txt")
    with pytest.raises(ScenarioError, match="no Argoverse 2 data found"):
        read_av2(tmp_path / "docs")


# ----------------------------------------------------------------------------- helpers (properties)


@settings(max_examples=50, deadline=None)
@given(
    v=st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
    p0=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
    mask=st.lists(st.booleans(), min_size=1, max_size=30),
)
def test_masked_velocity_is_exact_for_constant_velocity(v, p0, mask) -> None:
    valid = np.array(mask)[None]
    t = np.arange(valid.shape[1]) * 0.1
    pos = (np.array(p0) + np.outer(t, v))[None]
    pos[~valid] = np.nan  # garbage at invalid steps must not leak
    got = masked_velocity(pos, valid, 0.1)[0]
    has_neighbour = np.zeros_like(valid[0])
    has_neighbour[1:] |= valid[0, :-1]
    has_neighbour[:-1] |= valid[0, 1:]
    usable = valid[0] & has_neighbour
    np.testing.assert_allclose(got[usable], np.tile(v, (usable.sum(), 1)), atol=1e-6)
    assert np.all(got[~usable] == 0.0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_rotation_matches_scipy(q) -> None:
    q = np.array(q)
    r = quaternion_to_rotation(q)
    expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    np.testing.assert_allclose(r, expected, atol=1e-12)
    if np.hypot(r[0, 0], r[1, 0]) > 0.2:  # yaw is defined away from gimbal lock (x axis near vertical)
        assert _angle_err(rotation_yaw(r), Rotation.from_matrix(expected).as_euler("ZYX")[0]) < 1e-9


def test_type_tables_cover_the_dataset_taxonomies() -> None:
    mf = {"vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background", "construction",
          "riderless_bicycle", "unknown"}  # fmt: skip
    assert mf <= set(MF_OBJECT_TYPES)
    sensor = {  # the 30 classes of the AV2 sensor-dataset taxonomy
        "REGULAR_VEHICLE", "PEDESTRIAN", "BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "STOP_SIGN",
        "BICYCLE", "LARGE_VEHICLE", "WHEELED_DEVICE", "BUS", "BOX_TRUCK", "SIGN", "TRUCK", "MOTORCYCLE",
        "BICYCLIST", "VEHICULAR_TRAILER", "TRUCK_CAB", "MOTORCYCLIST", "DOG", "SCHOOL_BUS", "WHEELED_RIDER",
        "STROLLER", "ARTICULATED_BUS", "MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_SIGN", "WHEELCHAIR",
        "RAILED_VEHICLE", "OFFICIAL_SIGNALER", "TRAFFIC_LIGHT_TRAILER", "ANIMAL",
    }  # fmt: skip
    assert set(SENSOR_CATEGORIES) == sensor


# ----------------------------------------------------------------------------- the real logs


@pytest.fixture(scope="module")
def real() -> list[Scenario]:
    return read_av2(shared_data("av2"))


def _mf_frame() -> pd.DataFrame:
    (path,) = shared_data("av2", "motion_forecasting").glob("*/scenario_*.parquet")
    return pd.read_parquet(path)


def test_real_layout(real) -> None:
    assert [s.metadata["format"] for s in real] == ["av2-motion-forecasting"] + ["av2-sensor"] * 3


def test_real_mf_counts_and_ego(real) -> None:
    s, df = real[0], _mf_frame()
    assert s.num_steps == 110 and s.num_agents == df.track_id.nunique() - 1 == 57
    assert int(s.agents_valid.sum()) + int(s.ego_valid.sum()) == len(df)
    av = df[df.track_id == "AV"].sort_values("timestep")
    np.testing.assert_array_equal(s.ego[av.timestep, 0], av.position_x)
    by_track = df.groupby("track_id").object_type.first()
    expected = sorted(int(MF_OBJECT_TYPES[by_track[t]]) for t in s.agent_ids)
    assert sorted(s.agents_type.tolist()) == expected
    np.testing.assert_allclose(s.agents_size, [DEFAULT_AGENT_SIZES[AgentType(t)] for t in s.agents_type])
    (mpath,) = shared_data("av2", "motion_forecasting").glob("*/log_map_archive_*.json")
    m = json.loads(mpath.read_text())
    assert len(s.map_features) == 3 * len(m["lane_segments"]) + len(m["pedestrian_crossings"])
    assert len(s.drivable_areas) == len(m["drivable_areas"])
    assert s.metadata["num_observed_steps"] == 50


def test_real_mf_ego_speed_from_positions_matches_logged(real) -> None:
    s = real[0]
    from_positions = np.linalg.norm(np.gradient(s.ego[:, :2], 0.1, axis=0), axis=1)
    err = np.abs(from_positions - np.linalg.norm(s.ego[:, 3:5], axis=1))[1:-1]
    assert np.median(err) < 0.15


def test_real_mf_headings_follow_logged_velocity(real) -> None:
    s = real[0]  # the direction of travel is the logged velocity's (10 Hz tracker positions are noisier)
    speed = np.linalg.norm(s.agents[..., 3:5], axis=-1)
    moving = s.agents_valid & (speed > 2.0)
    err = _angle_err(np.arctan2(s.agents[..., 4], s.agents[..., 3]), s.agents[..., 2])[moving]
    assert moving.sum() > 100 and np.median(err) < 0.05


def _log_folder(s: Scenario) -> Path:
    return Path(s.source)


def test_real_sensor_counts(real) -> None:
    for s in real[1:]:
        folder = _log_folder(s)
        (ann_path,) = [p for p in folder.glob("annotations*.feather")]
        ann = pd.read_feather(ann_path)
        tracks = ann[ann.category != "EGO_VEHICLE"].track_uuid.unique()
        assert s.num_agents == len(tracks) and set(s.agent_ids) == set(tracks)
        sweeps = np.sort(ann.timestamp_ns.unique())
        assert s.metadata["num_sweeps"] == len(sweeps)
        assert s.num_steps == round((sweeps[-1] - sweeps[0]) / 1e8) + 1
        np.testing.assert_allclose(np.diff(s.timestamps), 0.1, atol=1e-9)
        (mpath,) = (folder / "map").glob("log_map_archive_*.json")
        m = json.loads(mpath.read_text())
        assert len(s.map_features) == 3 * len(m["lane_segments"]) + len(m["pedestrian_crossings"])
        assert len(s.drivable_areas) == len(m["drivable_areas"])
        median = ann.groupby("track_uuid")[["length_m", "width_m"]].median()
        np.testing.assert_allclose(s.agents_size, median.loc[list(s.agent_ids)].to_numpy())
        assert np.all(np.isfinite(s.agents))


def test_real_sensor_first_sweep_matches_scipy_transform(real) -> None:
    for s in real[1:]:
        folder = _log_folder(s)
        (ann_path,) = folder.glob("annotations*.feather")
        ann = pd.read_feather(ann_path)
        poses = pd.read_feather(folder / "city_SE3_egovehicle.feather").set_index("timestamp_ns")
        first = ann[(ann.timestamp_ns == ann.timestamp_ns.min()) & (ann.category != "EGO_VEHICLE")]
        pose = poses.loc[first.timestamp_ns.iloc[0]]
        r = Rotation.from_quat([pose.qx, pose.qy, pose.qz, pose.qw])
        city = r.apply(first[["tx_m", "ty_m", "tz_m"]].to_numpy(copy=True)) + [
            pose.tx_m,
            pose.ty_m,
            pose.tz_m,
        ]
        yaw = (r * Rotation.from_quat(first[["qx", "qy", "qz", "qw"]].to_numpy(copy=True))).as_euler("ZYX")[
            :, 0
        ]
        idx = [s.agent_ids.index(t) for t in first.track_uuid]
        assert s.agents_valid[idx, 0].all()
        np.testing.assert_allclose(s.agents[idx, 0, :2], city[:, :2], atol=1e-9)
        assert np.max(_angle_err(s.agents[idx, 0, 2], yaw)) < 1e-9
        assert _angle_err(s.ego[0, 2], r.as_euler("ZYX")[0]) < 1e-9


def test_real_sensor_ego_speed_matches_200hz_poses(real) -> None:
    for s in real[1:]:
        poses = pd.read_feather(_log_folder(s) / "city_SE3_egovehicle.feather").sort_values("timestamp_ns")
        t = (poses.timestamp_ns.to_numpy() - s.metadata["start_timestamp_ns"]) * 1e-9
        h = 0.05  # central difference over +-50 ms of the raw poses, independent of the 10 Hz grid
        q = s.timestamps[1:-1]
        dx = np.interp(q + h, t, poses.tx_m) - np.interp(q - h, t, poses.tx_m)
        dy = np.interp(q + h, t, poses.ty_m) - np.interp(q - h, t, poses.ty_m)
        speed = np.hypot(dx, dy) / (2 * h)
        err = np.abs(speed - np.linalg.norm(s.ego[1:-1, 3:5], axis=1))
        assert speed.max() > 5.0 and np.median(err) < 0.05, (s.scenario_id, np.median(err))


def test_real_sensor_moving_agents_head_where_they_go(real) -> None:
    for s in real[1:]:
        p, v = s.agents[..., :2], s.agents_valid
        step = p[:, 2:] - p[:, :-2]
        moving = v[:, 2:] & v[:, :-2] & v[:, 1:-1] & (np.linalg.norm(step, axis=-1) / 0.2 > 2.0)
        err = _angle_err(np.arctan2(step[..., 1], step[..., 0]), s.agents[:, 1:-1, 2])[moving]
        assert moving.sum() > 100 and np.median(err) < 0.05, (s.scenario_id, np.median(err))
        ego_step = s.ego[2:, :2] - s.ego[:-2, :2]
        ego_moving = np.linalg.norm(ego_step, axis=-1) / 0.2 > 2.0
        ego_err = _angle_err(np.arctan2(ego_step[:, 1], ego_step[:, 0]), s.ego[1:-1, 2])[ego_moving]
        assert np.median(ego_err) < 0.05


def test_real_world_ego_world_round_trip(real) -> None:
    for s in real:
        t0 = s.num_steps // 2
        x, y, yaw = s.ego[t0, :3]
        ego_from, world_from = ego_from_world(x, y, yaw), world_from_pose(x, y, yaw)
        poses = s.agents[s.agents_valid][:, :3]
        back = transform_poses(world_from, transform_poses(ego_from, poses))
        np.testing.assert_allclose(back[:, :2], poses[:, :2], rtol=0, atol=1e-9)
        assert np.max(_angle_err(back[:, 2], poses[:, 2])) < 1e-9
        points = np.concatenate([f.polyline for f in s.map_features] + list(s.drivable_areas))
        back_pts = transform_points(world_from, transform_points(ego_from, points))
        np.testing.assert_allclose(back_pts, points, rtol=0, atol=1e-9)
