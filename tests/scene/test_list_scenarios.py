"""`list_scenarios`: every scenario of a source found without reading it, each read on its own."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from boxplan.scene.readers import list_scenarios, read_scenarios
from boxplan.scene.scenario import ScenarioError
from tests.conftest import shared_data


def _write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_corrupt_files_are_listed_and_fail_only_when_read(tmp_path):
    _write(tmp_path / "sn" / "b.pkl", b"not a pickle")
    _write(tmp_path / "sn" / "a.pkl", pickle.dumps({"no": "metadata"}))
    _write(tmp_path / "av" / "mf" / "scenario_x.parquet", b"PAR1 cut short")
    _write(tmp_path / "av" / "log" / "city_SE3_egovehicle.feather", b"cut")
    found = list_scenarios(tmp_path)  # nothing is read: no error yet
    assert [(f.path.relative_to(tmp_path).as_posix(), f.kind) for f in found] == [
        ("av/log", "av2-sensor-log"),
        ("av/mf/scenario_x.parquet", "av2-motion-forecasting"),
        ("sn/a.pkl", "scenarionet"),
        ("sn/b.pkl", "scenarionet"),
    ]
    for entry in found:
        with pytest.raises(ScenarioError, match=str(entry.path)):
            entry.read()
    with pytest.raises(ScenarioError, match=str(tmp_path / "av" / "log")):
        read_scenarios(tmp_path)  # reading them all stops at the first bad one


def test_an_unreadable_index_is_one_entry_of_its_database(tmp_path):
    _write(tmp_path / "db1" / "dataset_mapping.pkl", b"\x80\x04broken")
    _write(tmp_path / "db2" / "dataset_summary.pkl", pickle.dumps({"gone.pkl": {}}))
    _write(tmp_path / "db3" / "s.pkl", b"")
    found = list_scenarios(tmp_path)
    assert [(f.path, f.kind) for f in found] == [
        (tmp_path / "db1", "unlisted"),
        (tmp_path / "db2", "unlisted"),
        (tmp_path / "db3" / "s.pkl", "scenarionet"),
    ]
    with pytest.raises(ScenarioError, match="dataset_mapping.pkl"):
        found[0].read()
    with pytest.raises(ScenarioError, match="lists 'gone.pkl' but"):
        found[1].read()


def test_sources_that_hold_nothing_are_refused_when_listed(tmp_path):
    with pytest.raises(ScenarioError, match="no such file or folder"):
        list_scenarios(tmp_path / "missing")
    _write(tmp_path / "docs" / "notes.txt", b"hello")
    with pytest.raises(ScenarioError, match="no scenarios found"):
        list_scenarios(tmp_path / "docs")
    with pytest.raises(ScenarioError, match="unknown scenario file type"):
        list_scenarios(tmp_path / "docs" / "notes.txt")


def test_the_shared_logs_list_as_they_read():
    root = shared_data()
    found = list_scenarios(root)
    assert [f.kind for f in found].count("av2-sensor-log") == 3
    nuscenes = [f for f in found if "nuscenes_0" in str(f.path)]
    assert [s.scenario_id for s in (f.read() for f in nuscenes)] == ["scene-0061", "scene-0103"]
    assert [f.path for f in list_scenarios(root / "scenarionet" / "nuscenes_4" / "dataset_summary.pkl")] == [
        f.path for f in found if "nuscenes_4" in str(f.path)
    ]
