"""Reading a `boxplan simulate` output folder: its rows, summary, run description and rollouts.

A run folder holds results.json (or results.csv), summary.json, run.json and rollouts/<index>_<id>.npz
(`rollout_name`; see `boxplan.eval.runner.save_rollout`). Everything read here is checked at this
boundary: a bad folder raises `ReportError` naming the file; a bad rollout raises it naming the file and
the field. A rollout records its row's index and scenario id, and `rollout_owner_error` holds it to them.
"""

from __future__ import annotations

import csv
import json
import math
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.kinematics import VehicleParams

PLAN_DT = 0.1
"""s between a plan's poses; the first pose is PLAN_DT after the step it was planned at."""

REFINER_STATUSES = ("solved", "solved_relaxed", "fallback_clamp")
"""Plan statuses that only the refiner reports (others: 'raw', 'log', 'ok' from unrefined policies)."""


class ReportError(ValueError):
    """A run folder or rollout that cannot be reported on (the message names the file and field)."""


@dataclass(frozen=True)
class RunInput:
    """One `boxplan simulate` output folder.

    rows: one dict per scenario (results.json, else results.csv with numbers parsed);
    summary: summary.json ({} when absent); info: run.json ({} when absent).
    """

    path: Path
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    info: dict[str, Any]

    @property
    def policy(self) -> str:
        """The policy label the rows carry (planner, planner-raw, expert, idm, ...)."""
        if self.summary.get("policy"):
            return str(self.summary["policy"])
        if self.rows and self.rows[0].get("policy"):
            return str(self.rows[0]["policy"])
        return str(self.info.get("policy", self.path.name))

    @property
    def source(self) -> str:
        """Where the scenarios came from (a folder or highway-env:<env>:<episodes>)."""
        return str(self.info.get("scenarios", self.summary.get("scenarios_source", "")))

    @property
    def source_name(self) -> str:
        """The source in a word: the env of a highway-env source, else the last part of the path."""
        return source_name(self.source)

    @property
    def name(self) -> str:
        """The run by policy and source, e.g. 'planner · roundabout-v0' or 'expert · nuscenes_0'."""
        return f"{self.policy} · {self.source_name}" if self.source_name else self.policy

    @property
    def is_highway(self) -> bool:
        ids = [str(r.get("scenario_id", "")) for r in self.rows]
        return self.source.startswith("highway-env") or any(i.startswith("highway-env/") for i in ids)


def source_name(source: str) -> str:
    """'highway-env:merge-v0:5:1000' -> 'merge-v0'; '../shared/data/scenarionet/nuscenes_0' -> 'nuscenes_0'."""
    if source.startswith("highway-env:"):
        return source.split(":")[1] or source
    return Path(source).name or source


TEXT_COLUMNS = frozenset({"scenario_id", "source", "policy", "status", "error", "plan_status", "end_reason"})
"""results.csv columns kept as text: a scenario id such as '0061' names its rollout file as written."""


def _number(text: str) -> Any:
    """A CSV cell as int, float, None (empty) or the text itself."""
    if text == "":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: not readable as JSON ({err})") from err


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The per-scenario rows of a run folder: results.json, else results.csv."""
    if (path / "results.json").is_file():
        rows = _read_json(path / "results.json")
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise ReportError(f"{path / 'results.json'}: expected a list of objects (one per scenario)")
        return rows
    if (path / "results.csv").is_file():
        with (path / "results.csv").open(newline="") as f:
            return [{k: v if k in TEXT_COLUMNS else _number(v) for k, v in r.items()} for r in csv.DictReader(f)]
    raise ReportError(f"{path}: no results.json or results.csv (is it a `boxplan simulate --out` folder?)")


def load_run(path: str | Path) -> RunInput:
    """Read a run folder's rows, summary and run description."""
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"{path}: not a folder (expected the output folder of `boxplan simulate`)")
    rows = read_rows(path)
    summary = _read_json(path / "summary.json") if (path / "summary.json").is_file() else {}
    info = _read_json(path / "run.json") if (path / "run.json").is_file() else {}
    for name, value in (("summary.json", summary), ("run.json", info)):
        if not isinstance(value, dict):
            raise ReportError(f"{path / name}: expected a JSON object")
    return RunInput(path, rows, summary, info)


def row_index(row: dict[str, Any], position: int) -> int:
    """The scenario's index (its rollout file's prefix); its position in the rows when absent."""
    value = row.get("index")
    if isinstance(value, (int, float)) and not (isinstance(value, float) and math.isnan(value)):
        return int(value)
    return position


def rollout_name(index: int, scenario_id: str) -> str:
    """The file name of a row's rollout: <index:04d>_<scenario id, file-name safe>.npz."""
    return f"{index:04d}_{re.sub(r'[^A-Za-z0-9_.-]+', '_', scenario_id)[:80]}.npz"


def find_rollout(run_dir: Path, index: int, scenario_id: str) -> Path | None:
    """The row's rollouts/<index:04d>_<scenario id>.npz, or None (a file of the same index but another
    scenario id is another scenario's, never this row's)."""
    path = run_dir / "rollouts" / rollout_name(index, scenario_id)
    return path if path.is_file() else None


def rollout_owner_error(rollout: Rollout, index: int, scenario_id: str) -> str:
    """Why `rollout` is not the row's (index, scenario id), or '' when it is (or records neither)."""
    if rollout.scenario_id is None or rollout.index is None:
        return ""  # written before rollouts recorded their row: the file name is all there is
    if rollout.scenario_id == scenario_id and rollout.index == index:
        return ""
    return (
        f"{rollout.path.name} records scenario {rollout.scenario_id!r} (row {rollout.index}), not this "
        f"row's {scenario_id!r} (row {index})"
    )


@dataclass
class Rollout:
    """One scenario's recorded run (world frame). S steps, P = S - 1 plans of T poses.

    steps [S] log steps; timestamps [S] s; ego [S, 5] driven ego centre (x, y, yaw, vx, vy);
    plans [P, T, 3] tracked (refined) plans; raw [P, T, 3] plans before refinement; statuses [P];
    expert_track [L, 5] + expert_valid [L] the logged ego over the whole log (L = 0 without one);
    agents [N, S, 5], agents_valid [N, S], agents_size [N, 2], agents_type [N] (only with scene=True);
    lanes: map polylines, each [K_i, 2] (only with scene=True); ego_size [2] (length, width).
    scenario_id, index: the row it was written for (None in rollouts written before they recorded it).
    driven: [S, 3] the vehicle's own (speed m/s along the heading, accel m/s^2, steering rad) at each
    step, the state the plans started from (None in rollouts written before it was recorded).
    """

    path: Path
    steps: np.ndarray
    timestamps: np.ndarray
    ego: np.ndarray
    plans: np.ndarray
    raw: np.ndarray
    statuses: np.ndarray
    expert_track: np.ndarray
    expert_valid: np.ndarray
    ego_size: np.ndarray
    agents: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 5)))
    agents_valid: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    agents_size: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    agents_type: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    lanes: list[np.ndarray] = field(default_factory=list)
    scenario_id: str | None = None
    index: int | None = None
    driven: np.ndarray | None = None

    @property
    def num_plans(self) -> int:
        return len(self.plans)

    @property
    def horizon(self) -> int:
        return self.plans.shape[1]

    @property
    def dt(self) -> float:
        """s between the run's steps (median timestamp step; PLAN_DT when unknown)."""
        if len(self.timestamps) < 2:
            return PLAN_DT
        step = float(np.median(np.diff(self.timestamps)))
        return step if step > 0 and math.isfinite(step) else PLAN_DT

    @property
    def has_expert(self) -> bool:
        return len(self.expert_track) > 0

    @property
    def refined_differs(self) -> bool:
        """Whether the tracked plans differ from the raw ones, or the refiner reported on them."""
        return bool(np.any(np.isin(self.statuses, REFINER_STATUSES))) or not np.array_equal(
            self.plans, self.raw
        )


def _field(
    z: Any, path: Path, name: str, ndim: int, last: int | None = None, dtype: Any = np.float64
) -> np.ndarray:
    if name not in z.files:
        raise ReportError(f"{path}: field {name!r} missing")
    a = np.asarray(z[name])
    if a.ndim != ndim or (last is not None and a.shape[-1] != last):
        want = f"{ndim} dims" + (f" with last dim {last}" if last is not None else "")
        raise ReportError(f"{path}: field {name!r} must have {want}, got shape {a.shape}")
    return a.astype(dtype, copy=False) if dtype is not None else a


def load_rollout(path: str | Path, scene: bool = False) -> Rollout:
    """Read rollouts/<n>.npz; `scene` also reads the agents and the map (only the plots need them)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise ReportError(f"{path}: not a readable .npz ({err})") from err
    with z:
        try:
            return _rollout_from(z, path, scene)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            if isinstance(err, ReportError):
                raise
            raise ReportError(f"{path}: damaged ({err})") from err


def _rollout_from(z: Any, path: Path, scene: bool) -> Rollout:
    steps = _field(z, path, "steps", 1, dtype=np.int64)
    ego = _field(z, path, "ego", 2, 5)
    plans = _field(z, path, "plans", 3, 3)
    raw = _field(z, path, "raw", 3, 3)
    statuses = _field(z, path, "statuses", 1, dtype=None).astype(str)
    s = len(steps)
    if len(ego) != s:
        raise ReportError(
            f"{path}: field 'ego' must have shape [S, 5] with S = {s} (len(steps)), got {ego.shape}"
        )
    if raw.shape != plans.shape:
        raise ReportError(
            f"{path}: field 'raw' must have the shape of 'plans' {plans.shape}, got {raw.shape}"
        )
    if len(plans) > s or len(statuses) != len(plans):
        raise ReportError(
            f"{path}: fields 'plans' [P, T, 3] and 'statuses' [P] need P <= {s} (len(steps)) plans, "
            f"got {plans.shape} and {statuses.shape}"
        )
    timestamps = _field(z, path, "timestamps", 1) if "timestamps" in z.files else np.arange(s) * PLAN_DT
    if "expert_track" in z.files:
        expert = _field(z, path, "expert_track", 2, 5)
        expert_valid = _field(z, path, "expert_valid", 1, dtype=bool)
        if len(expert_valid) != len(expert):
            raise ReportError(
                f"{path}: field 'expert_valid' must have shape [L] = [{len(expert)}], got {expert_valid.shape}"
            )
    else:
        expert, expert_valid = np.zeros((0, 5)), np.zeros(0, dtype=bool)
    if "has_expert" in z.files and not bool(z["has_expert"]):
        expert, expert_valid = np.zeros((0, 5)), np.zeros(0, dtype=bool)
    ego_size = (
        _field(z, path, "ego_size", 1)
        if "ego_size" in z.files
        else np.array([VehicleParams().length, VehicleParams().width])
    )
    out = Rollout(path, steps, timestamps, ego, plans, raw, statuses, expert, expert_valid, ego_size)
    out.scenario_id, out.index = _owner(z, path)
    if "driven" in z.files:
        out.driven = _field(z, path, "driven", 2, 3)
        if len(out.driven) != s:
            raise ReportError(
                f"{path}: field 'driven' must have shape [S, 3] with S = {s} (len(steps)), got {out.driven.shape}"
            )
    if scene:
        _read_scene(z, path, out)
    return out


def _owner(z: Any, path: Path) -> tuple[str | None, int | None]:
    """The (scenario id, row index) a rollout records, or (None, None) when it records neither."""
    if "scenario_id" not in z.files and "index" not in z.files:
        return None, None
    scenario_id = _field(z, path, "scenario_id", 0, dtype=None)
    index = _field(z, path, "index", 0, dtype=None)
    if scenario_id.dtype.kind != "U" or index.dtype.kind not in "iu":
        raise ReportError(
            f"{path}: fields 'scenario_id' (a string) and 'index' (an integer) must be scalars, got dtypes "
            f"{scenario_id.dtype} and {index.dtype}"
        )
    return str(scenario_id), int(index)


def _read_scene(z: Any, path: Path, out: Rollout) -> None:
    s = len(out.steps)
    if "agents" in z.files:
        out.agents = _field(z, path, "agents", 3, 5)
        out.agents_valid = _field(z, path, "agents_valid", 2, dtype=bool)
        out.agents_size = _field(z, path, "agents_size", 2, 2)
        out.agents_type = _field(z, path, "agents_type", 1, dtype=np.int64)
        n = len(out.agents)
        if out.agents.shape[1] != s or out.agents_valid.shape != (n, s) or len(out.agents_size) != n:
            raise ReportError(
                f"{path}: agents [N, S, 5], agents_valid [N, S], agents_size [N, 2] need S = {s}; got "
                f"{out.agents.shape}, {out.agents_valid.shape}, {out.agents_size.shape}"
            )
    if "lane_points" in z.files:
        points = _field(z, path, "lane_points", 2, 2)
        splits = (
            _field(z, path, "lane_splits", 1, dtype=np.int64)
            if "lane_splits" in z.files
            else np.zeros(0, np.int64)
        )
        if len(splits) and (splits.min() < 0 or splits.max() > len(points)):
            raise ReportError(f"{path}: field 'lane_splits' indexes outside lane_points [{len(points)}, 2]")
        out.lanes = [p for p in np.split(points, splits) if len(p) >= 2] if len(points) else []
