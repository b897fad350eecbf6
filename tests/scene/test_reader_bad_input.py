"""Readers refuse bad logs by file, field and what was expected: text or complex values in numeric
fields, and links that lead out of a database; the files themselves are left as they were."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from boxplan.scene.readers import list_scenarios, read_av2, read_scenarionet, read_scenarionet_file
from boxplan.scene.scenario import ScenarioError

T = 5


def _track(x0: float, vx: float) -> dict:
    t = np.arange(T) * 0.1
    return {
        "type": "VEHICLE",
        "state": {
            "position": np.stack([x0 + vx * t, np.zeros(T)], axis=1),
            "heading": np.zeros(T),
            "velocity": np.tile([vx, 0.0], (T, 1)),
            "length": np.full(T, 4.5),
            "width": np.full(T, 1.9),
            "valid": np.ones(T, dtype=bool),
        },
        "metadata": {},
    }


def _scenario(scenario_id: str = "toy") -> dict:
    lane = {"type": "LANE_SURFACE_STREET", "polyline": [[0.0, 0.0], [30.0, 0.0]], "speed_limit_kmh": 50.0}
    light = {"lane": "lane", "stop_point": [20.0, 0.0, 0.0], "state": {"object_state": ["LANE_STATE_GO"] * T}}
    return {
        "metadata": {"sdc_id": "ego", "sample_rate": 0.1, "scenario_id": scenario_id},
        "tracks": {"ego": _track(0.0, 10.0), "car": _track(15.0, 8.0)},
        "map_features": {"lane": lane},
        "dynamic_map_states": {"light": light},
    }


def _write(path: Path, data: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data))
    return path


def _digest(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under `folder` (links not followed): to see that reading changed nothing."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.is_symlink()
    }


def _refused(path: Path, *patterns: str) -> None:
    """Reading the ScenarioNet pickle at `path` raises a ScenarioError matching every pattern."""
    with pytest.raises(ScenarioError) as err:
        read_scenarionet_file(path)
    for pattern in patterns:
        assert pattern in str(err.value), (pattern, str(err.value))


def test_the_toy_log_reads() -> None:
    from boxplan.scene.readers import scenario_from_scenarionet

    s = scenario_from_scenarionet(_scenario(), "toy.pkl")
    assert s.num_steps == T and s.map_features[0].speed_limit == pytest.approx(50 / 3.6)
    np.testing.assert_allclose(s.traffic_lights[0].position, [20.0, 0.0])


# ----------------------------------------------------------------------------- text in numbers


@pytest.mark.parametrize(
    ("edit", "field", "expected"),
    [
        (lambda d: d["metadata"].update(sample_rate="fast"), "metadata.sample_rate", "a finite number"),
        (lambda d: d["metadata"].update(sample_rate="0.1"), "metadata.sample_rate", "a finite number"),
        (lambda d: d["metadata"].update(sample_rate=-0.1), "metadata.sample_rate", ">= 0"),
        (lambda d: d["metadata"].update(ts=["a"] * T), "metadata.ts", f"[{T}] increasing times"),
        (lambda d: d["map_features"]["lane"].update(speed_limit_kmh="fifty"), "speed_limit_kmh", "a finite number"),
        (lambda d: d["map_features"]["lane"].update(speed_limit_mph=float("nan"), speed_limit_kmh=None),
         "speed_limit_mph", "a finite number"),
        (lambda d: d["dynamic_map_states"]["light"].update(stop_point="here"), "stop_point", "a point [2] or [3]"),
        (lambda d: d["map_features"]["lane"].update(polyline=[["0", "0"], ["1", "1"]]), "polyline", "[P, 2]"),
        (lambda d: d["tracks"]["car"]["state"].update(heading=["north"] * T), "heading", f"[{T}]"),
        (lambda d: d["tracks"]["ego"]["state"].update(length=["long"] * T), "length", f"[{T}]"),
        (lambda d: d.update(length="five"), "length (number of steps)", "a finite number"),
        (lambda d: d.update(length=4.5), "length (number of steps)", "an integer"),
    ],
)
def test_text_in_a_numeric_field_names_file_field_and_type(tmp_path: Path, edit, field: str, expected: str) -> None:
    data = _scenario()
    edit(data)
    path = _write(tmp_path / "db" / "bad.pkl", data)
    before = _digest(tmp_path)
    _refused(path, str(path), field, expected)
    assert _digest(tmp_path) == before


# ----------------------------------------------------------------------------- complex numbers


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["tracks"]["ego"]["state"].update(position=d["tracks"]["ego"]["state"]["position"] + 1j),
         "tracks['ego'].state.position"),
        (lambda d: d["tracks"]["car"]["state"].update(velocity=[[1 + 2j, 0.0]] * T), "tracks['car'].state.velocity"),
        (lambda d: d["map_features"]["lane"].update(polyline=np.array([[0, 0], [30, 0]], dtype=complex)),
         "map_features['lane'].polyline"),
        (lambda d: d["dynamic_map_states"]["light"].update(stop_point=[20.0 + 1j, 0.0]), "stop_point"),
        (lambda d: d["map_features"]["lane"].update(speed_limit_kmh=50 + 0j), "speed_limit_kmh"),
    ],
)
def test_complex_values_are_refused_not_cut_to_their_real_part(tmp_path: Path, edit, field: str) -> None:
    data = _scenario()
    edit(data)
    path = _write(tmp_path / "bad.pkl", data)
    _refused(path, str(path), field, "complex numbers")


def test_none_in_a_position_is_a_missing_value_as_before(tmp_path: Path) -> None:
    data = _scenario()
    position = data["tracks"]["car"]["state"]["position"].tolist()
    position[2] = [None, None]
    data["tracks"]["car"]["state"]["position"] = position
    s = read_scenarionet_file(_write(tmp_path / "ok.pkl", data))
    assert s.agents_valid[0].tolist() == [True, True, False, True, True]


# ----------------------------------------------------------------------------- Argoverse 2


def _av2_folder(folder: Path, **columns: object) -> Path:
    """A motion-forecasting scenario folder (the ego and one car, T steps); `columns` replace columns."""
    rows = []
    for track, x0 in (("AV", 0.0), ("car", 10.0)):
        for k in range(T):
            rows.append({"track_id": track, "object_type": "vehicle", "timestep": k, "position_x": x0 + k,
                         "position_y": 0.0, "heading": 0.0, "velocity_x": 10.0, "velocity_y": 0.0})
    df = pd.DataFrame(rows)
    for name, values in columns.items():
        df[name] = values
    folder.mkdir(parents=True, exist_ok=True)
    df.to_parquet(folder / "scenario_toy.parquet")
    lane = {"id": 1, "left_lane_boundary": [{"x": 0.0, "y": 2.0, "z": 0.0}, {"x": 30.0, "y": 2.0, "z": 0.0}],
            "right_lane_boundary": [{"x": 0.0, "y": -2.0, "z": 0.0}, {"x": 30.0, "y": -2.0, "z": 0.0}]}
    (folder / "log_map_archive_toy.json").write_text(json.dumps({"lane_segments": {"1": lane}}))
    return folder


def test_the_toy_av2_scenario_reads(tmp_path: Path) -> None:
    (s,) = read_av2(_av2_folder(tmp_path / "mf"))
    assert s.num_steps == T and s.num_agents == 1


@pytest.mark.parametrize(
    ("column", "values", "expected"),
    [
        ("heading", ["north"] * 2 * T, "real numbers, got text 'north'"),
        ("velocity_y", [None, "1.5"] * T, "real numbers, got text '1.5'"),
        ("timestep", ["0"] * 2 * T, "integers, got text '0'"),
        ("timestep", [0.5] * 2 * T, "integers, got 0.5"),
    ],
)
def test_av2_text_in_a_numeric_column_names_file_and_column(tmp_path: Path, column: str, values, expected: str) -> None:
    folder = _av2_folder(tmp_path / "mf", **{column: values})
    before = _digest(tmp_path)
    with pytest.raises(ScenarioError) as err:
        read_av2(folder)
    message = str(err.value)
    assert str(folder / "scenario_toy.parquet") in message and f"column '{column}'" in message
    assert expected in message
    assert _digest(tmp_path) == before


def test_av2_map_points_given_as_text_are_refused(tmp_path: Path) -> None:
    folder = _av2_folder(tmp_path / "mf")
    path = folder / "log_map_archive_toy.json"
    data = json.loads(path.read_text())
    data["lane_segments"]["1"]["left_lane_boundary"][0]["x"] = "0.0"
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError, match=r"lane_segments\['1'\]\.left_lane_boundary: .* got text '0.0'"):
        read_av2(folder)


# ----------------------------------------------------------------------------- links out of a database


def test_a_pickle_linked_from_outside_a_bare_database_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "db"
    _write(db / "a.pkl", _scenario("a"))
    victim = _write(tmp_path / "elsewhere" / "secret.pkl", _scenario("secret"))
    os.symlink(victim, db / "b.pkl")
    before = _digest(tmp_path)
    with pytest.raises(ScenarioError, match=r"b\.pkl: a link to .*secret\.pkl, outside the database folder"):
        read_scenarionet(db)
    (entry,) = list_scenarios(db)  # the database fails as one entry, as a bad index does
    assert entry.kind == "unlisted" and entry.path == db
    with pytest.raises(ScenarioError, match="outside the database folder"):
        entry.read()
    assert _digest(tmp_path) == before


def test_links_that_stay_inside_a_database_are_read(tmp_path: Path) -> None:
    db = tmp_path / "db"
    _write(db / "a.pkl", _scenario("a"))
    os.symlink(db / "a.pkl", db / "b.pkl")
    assert [s.scenario_id for s in read_scenarionet(db)] == ["a", "a"]


def test_a_linked_sub_folder_out_of_the_source_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "logs"
    _write(root / "db1" / "a.pkl", _scenario("a"))
    _write(tmp_path / "elsewhere" / "db" / "secret.pkl", _scenario("secret"))
    _av2_folder(tmp_path / "elsewhere" / "mf")
    os.symlink(tmp_path / "elsewhere" / "db", root / "db2")
    os.symlink(tmp_path / "elsewhere" / "mf", root / "mf")
    with pytest.raises(ScenarioError, match=r"db2: a link to .*elsewhere/db, outside the source folder"):
        read_scenarionet(root)
    with pytest.raises(ScenarioError, match=r"db2: a link to .*, outside the source folder"):
        read_av2(root)
    found = list_scenarios(root)  # each link fails alone; the real database is listed
    assert [(f.path.name, f.kind) for f in found] == [("a.pkl", "scenarionet"), ("db2", "unlisted"),
                                                      ("mf", "unlisted")]
    assert found[0].read().scenario_id == "a"
    for entry in found[1:]:
        with pytest.raises(ScenarioError, match="outside the source folder"):
            entry.read()


def test_a_link_back_up_does_not_loop(tmp_path: Path) -> None:
    root = tmp_path / "logs"
    _write(root / "db1" / "a.pkl", _scenario("a"))
    (root / "group").mkdir()
    os.symlink(root, root / "group" / "up")  # inside the source, back to its top
    assert [s.scenario_id for s in read_scenarionet(root)] == ["a"]
    assert [f.path.name for f in list_scenarios(root)] == ["a.pkl"]


def test_a_scenario_parquet_linked_from_outside_is_refused(tmp_path: Path) -> None:
    outside = _av2_folder(tmp_path / "elsewhere")
    folder = _av2_folder(tmp_path / "logs" / "mf")
    os.symlink(outside / "scenario_toy.parquet", folder / "scenario_other.parquet")
    with pytest.raises(ScenarioError, match=r"scenario_other\.parquet: a link to .*, outside the source folder"):
        read_av2(tmp_path / "logs")
    found = list_scenarios(tmp_path / "logs")
    assert [(f.path.name, f.kind) for f in found] == [("scenario_other.parquet", "unlisted"),
                                                      ("scenario_toy.parquet", "av2-motion-forecasting")]
    assert found[1].read().num_steps == T
