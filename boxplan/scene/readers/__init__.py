"""Readers: recorded or simulated driving -> `Scenario` (world frame, numpy, 10 Hz).

`read_scenarios(source)` detects the format:
- ScenarioNet pickles: one `.pkl`, a database folder (with or without `dataset_summary.pkl` /
  `dataset_mapping.pkl`) or a folder of databases (`scenarionet.read_scenarionet`);
- Argoverse 2: motion-forecasting scenario folders / parquet files and sensor-log folders
  (`av2.read_av2`);
- a folder holding any mix of the above is searched recursively, in sorted order.
"""

from __future__ import annotations

from pathlib import Path

from boxplan.scene.readers.av2 import (
    is_av2_motion_forecasting,
    is_av2_sensor_log,
    read_av2,
    read_av2_map,
    read_av2_motion_forecasting,
    read_av2_sensor_log,
)
from boxplan.scene.readers.safe_pickle import UnsafePickleError, safe_load, safe_loads
from boxplan.scene.readers.scenarionet import (
    is_scenarionet_database,
    iter_scenarionet,
    read_scenarionet,
    read_scenarionet_file,
    scenario_from_scenarionet,
    scenarionet_files,
)
from boxplan.scene.scenario import Scenario, ScenarioError

__all__ = [
    "UnsafePickleError",
    "iter_scenarionet",
    "read_av2",
    "read_av2_map",
    "read_av2_motion_forecasting",
    "read_av2_sensor_log",
    "read_scenarionet",
    "read_scenarionet_file",
    "read_scenarios",
    "safe_load",
    "safe_loads",
    "scenario_from_scenarionet",
    "scenarionet_files",
]

HIGHWAY_ENV_PREFIX = "highway-env:"


def _read_folder(folder: Path) -> list[Scenario]:
    if is_scenarionet_database(folder):
        return read_scenarionet(folder)
    if is_av2_motion_forecasting(folder) or is_av2_sensor_log(folder):
        return read_av2(folder)
    out: list[Scenario] = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        out.extend(_read_folder(sub))
    return out


def read_scenarios(source: str | Path) -> list[Scenario]:
    """All scenarios at `source` (a path; see the module doc), in a deterministic order.

    Raises `ScenarioError` for a path that does not exist or holds no data in a known format.
    """
    text = str(source)
    if text.startswith(HIGHWAY_ENV_PREFIX):
        # Place for the highway-env recorder: 'highway-env:<env>:<episodes>' is parsed and recorded by
        # its owner's module (to be wired in here); nothing below handles it.
        raise ScenarioError(f"{text!r}: highway-env sources are not wired into read_scenarios yet")
    path = Path(source)
    if path.is_file():
        if path.suffix == ".pkl":
            return read_scenarionet(path)
        if path.suffix in (".parquet", ".feather"):
            return read_av2(path)
        raise ScenarioError(
            f"{path}: unknown scenario file type (expected .pkl, .parquet or an AV2 .feather)"
        )
    if not path.is_dir():
        raise ScenarioError(f"{path}: no such file or folder (nor a 'highway-env:<env>:<episodes>' source)")
    scenarios = _read_folder(path)
    if not scenarios:
        raise ScenarioError(
            f"{path}: no scenarios found (expected ScenarioNet *.pkl databases, Argoverse 2 scenario_*.parquet "
            "folders or sensor-log folders with city_SE3_egovehicle.feather)"
        )
    return scenarios
