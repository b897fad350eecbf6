"""Readers: recorded or simulated driving -> `Scenario` (world frame, numpy, 10 Hz).

`read_scenarios(source)` detects the format:
- ScenarioNet pickles: one `.pkl`, a database folder (with or without `dataset_summary.pkl` /
  `dataset_mapping.pkl`) or a folder of databases (`scenarionet.read_scenarionet`);
- Argoverse 2: motion-forecasting scenario folders / parquet files and sensor-log folders
  (`av2.read_av2`);
- a folder holding any mix of the above is searched recursively, in sorted order.

`list_scenarios(source)` finds the same scenarios without reading them: one `ScenarioFile` per
scenario (a pickle, a motion-forecasting parquet, a sensor-log folder), each read on its own, so that a
caller going through many logs (`boxplan simulate`) can let a corrupt one fail alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from boxplan.scene.readers._common import link_outside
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
    INDEX_FILES,
    is_scenarionet_database,
    iter_scenarionet,
    read_scenarionet,
    read_scenarionet_file,
    scenario_from_scenarionet,
    scenarionet_files,
)
from boxplan.scene.route import with_logged_route
from boxplan.scene.scenario import Scenario, ScenarioError

__all__ = [
    "ScenarioFile",
    "UnsafePickleError",
    "iter_scenarionet",
    "list_scenarios",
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

SCENARIONET = "scenarionet"
AV2_MOTION_FORECASTING = "av2-motion-forecasting"
AV2_SENSOR_LOG = "av2-sensor-log"
UNLISTED = "unlisted"

_READERS: dict[str, Callable[[Path], Scenario]] = {
    SCENARIONET: read_scenarionet_file,
    AV2_MOTION_FORECASTING: read_av2_motion_forecasting,
    AV2_SENSOR_LOG: read_av2_sensor_log,
}


@dataclass(frozen=True)
class ScenarioFile:
    """One scenario's file or folder, found but not read; `read()` loads it and raises for it alone.

    kind: 'scenarionet' (a pickle), 'av2-motion-forecasting' (a scenario parquet), 'av2-sensor-log' (a
    log folder), or 'unlisted': a ScenarioNet database whose index could not be read, names a missing
    file or leads outside it, or a linked folder or file that leads outside the source, so its
    scenarios are unknown; `read()` raises `error` (which names the index file or the link).
    """

    path: Path
    kind: str
    error: str = ""

    def read(self) -> Scenario:
        """The scenario, its route the lanes its logged driver follows (boxplan.scene.route)."""
        if self.kind == UNLISTED:
            raise ScenarioError(self.error)
        return with_logged_route(_READERS[self.kind](self.path))


def _database_entries(folder: Path) -> list[ScenarioFile]:
    """The pickles a ScenarioNet database lists; one 'unlisted' entry when its index is unusable."""
    try:
        return [ScenarioFile(p, SCENARIONET) for p in scenarionet_files(folder)]
    except ScenarioError as err:  # the index fails this database only, not its neighbours
        return [ScenarioFile(folder, UNLISTED, str(err))]


def _inside(path: Path, kind: str, root: Path) -> ScenarioFile:
    """The entry of `path`, or an 'unlisted' one refusing it when it is a link that leads out of `root`."""
    refusal = link_outside(path, root)
    return ScenarioFile(path, kind) if refusal is None else ScenarioFile(path, UNLISTED, refusal)


def _list_folder(folder: Path, root: Path, seen: set[Path]) -> list[ScenarioFile]:
    """Entries under `folder` of the source whose resolved root is `root`; `seen`: the resolved folders
    searched so far (a link back up is searched once)."""
    if is_scenarionet_database(folder):
        return _database_entries(folder)
    if is_av2_motion_forecasting(folder):
        return [_inside(p, AV2_MOTION_FORECASTING, root) for p in sorted(folder.glob("scenario_*.parquet"))]
    if is_av2_sensor_log(folder):
        return [ScenarioFile(folder, AV2_SENSOR_LOG)]
    out: list[ScenarioFile] = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        refusal, target = link_outside(sub, root), sub.resolve()
        if refusal is not None:  # a link out of the source fails alone, as a bad index does
            out.append(ScenarioFile(sub, UNLISTED, refusal))
        elif target not in seen:
            seen.add(target)
            out.extend(_list_folder(sub, root, seen))
    return out


def _list_file(path: Path) -> list[ScenarioFile]:
    if path.suffix == ".pkl":
        return _database_entries(path.parent) if path.name in INDEX_FILES else [ScenarioFile(path, SCENARIONET)]
    if path.suffix == ".parquet":
        return [ScenarioFile(path, AV2_MOTION_FORECASTING)]
    if path.suffix == ".feather":
        if is_av2_sensor_log(path.parent):
            return [ScenarioFile(path.parent, AV2_SENSOR_LOG)]
        raise ScenarioError(f"{path}: not an Argoverse 2 scenario parquet or sensor-log feather file")
    raise ScenarioError(f"{path}: unknown scenario file type (expected .pkl, .parquet or an AV2 .feather)")


def list_scenarios(source: str | Path) -> list[ScenarioFile]:
    """Every scenario at `source` (a path; see the module doc), unread, in a deterministic order.

    Raises `ScenarioError` for a path that does not exist or holds no data in a known format; a file
    that is there but corrupt raises only when its entry is read.
    """
    text = str(source)
    if text.startswith(HIGHWAY_ENV_PREFIX):
        # Place for the highway-env recorder: 'highway-env:<env>:<episodes>' is parsed and recorded by
        # its owner's module (to be wired in here); nothing below handles it.
        raise ScenarioError(f"{text!r}: highway-env sources are not wired into read_scenarios yet")
    path = Path(source)
    if path.is_file():
        return _list_file(path)
    if not path.is_dir():
        raise ScenarioError(f"{path}: no such file or folder (nor a 'highway-env:<env>:<episodes>' source)")
    root = path.resolve()
    found = _list_folder(path, root, {root})
    if not found:
        raise ScenarioError(
            f"{path}: no scenarios found (expected ScenarioNet *.pkl databases, Argoverse 2 scenario_*.parquet "
            "folders or sensor-log folders with city_SE3_egovehicle.feather)"
        )
    return found


def read_scenarios(source: str | Path) -> list[Scenario]:
    """All scenarios at `source` (a path; see the module doc), in a deterministic order.

    Raises `ScenarioError` for a path that does not exist or holds no data in a known format, and for
    the first file that cannot be read (`list_scenarios` lets each fail on its own).
    """
    return [entry.read() for entry in list_scenarios(source)]
