"""ScenarioNet reader: hand-made pickles with known answers, bad input, and the real nuScenes logs."""

from __future__ import annotations

import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from boxplan.scene.frames import ego_from_world, transform_points, transform_poses, world_from_pose
from boxplan.scene.readers import (
    UnsafePickleError,
    read_scenarionet,
    read_scenarionet_file,
    safe_load,
    scenarionet_files,
)
from boxplan.scene.readers.scenarionet import agent_type, map_type
from boxplan.scene.scenario import AgentType, MapType, Scenario, ScenarioError, TrafficLightState
from tests.conftest import shared_data

T = 6


def _track(
    kind: str, fine: str | None, xy0: tuple[float, float], v: tuple[float, float], size=(4.0, 2.0)
) -> dict:
    t = np.arange(T) * 0.1
    pos = np.stack([xy0[0] + v[0] * t, xy0[1] + v[1] * t, np.full(T, 7.0)], axis=1)  # z = 7 must vanish
    state = {
        "position": pos,
        "heading": np.full(T, np.arctan2(v[1], v[0])),
        "velocity": np.tile(np.array(v, dtype=float), (T, 1)),
        "length": np.full((T, 1), size[0]),
        "width": np.full((T, 1), size[1]),
        "height": np.full((T, 1), 1.5),
        "valid": np.ones(T),
    }
    meta = {"type": fine} if fine is not None else {}
    return {"type": kind, "state": state, "metadata": meta}


def _scenario_dict() -> dict:
    tracks = {
        "ego": _track(
            "VEHICLE", None, (0.0, 0.0), (10.0, 0.0), size=(1.73, 4.08)
        ),  # nuScenes-style swapped box
        "bus": _track("VEHICLE", "vehicle.bus.rigid", (20.0, 3.0), (5.0, 0.0), size=(11.0, 2.9)),
        "moto": _track("CYCLIST", "vehicle.motorcycle", (5.0, -3.0), (0.0, 4.0), size=(2.0, 0.7)),
        "barrier": _track(
            "TRAFFIC_BARRIER", "movable_object.barrier", (30.0, 5.0), (0.0, 0.0), size=(0.6, 2.0)
        ),
        "bike": _track("CYCLIST", "something.new", (1.0, 1.0), (1.0, 1.0), size=(1.7, 0.6)),
    }
    # The bus changes size mid-track and is invalid at the last two steps (with garbage there).
    tracks["bus"]["state"]["length"][:3] = 10.0
    tracks["bus"]["state"]["valid"][4:] = 0
    tracks["bus"]["state"]["position"][4:] = np.nan
    lane = [(0.0, 0.0, 0.3), (10.0, 0.0, 0.3), (20.0, 0.0, 0.3)]  # third column (heading or z) dropped
    map_features = {
        "lane1": {
            "type": "LANE_SURFACE_STREET",
            "polyline": lane,
            "polygon": [[0.0, -2.0], [20.0, -2.0], [20.0, 2.0], [0.0, 2.0]],
            "entry_lanes": ["lane0"],
            "exit_lanes": ["lane2", "lane3"],
            "speed_limit_kmh": 36,
        },
        "lane2": {
            "type": "LANE_FREEWAY",
            "polyline": np.array([[20.0, 0.0], [30.0, 0.0]]),
            "speed_limit_mph": 10,
        },
        "line": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": [[0.0, 2.0], [20.0, 2.0]]},
        "edge": {"type": "ROAD_EDGE_BOUNDARY", "polyline": [[0.0, 4.0], [20.0, 4.0]]},
        "walk": {"type": "CROSSWALK", "polygon": [[5.0, -2.0], [8.0, -2.0], [8.0, 2.0], [5.0, 2.0]]},
        "stop": {"type": "STOP_SIGN", "position": np.array([19.0, -2.5, 1.0]), "lane": ["lane1"]},
        "bump": {"type": "SPEED_BUMP", "polygon": [[12.0, -2.0], [12.5, -2.0], [12.5, 2.0]]},
        "drive": {"type": "DRIVEWAY", "polygon": [[0.0, 5.0], [2.0, 5.0], [2.0, 8.0], [0.0, 8.0]]},
        "odd": {"type": "SOMETHING_ELSE", "polyline": [[1.0, 1.0]]},
    }
    lights = {
        "tl": {
            "type": "TRAFFIC_LIGHT",
            "lane": "lane1",
            "stop_point": np.array([19.0, 0.0, 0.0]),
            "state": {"object_state": ["LANE_STATE_GO", "LANE_STATE_CAUTION", "LANE_STATE_STOP", None]},
        }
    }
    return {
        "id": "toy",
        "version": "test",
        "length": T,
        "metadata": {"sdc_id": "ego", "sample_rate": 0.1, "ts": np.arange(T) * 0.1, "scenario_id": "toy-1"},
        "tracks": tracks,
        "map_features": map_features,
        "dynamic_map_states": lights,
    }


def _write(path: Path, data: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data))
    return path


@pytest.fixture()
def toy(tmp_path: Path) -> Scenario:
    return read_scenarionet_file(_write(tmp_path / "toy.pkl", _scenario_dict()))


# ----------------------------------------------------------------------------- known answers


def test_ego_is_the_sdc_track_and_not_an_agent(toy: Scenario) -> None:
    assert toy.scenario_id == "toy-1"
    assert toy.agent_ids == ("bus", "moto", "barrier", "bike")
    np.testing.assert_allclose(toy.ego[:, 0], np.arange(T) * 1.0)
    np.testing.assert_allclose(toy.ego[:, 3:5], np.tile([10.0, 0.0], (T, 1)))
    # Logged 1.73 long x 4.08 wide while heading along +x: swapped back.
    np.testing.assert_allclose(toy.ego_size, [4.08, 1.73])
    assert toy.metadata["ego_size_swapped"] is True


def test_types_use_the_fine_category_when_known(toy: Scenario) -> None:
    assert [AgentType(t) for t in toy.agents_type] == [
        AgentType.BUS,
        AgentType.MOTORCYCLE,
        AgentType.BARRIER,
        AgentType.BICYCLE,  # unknown fine category: falls back to CYCLIST
    ]
    assert toy.metadata["agent_categories"] == ("vehicle.bus.rigid", "vehicle.motorcycle",
                                                "movable_object.barrier", "something.new")  # fmt: skip


@pytest.mark.parametrize(
    ("coarse", "fine", "expected"),
    [
        ("VEHICLE", "vehicle.car", AgentType.CAR),
        ("VEHICLE", "vehicle.truck", AgentType.TRUCK),
        ("VEHICLE", "vehicle.bus.bendy", AgentType.BUS),
        ("VEHICLE", "vehicle.trailer", AgentType.TRAILER),
        ("VEHICLE", "vehicle.construction", AgentType.CONSTRUCTION_VEHICLE),
        ("CYCLIST", "vehicle.bicycle", AgentType.BICYCLE),
        ("PEDESTRIAN", "human.pedestrian.adult", AgentType.PEDESTRIAN),
        ("TRAFFIC_CONE", "movable_object.trafficcone", AgentType.TRAFFIC_CONE),
        ("VEHICLE", "vehicle.carriage", AgentType.CAR),  # not 'vehicle.car' + '.': coarse type
        ("VEHICLE", "bus", AgentType.BUS),  # Lyft Level 5's flat names
        ("VEHICLE", "truck", AgentType.TRUCK),
        ("CYCLIST", "motorcycle", AgentType.MOTORCYCLE),
        ("VEHICLE", "other_vehicle", AgentType.CAR),
        ("VEHICLE", "VEHICLE", AgentType.CAR),  # Waymo, nuPlan and AV2 repeat the coarse type
        ("OTHER", "OTHER", AgentType.UNKNOWN),
        ("VEHICLE", None, AgentType.CAR),
        ("PEDESTRIAN", None, AgentType.PEDESTRIAN),
        ("TRAFFIC_CONE", None, AgentType.TRAFFIC_CONE),
        ("TRAFFIC_BARRIER", None, AgentType.BARRIER),
        ("TRAFFIC_OBJECT", None, AgentType.STATIC_OBJECT),
        ("UNSET", None, AgentType.UNKNOWN),
        ("MARTIAN", None, AgentType.UNKNOWN),
    ],
)
def test_agent_type_table(coarse: str, fine: str | None, expected: AgentType) -> None:
    assert agent_type(coarse, fine) == expected


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("LANE_SURFACE_STREET", MapType.LANE),
        ("LANE_BIKE_LANE", MapType.LANE),
        ("ROAD_LINE_SOLID_DOUBLE_YELLOW", MapType.ROAD_LINE),
        ("UNKNOWN_LINE", MapType.ROAD_LINE),
        ("ROAD_EDGE_MEDIAN", MapType.ROAD_EDGE),
        ("ROAD_EDGE_SIDEWALK", MapType.ROAD_EDGE),
        ("CROSSWALK", MapType.CROSSWALK),
        ("STOP_SIGN", MapType.STOP_LINE),
        ("SPEED_BUMP", MapType.SPEED_BUMP),
        ("DRIVEWAY", MapType.DRIVEWAY),
        ("BUILDING", MapType.OTHER),
    ],
)
def test_map_type_table(name: str, expected: MapType) -> None:
    assert map_type(name) == expected


def test_sizes_are_medians_over_valid_steps(toy: Scenario) -> None:
    # bus length: 10, 10, 10, 11 at the valid steps 0..3 -> median 10.
    np.testing.assert_allclose(toy.agents_size, [[10.0, 2.9], [2.0, 0.7], [0.6, 2.0], [1.7, 0.6]])


def test_invalid_steps_are_zeroed_and_z_is_dropped(toy: Scenario) -> None:
    assert toy.agents_valid[0].tolist() == [True] * 4 + [False] * 2
    assert np.all(np.isfinite(toy.agents)) and np.all(toy.agents[0, 4:] == 0.0)
    np.testing.assert_allclose(
        toy.agents[1, :, :2], np.stack([np.full(T, 5.0), -3.0 + 0.4 * np.arange(T)], 1)
    )
    assert toy.agents.shape == (4, T, 5)


def test_map_features(toy: Scenario) -> None:
    by_id = {f.id: f for f in toy.map_features}
    assert len(by_id) == 9 and toy.metadata["skipped_map_features"] == 0
    lane = by_id["lane1"]
    assert lane.type == MapType.LANE
    np.testing.assert_allclose(lane.polyline, [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    assert lane.polygon.shape == (4, 2)
    assert lane.entry_lanes == ("lane0",) and lane.exit_lanes == ("lane2", "lane3")
    assert lane.speed_limit == pytest.approx(10.0)  # 36 km/h
    assert by_id["lane2"].speed_limit == pytest.approx(4.4704)  # 10 mph
    assert by_id["line"].type == MapType.ROAD_LINE and by_id["edge"].type == MapType.ROAD_EDGE
    walk = by_id["walk"]
    assert walk.type == MapType.CROSSWALK and walk.polygon.shape == (4, 2)
    np.testing.assert_allclose(walk.polyline[[0, -1]], [[5.0, -2.0], [5.0, -2.0]])  # closed outline
    assert walk.polyline.shape == (5, 2)
    np.testing.assert_allclose(by_id["stop"].polyline, [[19.0, -2.5]])
    assert by_id["stop"].type == MapType.STOP_LINE
    assert by_id["bump"].type == MapType.SPEED_BUMP and by_id["drive"].type == MapType.DRIVEWAY
    assert by_id["odd"].type == MapType.OTHER
    # Drivable areas: the lane polygons.
    assert len(toy.drivable_areas) == 1
    np.testing.assert_allclose(toy.drivable_areas[0], lane.polygon)


def test_traffic_lights(toy: Scenario) -> None:
    (light,) = toy.traffic_lights
    assert light.lane_id == "lane1"
    np.testing.assert_allclose(light.position, [19.0, 0.0])
    assert light.state.tolist() == [
        TrafficLightState.GREEN,
        TrafficLightState.YELLOW,
        TrafficLightState.RED,
        TrafficLightState.UNKNOWN,  # None
        TrafficLightState.UNKNOWN,  # past the end of the logged series
        TrafficLightState.UNKNOWN,
    ]


def test_missing_velocity_is_differenced_from_positions(tmp_path: Path) -> None:
    data = _scenario_dict()
    del data["tracks"]["moto"]["state"]["velocity"]
    s = read_scenarionet_file(_write(tmp_path / "novel.pkl", data))
    np.testing.assert_allclose(s.agents[1, :, 3:5], np.tile([0.0, 4.0], (T, 1)), atol=1e-9)


# ----------------------------------------------------------------------------- bad input


def test_nan_at_a_valid_step_becomes_invalid(tmp_path: Path) -> None:
    data = _scenario_dict()
    data["tracks"]["moto"]["state"]["position"][2, 0] = np.nan
    data["tracks"]["ego"]["state"]["heading"][3] = np.inf
    s = read_scenarionet_file(_write(tmp_path / "nan.pkl", data))
    assert s.agents_valid[1].tolist() == [True, True, False, True, True, True]
    assert s.ego_valid.tolist() == [True, True, True, False, True, True]
    assert s.metadata["nonfinite_steps_marked_invalid"] == 2
    assert np.all(np.isfinite(s.agents)) and np.all(np.isfinite(s.ego))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("metadata"), "missing key 'metadata'"),
        (lambda d: d.pop("tracks"), "missing key 'tracks'"),
        (lambda d: d["metadata"].pop("sdc_id"), "missing key 'metadata.sdc_id'"),
        (lambda d: d["metadata"].__setitem__("sdc_id", "nobody"), "sdc_id = 'nobody' names no track"),
        (
            lambda d: d["tracks"]["bus"]["state"].pop("position"),
            r"missing key 'tracks\['bus'\].state.position'",
        ),
        (lambda d: d["tracks"]["bus"].pop("state"), r"missing key 'tracks\['bus'\].state'"),
        (lambda d: d["map_features"]["line"].pop("type"), r"missing key 'map_features\['line'\].type'"),
        (
            lambda d: d["tracks"]["bus"]["state"].__setitem__("position", np.zeros((T - 1, 3))),
            r"tracks\['bus'\].state.position: expected shape \[6, >=2\], got \(5, 3\)",
        ),
        (
            lambda d: d["tracks"]["moto"]["state"].__setitem__("heading", np.zeros((T, 2))),
            r"tracks\['moto'\].state.heading: expected shape \[6\]",
        ),
    ],
)
def test_malformed_files_name_file_and_key(tmp_path: Path, edit, message: str) -> None:
    data = _scenario_dict()
    edit(data)
    path = _write(tmp_path / "bad.pkl", data)
    with pytest.raises(ScenarioError, match=message) as err:
        read_scenarionet_file(path)
    assert str(path) in str(err.value)


def test_not_a_dict(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="must be a dict"):
        read_scenarionet_file(_write(tmp_path / "list.pkl", [1, 2, 3]))


def test_truncated_pickle(tmp_path: Path) -> None:
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(_scenario_dict())[:500])
    with pytest.raises(ScenarioError, match=r"cut.pkl: not a readable pickle"):
        read_scenarionet(path)


def test_code_running_pickle_is_refused(tmp_path: Path) -> None:
    import os

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'ran'}",))

    data = _scenario_dict()
    data["metadata"]["payload"] = Evil()
    _write(tmp_path / "db" / "evil.pkl", data)
    with pytest.raises(UnsafePickleError, match="evil.pkl: refused to unpickle global"):
        read_scenarionet(tmp_path / "db")
    assert not (tmp_path / "ran").exists()


def test_empty_map_is_allowed(tmp_path: Path) -> None:
    data = _scenario_dict()
    data["map_features"] = {}
    data["dynamic_map_states"] = {}
    s = read_scenarionet_file(_write(tmp_path / "nomap.pkl", data))
    assert s.map_features == () and s.drivable_areas == () and s.traffic_lights == ()


def test_no_agents_is_allowed(tmp_path: Path) -> None:
    data = _scenario_dict()
    data["tracks"] = {"ego": data["tracks"]["ego"]}
    s = read_scenarionet_file(_write(tmp_path / "alone.pkl", data))
    assert s.num_agents == 0 and s.agents.shape == (0, T, 5) and s.agents_size.shape == (0, 2)


def test_map_feature_without_geometry_is_skipped(tmp_path: Path) -> None:
    data = _scenario_dict()
    data["map_features"]["ghost"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": [[np.nan, 0.0]]}
    s = read_scenarionet_file(_write(tmp_path / "ghost.pkl", data))
    assert "ghost" not in {f.id for f in s.map_features} and s.metadata["skipped_map_features"] == 1


# ----------------------------------------------------------------------------- databases


def _named(i: int) -> dict:
    data = _scenario_dict()
    data["metadata"]["scenario_id"] = f"s{i}"
    return data


def test_bare_database_folder(tmp_path: Path) -> None:
    for i in (1, 0):
        _write(tmp_path / f"{i}.pkl", _named(i))
    assert [s.scenario_id for s in read_scenarionet(tmp_path)] == ["s0", "s1"]


def test_summary_lists_the_files(tmp_path: Path) -> None:
    _write(tmp_path / "a.pkl", _named(0))
    _write(tmp_path / "b.pkl", _named(1))
    _write(tmp_path / "stray.pkl", _named(2))  # not in the summary: not read
    _write(tmp_path / "dataset_summary.pkl", {"b.pkl": {}, "a.pkl": {}})
    assert [s.scenario_id for s in read_scenarionet(tmp_path)] == ["s1", "s0"]


def test_mapping_points_into_sub_folders(tmp_path: Path) -> None:
    _write(tmp_path / "part" / "a.pkl", _named(0))
    _write(tmp_path / "b.pkl", _named(1))
    _write(tmp_path / "dataset_mapping.pkl", {"a.pkl": "part", "b.pkl": ""})
    assert [s.scenario_id for s in read_scenarionet(tmp_path)] == ["s0", "s1"]
    # Naming the index file reads its database.
    assert len(read_scenarionet(tmp_path / "dataset_mapping.pkl")) == 2


@pytest.mark.parametrize("target", ["..", "../outside", "/tmp", "part/../.."])
def test_mapping_that_leaves_the_database_is_refused(tmp_path: Path, target: str) -> None:
    db = tmp_path / "db"
    _write(tmp_path / "a.pkl", _named(0))  # reachable as db/.. /a.pkl
    _write(tmp_path / "outside" / "a.pkl", _named(0))
    _write(db / "dataset_mapping.pkl", {"a.pkl": target})
    with pytest.raises(ScenarioError, match="outside the database folder"):
        read_scenarionet(db)


def test_mapping_with_absolute_file_name_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "db"
    victim = _write(tmp_path / "victim.pkl", _named(0))
    _write(db / "dataset_mapping.pkl", {str(victim): ""})
    with pytest.raises(ScenarioError, match="outside the database folder"):
        read_scenarionet(db)


def test_index_listing_a_missing_file(tmp_path: Path) -> None:
    _write(tmp_path / "dataset_summary.pkl", {"gone.pkl": {}})
    with pytest.raises(ScenarioError, match="lists 'gone.pkl' but"):
        read_scenarionet(tmp_path)


def test_folder_without_pickles(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScenarioError, match="no ScenarioNet scenario pickles"):
        read_scenarionet(tmp_path)
    with pytest.raises(ScenarioError, match="no such file or folder"):
        read_scenarionet(tmp_path / "nope")


# ----------------------------------------------------------------------------- the real logs

SCENES = {
    "nuscenes_0": ["scene-0061", "scene-0103"],  # dataset_mapping.pkl only
    "nuscenes_1": ["scene-0553", "scene-0655"],  # dataset_summary.pkl only
    "nuscenes_2": ["scene-0757", "scene-0796"],  # bare files 0.pkl, 1.pkl
    "nuscenes_4": ["scene-1094", "scene-1100"],  # both index files
}
WAYMO = ["2a1e44d405a6833f", "8a346109094cd5aa", "c403d5992cab9e0"]  # bare files, no index


def _read_all(*folders: str) -> list[tuple[Path, dict, Scenario]]:
    root = shared_data("scenarionet")
    files = [f for folder in folders for f in scenarionet_files(root / folder)]
    return [(f, safe_load(f), read_scenarionet_file(f)) for f in files]


@pytest.fixture(scope="module")
def real() -> list[tuple[Path, dict, Scenario]]:
    """The nuScenes-mini databases."""
    return _read_all(*sorted(SCENES))


@pytest.fixture(scope="module")
def waymo() -> list[tuple[Path, dict, Scenario]]:
    return _read_all("waymo")


@pytest.mark.parametrize("folder", sorted(SCENES))
def test_real_database_layouts(folder: str) -> None:
    scenarios = read_scenarionet(shared_data("scenarionet", folder))
    assert sorted(s.scenario_id for s in scenarios) == SCENES[folder]


def test_real_folder_of_databases() -> None:
    scenarios = read_scenarionet(shared_data("scenarionet"))
    assert sorted(s.scenario_id for s in scenarios) == sorted(sum(SCENES.values(), WAYMO))


def test_real_counts_match_the_files(real) -> None:
    for _, raw, s in real:
        tracks = raw["tracks"]
        sdc = raw["metadata"]["sdc_id"]
        assert s.num_steps == raw["length"] and s.num_agents == len(tracks) - 1
        assert sdc not in s.agent_ids
        coarse = Counter(t["type"] for k, t in tracks.items() if k != sdc)
        got = Counter(AgentType(t).name for t in s.agents_type)
        assert got["PEDESTRIAN"] == coarse["PEDESTRIAN"]
        assert got["TRAFFIC_CONE"] == coarse["TRAFFIC_CONE"] and got["BARRIER"] == coarse["TRAFFIC_BARRIER"]
        fine = Counter(t["metadata"]["type"] for k, t in tracks.items() if k != sdc)
        assert got["BUS"] == fine["vehicle.bus.rigid"] + fine["vehicle.bus.bendy"]
        assert got["TRUCK"] == fine["vehicle.truck"] and got["TRAILER"] == fine["vehicle.trailer"]
        assert got["MOTORCYCLE"] == fine["vehicle.motorcycle"] and got["BICYCLE"] == fine["vehicle.bicycle"]
        assert got["CAR"] == fine["vehicle.car"]
        assert sum(s.agents_valid.ravel()) == sum(
            int(t["state"]["valid"].sum()) for k, t in tracks.items() if k != sdc
        )
        features = raw["map_features"]
        assert len(s.map_features) == len(features)
        kinds = Counter(f.type for f in s.map_features)
        assert kinds[MapType.LANE] == sum(f["type"].startswith("LANE_") for f in features.values())
        assert kinds[MapType.ROAD_LINE] == sum(f["type"].startswith("ROAD_LINE_") for f in features.values())
        assert len(s.drivable_areas) == sum("polygon" in f for f in features.values())
        assert s.traffic_lights == ()  # this conversion has none


def test_real_ego_track_and_no_nan(real) -> None:
    for _, raw, s in real:
        state = raw["tracks"][raw["metadata"]["sdc_id"]]["state"]
        np.testing.assert_array_equal(s.ego[:, :2], state["position"][:, :2])
        np.testing.assert_allclose(s.ego_size, [4.08, 1.73])  # Renault Zoe, swapped back
        assert np.all(np.isfinite(s.agents)) and np.all(np.isfinite(s.ego))
        np.testing.assert_allclose(np.diff(s.timestamps), 0.1, atol=1e-9)


def test_real_static_ego_scenes(real) -> None:
    for _, _, s in real:
        travelled = np.linalg.norm(s.ego[-1, :2] - s.ego[0, :2])
        if s.scenario_id in ("scene-0553", "scene-1100"):  # the README's static-ego scenes (1100 creeps)
            assert travelled < 1.5, (s.scenario_id, travelled)
        else:
            assert travelled > 20.0, (s.scenario_id, travelled)


def test_real_ego_speed_from_positions_matches_logged_velocity(real) -> None:
    for _, _, s in real:
        from_positions = np.linalg.norm(np.gradient(s.ego[:, :2], s.timestamps, axis=0), axis=1)
        logged = np.linalg.norm(s.ego[:, 3:5], axis=1)
        err = np.abs(from_positions - logged)[1:-1]
        assert np.median(err) < 0.1, (s.scenario_id, np.median(err))


def test_real_moving_agents_head_where_they_go(real) -> None:
    for _, _, s in real:
        p, v = s.agents[..., :2], s.agents_valid
        step = p[:, 2:] - p[:, :-2]  # central differences of positions, independent of logged velocity
        ok = v[:, 2:] & v[:, :-2] & v[:, 1:-1]
        moving = ok & (np.linalg.norm(step, axis=-1) / 0.2 > 2.0)
        travel = np.arctan2(step[..., 1], step[..., 0])
        err = np.abs(np.angle(np.exp(1j * (travel - s.agents[:, 1:-1, 2]))))[moving]
        assert moving.sum() > 100 and np.median(err) < 0.05, (s.scenario_id, np.median(err))


def test_real_world_ego_world_round_trip(real) -> None:
    for _, _, s in real:
        t0 = s.num_steps // 2
        x, y, yaw = s.ego[t0, :3]
        ego_from = ego_from_world(x, y, yaw)
        world_from = world_from_pose(x, y, yaw)
        np.testing.assert_allclose(world_from @ ego_from, np.eye(3), atol=1e-12)
        poses = s.agents[s.agents_valid][:, :3]
        back = transform_poses(world_from, transform_poses(ego_from, poses))
        np.testing.assert_allclose(back[:, :2], poses[:, :2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (back[:, 2] - poses[:, 2]))), 0.0, atol=1e-9)
        points = np.concatenate([f.polyline for f in s.map_features])
        np.testing.assert_allclose(transform_points(world_from, transform_points(ego_from, points)), points,
                                   rtol=0, atol=1e-9)  # fmt: skip
        # The ego itself lands at the origin facing +x.
        np.testing.assert_allclose(transform_poses(ego_from, s.ego[t0, :3]), [0.0, 0.0, 0.0], atol=1e-9)


# ----------------------------------------------------------------------------- the real Waymo scenarios


def test_real_waymo_tracks_match_the_files(waymo) -> None:
    assert sorted(s.scenario_id for _, _, s in waymo) == WAYMO
    for _, raw, s in waymo:
        tracks, sdc = raw["tracks"], raw["metadata"]["sdc_id"]
        ego = tracks[sdc]["state"]
        assert s.num_steps == raw["length"] == 91 and s.num_agents == len(tracks) - 1
        np.testing.assert_array_equal(s.timestamps, raw["metadata"]["ts"])  # logged clock, about 10 Hz
        assert abs(s.dt - 0.1) < 1e-3
        assert s.ego_valid.all() and ego["valid"].all()
        np.testing.assert_array_equal(s.ego[:, :2], ego["position"][:, :2])
        np.testing.assert_array_equal(s.ego[:, 3:5], ego["velocity"])
        np.testing.assert_allclose(s.ego_size, [np.median(ego["length"]), np.median(ego["width"])])
        assert s.metadata["ego_size_swapped"] is False
        path = np.linalg.norm(np.diff(s.ego[:, :2], axis=0), axis=1).sum()
        assert 80.0 < path < 125.0, (s.scenario_id, path)  # the README's 84-122 m
        coarse = Counter(t["type"] for k, t in tracks.items() if k != sdc)
        got = Counter(AgentType(t).name for t in s.agents_type)
        assert (got["CAR"], got["PEDESTRIAN"], got["BICYCLE"]) == (
            coarse["VEHICLE"], coarse["PEDESTRIAN"], coarse["CYCLIST"])  # fmt: skip
        assert s.agents_valid.sum() == sum(
            int(t["state"]["valid"].sum()) for k, t in tracks.items() if k != sdc
        )
        assert np.all(np.isfinite(s.agents)) and np.all(np.isfinite(s.ego))


def test_real_waymo_map_and_lights_match_the_files(waymo) -> None:
    for _, raw, s in waymo:
        features = raw["map_features"]
        assert len(s.map_features) == len(features) and s.metadata["skipped_map_features"] == 0
        assert Counter(f.type for f in s.map_features) == Counter(
            map_type(f["type"]) for f in features.values()
        )
        kinds = Counter(MapType(f.type).name for f in s.map_features)
        assert (
            kinds["LANE"] >= 182 and kinds["ROAD_EDGE"] > 0 and kinds["DRIVEWAY"] > 0
        )  # README: 182-438 lanes
        assert s.drivable_areas == ()  # Waymo lanes carry no polygon
        lights = {light.lane_id: light for light in s.traffic_lights}
        assert len(lights) == len(raw["dynamic_map_states"])
        for key, raw_light in raw["dynamic_map_states"].items():
            states = raw_light["state"]["object_state"]
            light = lights[str(raw_light["lane"])]
            go = sum(x in ("LANE_STATE_GO", "LANE_STATE_ARROW_GO") for x in states)
            assert int((light.state == TrafficLightState.GREEN).sum()) == go, key
            np.testing.assert_allclose(light.position, raw_light["stop_point"][:2])
