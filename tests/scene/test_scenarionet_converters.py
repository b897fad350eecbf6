"""ScenarioNet pickles as each converter lays them out (nuPlan, Waymo, nuScenes, Argoverse 2, Lyft).

Each builder follows the converter's own code (metadriverse/scenarionet,
`scenarionet/converter/<dataset>/utils.py`, and MetaDrive's `ScenarioDescription`): which keys,
which containers, dtypes and shapes, how ids are spelled. Every test writes the pickle with
`pickle.dumps`, reads it with the public reader and checks the Scenario against numbers worked out
by hand from what was written.
"""

from __future__ import annotations

import collections
import pickle
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from boxplan.scene.readers import read_scenarionet_file, read_scenarios, scenarionet_files
from boxplan.scene.scenario import AgentType, MapType, Scenario, TrafficLightState
from tests.conftest import shared_data

DT = 0.1
GREEN, YELLOW, RED, UNKNOWN = (int(s) for s in (TrafficLightState.GREEN, TrafficLightState.YELLOW,
                                               TrafficLightState.RED, TrafficLightState.UNKNOWN))  # fmt: skip


def _write(path: Path, data: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data))
    return path


def _state(
    valid: np.ndarray,
    xy0: tuple[float, float],
    v: tuple[float, float],
    size: tuple[float, float, float],
    *,
    dtype: type = np.float64,
    size_column: bool = True,
    valid_as: type = float,
) -> dict:
    """One track's `state` dict: straight-line motion from xy0 at velocity v, zeros where not valid
    (as every converter leaves its zero-filled template there). size = (length, width, height)."""
    n = len(valid)
    on = np.asarray(valid, dtype=bool)
    t = np.arange(n) * DT
    position = np.zeros((n, 3))
    position[:, 0] = xy0[0] + v[0] * t
    position[:, 1] = xy0[1] + v[1] * t
    heading = np.full(n, np.arctan2(v[1], v[0]) if any(v) else 0.3)
    velocity = np.tile(np.asarray(v, dtype=np.float64), (n, 1))
    position[~on], heading[~on], velocity[~on] = 0.0, 0.0, 0.0
    sizes = [np.where(on, s, 0.0) for s in size]
    if size_column:
        sizes = [s[:, None] for s in sizes]
    return {
        "position": position.astype(dtype),
        "heading": heading.astype(dtype),
        "velocity": velocity.astype(dtype),
        "valid": on.astype(valid_as),
        "length": sizes[0].astype(dtype),
        "width": sizes[1].astype(dtype),
        "height": sizes[2].astype(dtype),
    }


def _steps(n: int, start: int = 0, stop: int | None = None) -> np.ndarray:
    valid = np.zeros(n, dtype=bool)
    valid[start:stop] = True
    return valid


def _number_summary(tracks: dict) -> dict:
    """MetaDrive's ScenarioDescription.get_number_summary: sets, and a defaultdict(int) it never converts."""
    moving = collections.defaultdict(int)
    for track in tracks.values():
        moving[track["type"]] += 1
    return {
        "num_objects": len(tracks),
        "object_types": {t["type"] for t in tracks.values()},
        "num_objects_each_type": dict(Counter(t["type"] for t in tracks.values())),
        "num_moving_objects": sum(moving.values()),
        "num_moving_objects_each_type": moving,
        "num_traffic_lights": 0,
        "num_traffic_light_types": set(),
        "num_traffic_light_each_step": {},
        "num_map_features": 0,
        "map_height_diff": 0.0,
    }


def _map_counts(s: Scenario) -> Counter:
    return Counter(MapType(f.type).name for f in s.map_features)


def _types(s: Scenario) -> dict[str, str]:
    return {i: AgentType(t).name for i, t in zip(s.agent_ids, s.agents_type)}


# ----------------------------------------------------------------------------- nuPlan


def nuplan_scenario() -> dict:
    """`convert_nuplan_scenario`: 2 s at 10 Hz centred on the ego's first position; the ego is 'ego',
    agents are nuPlan track tokens; float64 states, (T, 3) positions with z = 0, (T, 1) sizes, float
    valid; lanes with polygons; lane boundaries and road-block outlines as white road lines; traffic
    lights keyed by lane connector id with a two-element `stop_point` list."""
    n = 21
    tracks = {
        "ego": {"type": "VEHICLE", "state": _state(_steps(n), (0.0, 0.0), (8.0, 0.0), (5.176, 2.297, 1.777))},
        "4f2a9c1d0b7e5a3c": {"type": "VEHICLE",
                             "state": _state(_steps(n, 0, 15), (20.0, 3.5), (6.0, 0.0), (4.6, 1.9, 1.5))},
        "9b8e7d6c5b4a3f2e": {"type": "PEDESTRIAN",
                             "state": _state(_steps(n), (10.0, -6.0), (0.0, 1.2), (0.6, 0.6, 1.7))},
        "1a2b3c4d5e6f7a8b": {"type": "CYCLIST",
                             "state": _state(_steps(n, 5), (5.0, 6.0), (3.0, 0.0), (1.8, 0.6, 1.6))},
        "0f0e0d0c0b0a0908": {"type": "TRAFFIC_CONE",
                             "state": _state(_steps(n), (15.0, -3.0), (0.0, 0.0), (0.5, 0.5, 0.8))},
        "7766554433221100": {"type": "TRAFFIC_BARRIER",
                             "state": _state(_steps(n), (16.0, -3.0), (0.0, 0.0), (2.0, 0.5, 1.0))},
    }  # fmt: skip
    for token, track in tracks.items():
        track["metadata"] = {"track_length": n, "nuplan_type": 0, "type": track["type"], "object_id": token,
                             "nuplan_id": token}  # fmt: skip
    lane = np.stack([np.linspace(-10.0, 30.0, 9), np.zeros(9)], axis=1)
    map_features = {
        "1001": {"type": "LANE_SURFACE_STREET", "polyline": lane,
                 "polygon": np.array([[-10.0, -1.8], [30.0, -1.8], [30.0, 1.8], [-10.0, 1.8], [-10.0, -1.8]])},
        "1002": {"type": "LANE_SURFACE_STREET", "polyline": lane + [0.0, 3.6],
                 "polygon": np.array([[-10.0, 1.8], [30.0, 1.8], [30.0, 5.4], [-10.0, 5.4], [-10.0, 1.8]])},
        "2001": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": lane + [0.0, 1.8]},
        "2002": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": lane + [0.0, 5.4]},
        "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": lane + [0.0, -1.8]},
        "boundary_1": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": lane + [0.0, 7.2]},
    }  # fmt: skip
    statuses = ["TRAFFIC_LIGHT_GREEN"] * 7 + ["TRAFFIC_LIGHT_YELLOW"] * 4 + ["TRAFFIC_LIGHT_RED"] * 10
    lights = {
        "5001": {"type": "TRAFFIC_LIGHT", "state": {"object_state": statuses}, "stop_point": [12.0, 1.5],
                 "lane": "5001", "metadata": {"track_length": n, "type": "TRAFFIC_LIGHT", "object_id": "5001",
                                              "lane_id": "5001", "dataset": "nuplan"}},
        "5002": {"type": "TRAFFIC_LIGHT", "state": {"object_state": ["TRAFFIC_LIGHT_UNKNOWN"] * n},
                 "stop_point": None, "lane": "5002", "metadata": {"track_length": n, "type": None,
                                                                   "object_id": "5002", "dataset": "nuplan"}},
    }  # fmt: skip
    metadata = {
        "dataset": "nuplan", "map": "us-nv-las-vegas-strip", "metadrive_processed": False,
        "map_version": "nuplan-maps-v1.0", "log_name": "2021.07.16.20.45.29_veh-35_01095_01486",
        "scenario_extraction_info": {"scenario_name": "starting_left_turn", "scenario_duration": 2.0,
                                     "extraction_offset": 0.0, "subsample_ratio": 1.0},
        "ego_vehicle_parameters": {"width": 2.297, "front_length": 4.049, "rear_length": 1.127,
                                   "cog_position_from_rear_axle": 1.67, "wheel_base": 3.089,
                                   "vehicle_name": "pacifica", "vehicle_type": "gen1", "height": 1.777},
        "coordinate": "right-handed", "scenario_token": "a1b2c3d4e5f60718", "scenario_id": "a1b2c3d4e5f60718",
        "scenario_type": "starting_left_turn", "sample_rate": 0.1,
        "ts": np.asarray([i * 0.1 for i in range(n)]), "sdc_id": "ego",
    }  # fmt: skip
    metadata["number_summary"] = _number_summary(tracks)
    return {"id": "a1b2c3d4e5f60718", "version": "nuplannuplan-maps-v1.0", "length": n, "metadata": metadata,
            "tracks": tracks, "dynamic_map_states": lights, "map_features": map_features}  # fmt: skip


def test_nuplan_layout(tmp_path: Path) -> None:
    data = nuplan_scenario()
    (s,) = read_scenarios(_write(tmp_path / "sd_nuplan_v1.1_a1b2c3d4e5f60718.pkl", data))
    assert s.scenario_id == "a1b2c3d4e5f60718" and s.num_steps == 21
    np.testing.assert_allclose(np.diff(s.timestamps), DT)
    np.testing.assert_array_equal(s.ego[:, :2], data["tracks"]["ego"]["state"]["position"][:, :2])
    np.testing.assert_allclose(s.ego_size, [5.176, 2.297])  # Pacifica, logged length >= width: kept
    assert s.metadata["ego_size_swapped"] is False
    assert _types(s) == {"4f2a9c1d0b7e5a3c": "CAR", "9b8e7d6c5b4a3f2e": "PEDESTRIAN",
                         "1a2b3c4d5e6f7a8b": "BICYCLE", "0f0e0d0c0b0a0908": "TRAFFIC_CONE",
                         "7766554433221100": "BARRIER"}  # fmt: skip
    assert s.agents_valid.sum(axis=1).tolist() == [15, 21, 16, 21, 21]
    np.testing.assert_allclose(s.agents_size[0], [4.6, 1.9])
    np.testing.assert_allclose(s.agents[0, 14, :2], [20.0 + 6.0 * 1.4, 3.5])  # last valid step
    # Two lanes, two lane boundaries and two road-block outlines; the lane polygons are the drivable area.
    assert _map_counts(s) == {"LANE": 2, "ROAD_LINE": 4}
    assert len(s.drivable_areas) == 2
    np.testing.assert_allclose(s.drivable_areas[1], data["map_features"]["1002"]["polygon"])
    assert all(f.speed_limit is None for f in s.map_features)  # nuPlan writes no speed limits
    lights = {light.lane_id: light for light in s.traffic_lights}
    assert lights["5001"].state.tolist() == [GREEN] * 7 + [YELLOW] * 4 + [RED] * 10
    np.testing.assert_allclose(lights["5001"].position, [12.0, 1.5])
    assert lights["5002"].state.tolist() == [UNKNOWN] * 21 and lights["5002"].position is None


# ----------------------------------------------------------------------------- Waymo


def waymo_scenario() -> dict:
    """`convert_waymo_scenario`: 9.1 s whose timestamps jitter around 10 Hz (float32, no
    `sample_rate`); tracks keyed by str(object id); float32 states, (T, 3) positions with z, (T,)
    sizes, bool valid; lanes without polygons, with int entry/exit lane ids, speed limits in mph and
    km/h and boundary lists; road lines and edges; a stop sign as a point; crosswalk, speed bump and
    driveway polygons with z; traffic lights keyed by str(lane) with an int lane and a [3] stop point."""
    n = 91
    jitter = np.where(np.arange(n) % 2 == 1, 2e-5, -1e-5)
    jitter[0] = 0.0
    ts = (np.arange(n) * DT + jitter).astype(np.float32)
    waymo = {"dtype": np.float32, "size_column": False, "valid_as": bool}
    tracks = {
        "1629": {"type": "VEHICLE", "state": _state(_steps(n), (100.0, -50.0), (0.0, 12.0), (4.9, 2.1, 1.6), **waymo)},
        "325": {"type": "VEHICLE", "state": _state(_steps(n, 0, 3), (103.0, -40.0), (0.0, 10.0), (4.5, 2.0, 1.5),
                                                   **waymo)},
        "1500": {"type": "PEDESTRIAN", "state": _state(_steps(n, 11), (95.0, -30.0), (1.0, 0.0), (0.9, 0.8, 1.8),
                                                       **waymo)},
        "2597": {"type": "CYCLIST", "state": _state(_steps(n), (108.0, -60.0), (0.0, 5.0), (1.9, 0.8, 1.7),
                                                    **waymo)},
        "77": {"type": "OTHER", "state": _state(_steps(n), (90.0, -45.0), (0.0, 0.0), (0.7, 0.5, 1.0), **waymo)},
    }  # fmt: skip
    for object_id, track in tracks.items():
        track["metadata"] = {
            "track_length": n,
            "type": track["type"],
            "object_id": object_id,
            "dataset": "waymo",
        }
    z = np.full((5, 1), 12.5, dtype=np.float32)
    lane = np.hstack(
        [np.stack([np.full(5, 100.0), np.linspace(-60.0, 60.0, 5)], axis=1).astype(np.float32), z]
    )
    boundary = {"lane_start_index": "0", "lane_end_index": "4", "boundary_type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                "boundary_feature_id": "201"}  # fmt: skip

    def square(x: float, y: float, side: float) -> np.ndarray:
        corners = [[x, y], [x + side, y], [x + side, y + side], [x, y + side]]
        return np.hstack([np.array(corners, dtype=np.float32), np.full((4, 1), 12.5, dtype=np.float32)])

    map_features = {
        "101": {"speed_limit_mph": 25.0, "speed_limit_kmh": 25.0 * 1.609344, "type": "LANE_SURFACE_STREET",
                "polyline": lane, "interpolating": False, "entry_lanes": [100], "exit_lanes": [102, 103],
                "left_boundaries": [boundary], "right_boundaries": [], "left_neighbor": [], "right_neighbor": [],
                "width": np.full((5, 2), 1.8, dtype=np.float32)},
        "102": {"speed_limit_mph": 0.0, "speed_limit_kmh": 0.0, "type": "LANE_BIKE_LANE", "polyline": lane + [3, 0, 0],
                "interpolating": False, "entry_lanes": [101], "exit_lanes": [], "left_boundaries": [],
                "right_boundaries": [], "left_neighbor": [], "right_neighbor": []},
        "103": {"speed_limit_mph": 65.0, "speed_limit_kmh": 65.0 * 1.609344, "type": "LANE_FREEWAY",
                "polyline": lane + [6, 0, 0], "interpolating": True, "entry_lanes": [101], "exit_lanes": [],
                "left_boundaries": [], "right_boundaries": [], "left_neighbor": [], "right_neighbor": []},
        "201": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": lane + [1.8, 0, 0]},
        "202": {"type": "ROAD_LINE_SOLID_DOUBLE_YELLOW", "polyline": lane - [1.8, 0, 0]},
        "301": {"type": "ROAD_EDGE_BOUNDARY", "polyline": lane + [8, 0, 0]},
        "302": {"type": "ROAD_EDGE_MEDIAN", "polyline": lane - [4, 0, 0]},
        "401": {"type": "STOP_SIGN", "lane": [101], "position": np.array([101.0, 40.0, 12.5], dtype=np.float32)},
        "501": {"type": "CROSSWALK", "polygon": square(96.0, 30.0, 4.0)},
        "601": {"type": "SPEED_BUMP", "polygon": square(98.0, 0.0, 1.0)},
        "701": {"type": "DRIVEWAY", "polygon": square(110.0, 10.0, 6.0)},
    }  # fmt: skip
    states: list[str | None] = ["LANE_STATE_GO"] * 30 + ["LANE_STATE_CAUTION"] * 10 + ["LANE_STATE_STOP"] * 40
    states += [None] * (n - len(states))  # not reported after step 80: the template's None
    lights = {
        "101": {"type": "TRAFFIC_LIGHT", "state": {"object_state": states}, "lane": 101,
                "stop_point": np.array([100.0, 38.0, 12.5], dtype=np.float32),
                "metadata": {"track_length": n, "type": "TRAFFIC_LIGHT", "object_id": "101", "dataset": "waymo"}},
    }  # fmt: skip
    metadata = {
        "id": "7e8422433c66cc13", "coordinate": "waymo", "ts": ts, "metadrive_processed": False, "sdc_id": "1629",
        "dataset": "waymo", "scenario_id": "7e8422433c66cc13", "source_file": "training.tfrecord-00000-of-01000",
        "track_length": n, "current_time_index": 10, "sdc_track_index": 0, "objects_of_interest": ["325"],
        "tracks_to_predict": {"325": {"track_index": 1, "track_id": "325", "difficulty": 0,
                                      "object_type": "VEHICLE"}},
    }  # fmt: skip
    metadata["number_summary"] = _number_summary(tracks)
    return {"id": "7e8422433c66cc13", "version": "v1.2", "length": n, "tracks": tracks,
            "dynamic_map_states": lights, "map_features": map_features, "metadata": metadata}  # fmt: skip


def test_waymo_layout(tmp_path: Path) -> None:
    data = waymo_scenario()
    s = read_scenarionet_file(_write(tmp_path / "sd_waymo_v1.2_7e8422433c66cc13.pkl", data))
    assert s.num_steps == 91
    np.testing.assert_allclose(s.timestamps, data["metadata"]["ts"])  # the logged clock, jitter and all
    assert s.dt == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_array_equal(s.ego[:, :2], data["tracks"]["1629"]["state"]["position"][:, :2])
    np.testing.assert_allclose(s.ego_size, [4.9, 2.1], rtol=1e-6)
    assert _types(s) == {"325": "CAR", "1500": "PEDESTRIAN", "2597": "BICYCLE", "77": "UNKNOWN"}
    assert s.agents_valid.sum(axis=1).tolist() == [3, 80, 91, 91]
    np.testing.assert_allclose(s.agents_size, [[4.5, 2.0], [0.9, 0.8], [1.9, 0.8], [0.7, 0.5]], rtol=1e-6)
    assert _map_counts(s) == {"LANE": 3, "ROAD_LINE": 2, "ROAD_EDGE": 2, "STOP_LINE": 1, "CROSSWALK": 1,
                              "SPEED_BUMP": 1, "DRIVEWAY": 1}  # fmt: skip
    by_id = {f.id: f for f in s.map_features}
    assert by_id["101"].entry_lanes == ("100",) and by_id["101"].exit_lanes == ("102", "103")
    assert by_id["101"].speed_limit == pytest.approx(25 * 0.44704)
    assert by_id["103"].speed_limit == pytest.approx(65 * 0.44704)
    np.testing.assert_allclose(by_id["401"].polyline, [[101.0, 40.0]])
    np.testing.assert_allclose(by_id["501"].polygon, [[96, 30], [100, 30], [100, 34], [96, 34]])
    assert s.drivable_areas == ()  # Waymo lanes carry no polygon
    (light,) = s.traffic_lights
    assert light.lane_id == "101"
    np.testing.assert_allclose(light.position, [100.0, 38.0])
    assert light.state.tolist() == [GREEN] * 30 + [YELLOW] * 10 + [RED] * 40 + [UNKNOWN] * 11


def _everywhere(data: object, container: Callable[[dict], dict]) -> object:
    """data with every dict replaced by container(dict), all the way down (lists and tuples too)."""
    if isinstance(data, dict):
        return container({k: _everywhere(v, container) for k, v in data.items()})
    if isinstance(data, (list, tuple)):
        return type(data)(_everywhere(v, container) for v in data)
    return data


CONTAINERS: dict[str, Callable[[dict], dict]] = {
    "defaultdict(dict)": lambda d: collections.defaultdict(dict, d),
    "defaultdict(list)": lambda d: collections.defaultdict(list, d),
    "defaultdict(None)": lambda d: collections.defaultdict(None, d),
    "OrderedDict": collections.OrderedDict,
}


def _assert_same_scenario(a: Scenario, b: Scenario) -> None:
    assert (a.scenario_id, a.agent_ids, a.metadata) == (b.scenario_id, b.agent_ids, b.metadata)
    for name in ("timestamps", "ego", "ego_valid", "ego_size", "agents", "agents_valid", "agents_size",
                 "agents_type"):  # fmt: skip
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert len(a.map_features) == len(b.map_features)
    for f, g in zip(a.map_features, b.map_features):
        assert (f.id, f.type, f.speed_limit, f.entry_lanes, f.exit_lanes) == (
            g.id, g.type, g.speed_limit, g.entry_lanes, g.exit_lanes)  # fmt: skip
        np.testing.assert_array_equal(f.polyline, g.polyline)
        assert (f.polygon is None) == (g.polygon is None)
        if f.polygon is not None:
            np.testing.assert_array_equal(f.polygon, g.polygon)
    assert len(a.drivable_areas) == len(b.drivable_areas)
    assert [(t.lane_id, t.state.tolist()) for t in a.traffic_lights] == [
        (t.lane_id, t.state.tolist()) for t in b.traffic_lights]  # fmt: skip


@pytest.mark.parametrize("container", list(CONTAINERS))
def test_waymo_layout_with_every_dict_a_defaultdict_or_ordered_dict(tmp_path: Path, container: str) -> None:
    data = waymo_scenario()
    plain = read_scenarionet_file(_write(tmp_path / "plain" / "waymo.pkl", data))
    wrapped = _everywhere(data, CONTAINERS[container])
    assert isinstance(wrapped["tracks"]["1629"]["state"], type(CONTAINERS[container]({})))
    _assert_same_scenario(plain, read_scenarionet_file(_write(tmp_path / "wrapped" / "waymo.pkl", wrapped)))


@pytest.mark.parametrize("container", ["defaultdict(dict)", "OrderedDict"])
def test_real_waymo_files_with_every_dict_a_defaultdict_read_the_same(tmp_path: Path, container: str) -> None:
    for path in scenarionet_files(shared_data("scenarionet", "waymo")):
        with open(path, "rb") as f:
            raw = pickle.load(f)  # the shared data is trusted; this rewrites it
        rewritten = _write(tmp_path / path.name, _everywhere(raw, CONTAINERS[container]))
        _assert_same_scenario(read_scenarionet_file(path), read_scenarionet_file(rewritten))


# ----------------------------------------------------------------------------- nuScenes


def _token(i: int) -> str:
    """A nuScenes-style 32-hex-digit token."""
    return f"{i:032x}"


def nuscenes_scenario() -> dict:
    """`convert_nuscenes_scenario` (the current converter, newer than the shared files): 9 key frames
    at 2 Hz interpolated to 41 steps at 10 Hz; the ego 'ego' with the Renault Zoe's box logged as
    length 1.73 x width 4.08 (swapped); agents keyed by instance token with the nuScenes category in
    metadata['type']; (T, 3) positions, (T, 1) sizes, float valid; lanes with polygons and (N, 3)
    centre lines whose third column is the heading; lane connectors without polygon at 100 km/h;
    dividers and the drivable-area outline as road lines; crosswalks and walkways (ROAD_EDGE_SIDEWALK)
    as polygons; no traffic lights."""
    frames = 9
    n = (frames - 1) * 5 + 1
    agents = [  # (category, coarse type, first valid step, xy0, v, (length, width, height))
        ("vehicle.car", "VEHICLE", 10, (15.0, 3.0), (7.0, 0.0), (4.5, 1.9, 1.6)),
        ("vehicle.bus.rigid", "VEHICLE", 0, (40.0, -3.0), (-5.0, 0.0), (11.2, 2.9, 3.4)),
        ("human.pedestrian.adult", "PEDESTRIAN", 0, (8.0, 6.0), (0.0, -1.0), (0.7, 0.7, 1.8)),
        ("vehicle.bicycle", "CYCLIST", 0, (2.0, -5.0), (4.0, 0.0), (1.7, 0.6, 1.3)),
        ("movable_object.trafficcone", "TRAFFIC_CONE", 0, (20.0, -6.0), (0.0, 0.0), (0.4, 0.4, 0.9)),
        ("movable_object.barrier", "TRAFFIC_BARRIER", 0, (22.0, -6.0), (0.0, 0.0), (0.6, 2.0, 1.0)),
    ]
    tracks = {"ego": {"type": "VEHICLE", "state": _state(_steps(n), (0.0, 0.0), (9.0, 0.5), (1.73, 4.08, 1.56)),
                      "metadata": {"track_length": n, "type": "vehicle.car", "object_id": "ego",
                                   "original_id": "ego"}}}  # fmt: skip
    for i, (category, coarse, first, xy0, v, size) in enumerate(agents):
        token = _token(i + 1)
        tracks[token] = {"type": coarse, "state": _state(_steps(n, first), xy0, v, size),
                         "metadata": {"track_length": n, "type": category, "object_id": token,
                                      "original_id": token}}  # fmt: skip
    x = np.linspace(-20.0, 60.0, 81)
    centre = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)  # x, y, heading
    ring = np.array([[-20.0, -1.8], [60.0, -1.8], [60.0, 1.8], [-20.0, 1.8], [-20.0, -1.8]])  # closed
    map_features = {
        "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.stack([x, np.full_like(x, -5.4)], 1)},
        _token(101): {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.stack([x, np.full_like(x, 1.8)], 1)},
        _token(102): {"type": "ROAD_LINE_SOLID_SINGLE_YELLOW", "polyline": np.stack([x, np.full_like(x, 5.4)], 1)},
        _token(103): {"type": "CROSSWALK", "polygon": np.array([[30.0, -5.4], [33.0, -5.4], [33.0, 5.4],
                                                                [30.0, 5.4], [30.0, -5.4]])},
        _token(104): {"type": "ROAD_EDGE_SIDEWALK", "polygon": np.array([[-20.0, -5.4], [60.0, -5.4],
                                                                         [60.0, -8.0], [-20.0, -8.0]])},
        _token(105): {"type": "LANE_SURFACE_STREET", "polyline": centre, "polygon": ring,
                      "entry_lanes": [_token(106)], "exit_lanes": [], "left_neighbor": [], "right_neighbor": []},
        _token(106): {"type": "LANE_SURFACE_UNSTRUCTURE", "polyline": centre - [30.0, 0.0, 0.0],
                      "speed_limit_kmh": 100, "entry_lanes": [], "exit_lanes": [_token(105)]},
    }  # fmt: skip
    metadata = {
        "dataset": "nuscenes", "metadrive_processed": False, "map": "boston-seaport", "date": "2018-07-24",
        "coordinate": "right-handed", "id": "scene-0916", "scenario_id": "scene-0916", "sample_rate": 0.1,
        "ts": np.arange(0.0, (frames - 1) * 0.5 + 0.1, 0.1), "sdc_id": "ego",
    }  # fmt: skip
    metadata["number_summary"] = _number_summary(tracks)
    return {"id": "scene-0916", "version": "nuscenesv1.0-trainval", "length": n, "metadata": metadata,
            "tracks": tracks, "dynamic_map_states": {}, "map_features": map_features}  # fmt: skip


def test_nuscenes_layout(tmp_path: Path) -> None:
    data = nuscenes_scenario()
    s = read_scenarionet_file(_write(tmp_path / "sd_nuscenes_v1.0-trainval_scene-0916.pkl", data))
    assert s.scenario_id == "scene-0916" and s.num_steps == 41
    np.testing.assert_allclose(s.timestamps, np.arange(41) * 0.1, atol=1e-12)
    np.testing.assert_array_equal(s.ego[:, :2], data["tracks"]["ego"]["state"]["position"][:, :2])
    np.testing.assert_allclose(s.ego_size, [4.08, 1.73])  # swapped back
    assert s.metadata["ego_size_swapped"] is True
    assert list(_types(s).values()) == ["CAR", "BUS", "PEDESTRIAN", "BICYCLE", "TRAFFIC_CONE", "BARRIER"]
    assert s.agents_valid.sum(axis=1).tolist() == [31, 41, 41, 41, 41, 41]
    np.testing.assert_allclose(s.agents_size[:2], [[4.5, 1.9], [11.2, 2.9]])
    assert _map_counts(s) == {"LANE": 2, "ROAD_LINE": 3, "CROSSWALK": 1, "ROAD_EDGE": 1}
    by_id = {f.id: f for f in s.map_features}
    lane, connector = by_id[_token(105)], by_id[_token(106)]
    np.testing.assert_allclose(lane.polyline[:, 1], 0.0)  # the heading column is dropped
    assert lane.speed_limit is None and connector.speed_limit == pytest.approx(100 / 3.6)
    assert connector.polygon is None and connector.exit_lanes == (_token(105),)
    walk = by_id[_token(103)]
    assert walk.polyline.shape == (5, 2)  # the ring is already closed: kept as it is
    sidewalk = by_id[_token(104)]
    assert sidewalk.type == MapType.ROAD_EDGE and sidewalk.polyline.shape == (5, 2)  # outline of the walkway
    (area,) = s.drivable_areas  # the lane's polygon only: connectors have none, walkways are not road
    np.testing.assert_allclose(area, lane.polygon)
    assert s.traffic_lights == ()


# ----------------------------------------------------------------------------- Argoverse 2

AV2_SEGMENTS = (1000, 1001, 1002)


def av2_scenario() -> dict:
    """`convert_av2_scenario`: 11 s at 10 Hz (`ts` = range / 10); the ego 'AV'; float32 states with
    the converter's estimated sizes at observed steps (vehicle 4 x 2, pedestrian 0.5 x 0.5, cyclist
    2 x 0.7, anything else 1 x 1) and zeros elsewhere, bool valid; each lane segment's centre line
    at 85 mph with str entry/exit ids, and its left and right markings stored as road lines under
    ids seg + max_id + 1 and + 2 (so neighbouring segments overwrite each other's shared ids);
    crosswalk polygons with z; no traffic lights."""
    n = 110
    av2 = {"dtype": np.float32, "size_column": False, "valid_as": bool}
    tracks = {
        "AV": {"type": "VEHICLE", "state": _state(_steps(n), (2500.0, 800.0), (5.0, 5.0), (4.0, 2.0, 1.0), **av2)},
        "98765": {"type": "VEHICLE", "state": _state(_steps(n), (2510.0, 805.0), (6.0, 6.0), (4.0, 2.0, 1.0), **av2)},
        "67890": {"type": "PEDESTRIAN", "state": _state(_steps(n, 20, 80), (2490.0, 810.0), (1.2, 0.0),
                                                        (0.5, 0.5, 1.0), **av2)},
        "13579": {"type": "CYCLIST", "state": _state(_steps(n, 0, 50), (2495.0, 790.0), (0.0, 4.0),
                                                     (2.0, 0.7, 1.0), **av2)},
        "24680": {"type": "OTHER", "state": _state(_steps(n), (2520.0, 790.0), (0.0, 0.0), (1.0, 1.0, 1.0), **av2)},
    }  # fmt: skip
    for track_id, track in tracks.items():
        track["metadata"] = {
            "track_length": n,
            "type": track["type"],
            "object_id": track_id,
            "dataset": "av2",
        }
    max_id = max(AV2_SEGMENTS)
    map_features: dict = {}
    for k, seg in enumerate(AV2_SEGMENTS):
        xy = np.stack([np.linspace(2480.0, 2560.0, 6), np.full(6, 800.0 + 3.5 * k)], axis=1)
        centre = np.hstack([xy, np.full((6, 1), 20.0)]).astype(np.float32)
        map_features[str(seg + max_id + 1)] = {
            "type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
            "polyline": centre + np.float32([0, 1.75, 0]),
        }
        map_features[str(seg + max_id + 2)] = {
            "type": "UNKNOWN_LINE",
            "polyline": centre - np.float32([0, 1.75, 0]),
        }
        map_features[str(seg)] = {
            "speed_limit_mph": 85.0, "speed_limit_kmh": 85.0 * 1.609344,
            "type": "LANE_BIKE_LANE" if seg == 1002 else "LANE_SURFACE_STREET", "polyline": centre,
            "interpolating": True, "entry_lanes": [str(seg - 10)], "exit_lanes": [str(seg + 10)],
            "left_boundaries": [], "right_boundaries": [], "left_neighbor": [], "right_neighbor": [],
            "width": np.zeros((6, 2), dtype=np.float32),
        }  # fmt: skip
    map_features["5000"] = {"type": "CROSSWALK", "polygon": np.array(
        [[2530, 795, 20], [2534, 795, 20], [2534, 812, 20], [2530, 812, 20]], dtype=np.float32)}  # fmt: skip
    metadata = {
        "id": "0a1e6f0a-1817-4a98-b02e-db8c9327d151", "coordinate": "waymo", "ts": np.array(list(range(n))) / 10,
        "metadrive_processed": False, "sdc_id": "AV", "dataset": "av2",
        "scenario_id": "0a1e6f0a-1817-4a98-b02e-db8c9327d151", "source_file": "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
        "track_length": n, "current_time_index": 49, "sdc_track_index": "98765", "objects_of_interest": [],
        "tracks_to_predict": {"98765": {"track_index": 1, "track_id": "98765", "difficulty": 0,
                                        "object_type": "VEHICLE"}},
    }  # fmt: skip
    metadata["number_summary"] = _number_summary(tracks)
    return {"id": metadata["id"], "version": "av2", "length": n, "tracks": tracks, "dynamic_map_states": {},
            "map_features": map_features, "metadata": metadata}  # fmt: skip


def test_argoverse2_layout(tmp_path: Path) -> None:
    data = av2_scenario()
    s = read_scenarionet_file(_write(tmp_path / "sd_av2_v2_0a1e6f0a.pkl", data))
    assert s.scenario_id == "0a1e6f0a-1817-4a98-b02e-db8c9327d151" and s.num_steps == 110
    np.testing.assert_allclose(np.diff(s.timestamps), DT)
    np.testing.assert_array_equal(s.ego[:, :2], data["tracks"]["AV"]["state"]["position"][:, :2])
    np.testing.assert_allclose(s.ego_size, [4.0, 2.0])
    assert _types(s) == {"98765": "CAR", "67890": "PEDESTRIAN", "13579": "BICYCLE", "24680": "UNKNOWN"}
    assert s.agents_valid.sum(axis=1).tolist() == [110, 60, 50, 110]
    # Sizes are medians over observed steps only (the template's zeros elsewhere do not count).
    np.testing.assert_allclose(s.agents_size, [[4.0, 2.0], [0.5, 0.5], [2.0, 0.7], [1.0, 1.0]], rtol=1e-6)
    # Three segments; markings 2003..2006 (2004 and 2005 are shared and overwritten); one crosswalk.
    assert _map_counts(s) == {"LANE": 3, "ROAD_LINE": 4, "CROSSWALK": 1}
    assert sorted(f.id for f in s.map_features if f.type == MapType.ROAD_LINE) == [
        "2003",
        "2004",
        "2005",
        "2006",
    ]
    lanes = {f.id: f for f in s.map_features if f.type == MapType.LANE}
    assert all(f.speed_limit == pytest.approx(85 * 0.44704) for f in lanes.values())
    assert lanes["1001"].entry_lanes == ("991",) and lanes["1001"].exit_lanes == ("1011",)
    assert s.drivable_areas == () and s.traffic_lights == ()


# ----------------------------------------------------------------------------- Lyft


def lyft_scenario() -> dict:
    """Lyft Level 5 through the nuScenes converter (ScenarioNet reads the old Lyft data with the
    nuScenes devkit): the nuScenes layout, with Lyft's flat category names in metadata['type'] and
    no vector map (Lyft's map is a raster)."""
    data = nuscenes_scenario()
    n = data["length"]
    categories = [  # (Lyft category, coarse type, (length, width, height))
        ("car", "VEHICLE", (4.7, 1.9, 1.7)),
        ("bus", "VEHICLE", (12.0, 2.9, 3.3)),
        ("truck", "VEHICLE", (8.0, 2.6, 3.2)),
        ("other_vehicle", "VEHICLE", (6.5, 2.4, 2.8)),
        ("emergency_vehicle", "VEHICLE", (5.8, 2.1, 2.3)),
        ("pedestrian", "PEDESTRIAN", (0.8, 0.8, 1.8)),
        ("bicycle", "CYCLIST", (1.8, 0.6, 1.4)),
        ("motorcycle", "CYCLIST", (2.2, 0.8, 1.5)),
    ]
    tracks = {"ego": data["tracks"]["ego"]}
    for i, (category, coarse, size) in enumerate(categories):
        token = _token(200 + i)
        tracks[token] = {"type": coarse, "state": _state(_steps(n), (10.0 * i, 4.0), (3.0, 0.0), size),
                         "metadata": {"track_length": n, "type": category, "object_id": token,
                                      "original_id": token}}  # fmt: skip
    data.update(id="host-a004-lidar0-1232825386198046196", tracks=tracks, map_features={})
    data["metadata"].update(dataset="lyft", map="", scenario_id=data["id"], id=data["id"])
    data["metadata"]["number_summary"] = _number_summary(tracks)
    return data


def test_lyft_layout(tmp_path: Path) -> None:
    s = read_scenarionet_file(_write(tmp_path / "sd_lyft_v1.01_host-a004.pkl", lyft_scenario()))
    assert list(_types(s).values()) == [
        "CAR",
        "BUS",
        "TRUCK",
        "CAR",
        "CAR",
        "PEDESTRIAN",
        "BICYCLE",
        "MOTORCYCLE",
    ]
    np.testing.assert_allclose(s.agents_size[1], [12.0, 2.9])
    np.testing.assert_allclose(s.ego_size, [4.08, 1.73])  # the converter's Renault Zoe box, swapped back
    assert s.map_features == () and s.drivable_areas == () and s.traffic_lights == ()
    assert s.metadata["dataset"] == "lyft" and s.num_steps == 41


# ----------------------------------------------------------------------------- spellings across versions


def test_ids_written_as_ints(tmp_path: Path) -> None:
    """Older conversions keyed tracks, map features and lights by int; boxplan ids are strings."""
    data = waymo_scenario()
    data["tracks"] = {int(k): v for k, v in data["tracks"].items()}
    data["map_features"] = {int(k): v for k, v in data["map_features"].items()}
    data["dynamic_map_states"] = {int(k): v for k, v in data["dynamic_map_states"].items()}
    data["metadata"]["sdc_id"] = 1629
    s = read_scenarionet_file(_write(tmp_path / "int_ids.pkl", data))
    assert s.agent_ids == ("325", "1500", "2597", "77") and s.metadata["sdc_id"] == "1629"
    assert {f.id for f in s.map_features} >= {"101", "401", "701"}
    assert s.traffic_lights[0].lane_id == "101"


def test_positions_without_z(tmp_path: Path) -> None:
    data = nuplan_scenario()
    for track in data["tracks"].values():
        track["state"]["position"] = track["state"]["position"][:, :2].copy()
    s = read_scenarionet_file(_write(tmp_path / "xy.pkl", data))
    np.testing.assert_array_equal(s.ego[:, :2], data["tracks"]["ego"]["state"]["position"])


def test_database_whose_summary_holds_defaultdicts(tmp_path: Path) -> None:
    """write_to_directory's dataset_summary.pkl: each file's metadata with arrays as lists and sets as
    tuples, but the number summary's defaultdict(int) left as it is."""
    summary = {}
    for name, build in (("sd_waymo_v1.2_b.pkl", waymo_scenario), ("sd_nuplan_v1.1_a.pkl", nuplan_scenario)):
        data = build()
        _write(tmp_path / "db" / name, data)
        entry = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in data["metadata"].items()}
        entry["number_summary"] = dict(entry["number_summary"], object_types=tuple(
            sorted(entry["number_summary"]["object_types"])))  # fmt: skip
        summary[name] = entry
    assert isinstance(summary["sd_waymo_v1.2_b.pkl"]["number_summary"]["num_moving_objects_each_type"],
                      collections.defaultdict)  # fmt: skip
    _write(tmp_path / "db" / "dataset_summary.pkl", summary)
    scenarios = read_scenarios(tmp_path / "db")
    assert [s.scenario_id for s in scenarios] == ["7e8422433c66cc13", "a1b2c3d4e5f60718"]  # summary order
