"""`boxplan simulate`: closed-loop runs of one policy over many scenarios, each recorded on its own.

Output folder::

    run.json                    what ran: policy, refine flag, scenarios source, simulation config, and what
                                it drove with: vehicle, limits, every refiner setting, boxplan version
    results.csv, results.json   one row per scenario (status ok | failed, scores, counts, timings)
    summary.json                the aggregate printed at the end
    rollouts/<n>_<id>.npz       what the report draws: ego track, tracked and raw plans, expert, agents,
                                map, and the row (index, scenario id) it belongs to

Scenarios are listed first and read one at a time inside their own row, so a corrupt log fails its row
and the others still run. The out folder must be missing, empty, or an earlier run of the same policy,
refine flag and scenarios source (its run.json says so): that one is overwritten, its rows and
rollouts removed first, so a folder never mixes two runs. Anything else is refused (`RunFolderError`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from boxplan.eval.metrics import MetricMap, evaluate_closed_loop, mean_score
from boxplan.eval.policies import ConstantVelocityPolicy, ExpertPolicy, IDMPolicy, PlannerPolicy, Policy
from boxplan.eval.report.data import rollout_name
from boxplan.eval.run_config import RunConfig
from boxplan.eval.simulate import LogReplay, Rollout, SimConfig, check_sample_rate, simulate
from boxplan.kinematics import VehicleParams
from boxplan.scene.cache import write_bytes_atomic, write_json_atomic
from boxplan.scene.scenario import MapType, Scenario
from boxplan.scene.sources import parse_highway

if TYPE_CHECKING:
    from boxplan.eval.highway import HighwayRun
    from boxplan.scene.readers import ScenarioFile

BASELINES = ("expert", "constant-velocity", "idm")
RUN_FILE = "run.json"
ROW_FILES = ("results.csv", "results.json", "summary.json")
ROLLOUTS = "rollouts"


@dataclass(frozen=True)
class PolicySpec:
    """`expert`, `constant-velocity`, `idm`, or a checkpoint path (the planner; `refine` adds the QP)."""

    name: str
    refine: bool = True

    @property
    def is_planner(self) -> bool:
        return self.name not in BASELINES


def make_policy(
    spec: PolicySpec, log: Scenario | None, planner_cache: dict, run_config: RunConfig = RunConfig()
) -> Policy | None:
    """The policy for one scenario (`log` None in highway-env, where `expert` is highway-env's own);
    the planner drives `run_config`'s vehicle with its refiner settings and limits."""
    if spec.name == "expert":
        return ExpertPolicy(log) if log is not None else None
    if spec.name == "constant-velocity":
        return ConstantVelocityPolicy()
    if spec.name == "idm":
        return IDMPolicy()
    if "planner" not in planner_cache:
        from boxplan.planner import Planner

        params = run_vehicle(run_config, log is None)
        refiner = run_config.refiner(params) if spec.refine else None
        planner_cache["planner"] = Planner.from_checkpoint(spec.name, refiner=refiner, params=params,
                                                           guard=run_config.guard)
    return PlannerPolicy(planner_cache["planner"])


def _highway():  # noqa: ANN202
    """boxplan.eval.highway, imported only where a highway-env run needs it (it imports highway-env)."""
    from boxplan.eval import highway

    return highway


def run_vehicle(run_config: RunConfig, highway: bool) -> VehicleParams:
    """The ego's parameters: highway-env's car there, else the config's vehicle (nuPlan's by default)."""
    return run_config.vehicle_for(highway, _highway().HIGHWAY_VEHICLE if highway else VehicleParams())


def _metric_map(scenario: Scenario, near: np.ndarray) -> MetricMap:
    """The scenario's map for the metrics, its drivable area built around `near` [S, 2] (the run's
    ego track) only: exact for every question the metrics ask, at a fraction of the whole map's cost."""
    return MetricMap.from_scenario(scenario, near=near)


def log_replay_row(log: Scenario, rollout: Rollout, params: VehicleParams) -> dict[str, Any]:
    """Scores of a log-replay rollout: nuPlan's closed-loop metrics against the logged expert."""
    span = rollout.steps
    scene = rollout.scene
    metrics = evaluate_closed_loop(
        rollout.ego[:, :3],
        log.dt,
        scene.agents[:, span],
        scene.agents_valid[:, span],
        scene.agents_size,
        scene.agents_type,
        _metric_map(log, rollout.ego[:, :2]),
        log.ego[span][log.ego_valid[span], :3],
        ego_speed=np.hypot(rollout.ego[:, 3], rollout.ego[:, 4]),
        params=params,
    )
    row = {k: float(v[0]) for k, v in metrics.scores().items()}
    row["collisions_at_fault"] = int(metrics.collisions.counts[0].sum())
    row["progress_m"] = float(np.hypot(*(rollout.ego[-1, :2] - rollout.ego[0, :2])))
    return row


def highway_row(run: HighwayRun) -> dict[str, Any]:
    """What a highway-env episode shows: crash, off-road, progress and comfort."""
    from boxplan.eval.metrics import ego_is_comfortable, kinematic_feasibility

    vehicle = _highway().HIGHWAY_VEHICLE
    ego = run.scene.ego[run.first_step :]
    row: dict[str, Any] = {
        "end_reason": run.end_reason,
        "crashed": int(run.crashed),
        "off_road": int(run.off_road),
        "duration_s": float(run.scene.timestamps[-1] - run.scene.timestamps[run.first_step]),
        "progress_m": float(np.hypot(*np.diff(ego[:, :2], axis=0).T).sum()),
        "mean_speed": float(np.hypot(ego[:, 3], ego[:, 4]).mean()),
    }
    if len(ego) >= 4:
        row["ego_is_comfortable"] = float(ego_is_comfortable(ego[:, :3], run.scene.dt, params=vehicle).score.reshape(-1)[0])
        row["kinematic_feasibility"] = float(
            kinematic_feasibility(ego[:, :3], run.scene.dt, params=vehicle).score.reshape(-1)[0]
        )
    return row


def save_rollout(
    path: Path, log: Scenario, steps: np.ndarray, ego: np.ndarray, plans: np.ndarray, raw: np.ndarray,
    statuses: list[str], params: VehicleParams, expert: Scenario | None, index: int,
    driven: np.ndarray | None = None,
) -> None:
    """Everything the report draws for one run, as plain arrays (no pickles).

    index and scenario_id (scalars): the row the rollout belongs to, which the report checks;
    steps [S]: scene steps of the run; ego [S, 5] the driven ego; plans / raw [S-1, T, 3] world-frame plans
    (tracked / before refinement); expert_track [L, 5] with expert_valid [L]: the logged ego over the whole
    log (has_expert False in highway-env, where nobody logged one); agents [N, S, 5] over the run's steps;
    driven [S, 3] (speed m/s, accel m/s^2, steering rad): the vehicle's own state at each step, which
    the plans started from (written when given).
    """
    lanes = [f.polyline for f in log.map_features if f.type in (MapType.LANE, MapType.ROAD_EDGE, MapType.ROAD_LINE, MapType.LANE_BOUNDARY)]
    lane_points = np.concatenate(lanes) if lanes else np.zeros((0, 2))
    lane_splits = np.cumsum([len(x) for x in lanes])[:-1] if lanes else np.zeros(0, dtype=np.int64)
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        index=np.array(index, dtype=np.int64),
        scenario_id=np.array(log.scenario_id, dtype=np.str_),
        steps=steps,
        timestamps=log.timestamps[steps],
        ego=ego,
        has_expert=np.array(expert is not None),
        expert_track=(expert.ego if expert is not None else np.zeros((0, 5))),
        expert_valid=(expert.ego_valid if expert is not None else np.zeros(0, dtype=bool)),
        plans=plans.astype(np.float32),
        raw=raw.astype(np.float32),
        statuses=np.array(statuses, dtype=np.str_),
        agents=log.agents[:, steps].astype(np.float32),
        agents_valid=log.agents_valid[:, steps],
        agents_size=log.agents_size,
        agents_type=log.agents_type,
        lane_points=lane_points.astype(np.float32),
        lane_splits=lane_splits.astype(np.int64),
        ego_size=np.array([params.length, params.width]),
        **({"driven": np.asarray(driven, dtype=np.float64)} if driven is not None else {}),
    )
    write_bytes_atomic(path, buffer.getvalue())


def _status_counts(statuses: list[str]) -> str:
    return ";".join(f"{k}={v}" for k, v in sorted(Counter(statuses).items()))


@dataclass(frozen=True)
class ScenarioSource:
    """One scenario, not yet loaded. where: its log file or folder, or its highway-env episode, known
    before it is read so that a row that fails to load still says what it was; load (or calling it):
    ('log', Scenario) or ('highway', (env, seed))."""

    where: str
    load: Callable[[], tuple[str, Any]]

    def __call__(self) -> tuple[str, Any]:
        return self.load()


def policy_label(spec: PolicySpec) -> str:
    """The row's policy: a baseline's name, or planner / planner-raw."""
    return spec.name if not spec.is_planner else ("planner" if spec.refine else "planner-raw")


def _error_text(error: Exception, where: str) -> str:
    """'Type: message', led by the scenario's file when the message does not name it."""
    text = f"{type(error).__name__}: {error}"
    return text if not where or where in text else f"{where}: {text}"


def _new_row(index: int, spec: PolicySpec, where: str) -> dict[str, Any]:
    return {"index": index, "scenario_id": "", "source": where, "policy": policy_label(spec)}


def _fail(row: dict[str, Any], error: Exception, where: str) -> None:
    row["status"] = "failed"
    row["error"] = _error_text(error, where)
    row["traceback"] = traceback.format_exc(limit=6)


def _finish(row: dict[str, Any], statuses: list[str], seconds: np.ndarray) -> None:
    row["plan_status"] = _status_counts(statuses)
    row["plan_ms_mean"] = float(np.mean(seconds) * 1e3) if len(seconds) else None
    row["status"] = "ok"


def _log_row(row: dict[str, Any], index: int, log: Scenario, rollout: Rollout, out: Path, params: VehicleParams) -> None:
    """Fill `row` from a finished log replay and write its rollout file."""
    row.update(log_replay_row(log, rollout, params))
    row["steps"] = len(rollout.steps) - 1
    path = out / ROLLOUTS / rollout_name(index, log.scenario_id)
    save_rollout(
        path, rollout.scene, rollout.steps, rollout.ego, rollout.plans, rollout.raw, rollout.statuses, params, log,
        index, rollout.driven,
    )
    _finish(row, rollout.statuses, rollout.plan_seconds)


def run_one(
    index: int, spec: PolicySpec, scenario_source: Callable[[], tuple[str, Any]], out: Path, config: SimConfig,
    planner_cache: dict, run_config: RunConfig = RunConfig(),
) -> dict[str, Any]:
    """One scenario; any exception (reading the log included) becomes a failed row, never an aborted run.

    scenario_source: a ScenarioSource (its `where` becomes the row's source), or any zero-argument loader.
    """
    where = getattr(scenario_source, "where", "")
    row = _new_row(index, spec, where)
    wall = time.perf_counter()
    try:
        kind, item = scenario_source()
        if kind == "log":
            log: Scenario = item
            row["scenario_id"] = log.scenario_id
            check_sample_rate(log, config.dt)  # before any policy is built: every policy is refused alike
            policy = make_policy(spec, log, planner_cache, run_config)
            params = run_vehicle(run_config, highway=False)
            _log_row(row, index, log, simulate(log, policy, config, params), out, params)
        else:
            env, seed = item
            policy = make_policy(spec, None, planner_cache, run_config)
            run = _highway().run_highway(env, policy, seed, config.duration_s)
            row["scenario_id"] = run.scenario_id
            row.update(highway_row(run))
            row["steps"] = len(run.steps) - 1
            if len(run.plans):
                path = out / ROLLOUTS / rollout_name(index, run.scenario_id)
                save_rollout(
                    path, run.scene, run.steps, run.scene.ego[run.steps], run.plans, run.raw, run.statuses,
                    _highway().HIGHWAY_VEHICLE, None, index, run.driven,
                )
            _finish(row, run.statuses, run.plan_seconds)
    except Exception as e:  # a failing scenario is recorded, the run goes on
        _fail(row, e, where)
    row["wall_s"] = time.perf_counter() - wall
    return row


def run_lockstep(
    indices: list[int], spec: PolicySpec, sources: list[ScenarioSource], out: Path, config: SimConfig,
    planner_cache: dict, run_config: RunConfig = RunConfig(), network_batch: int = 1,
) -> list[dict[str, Any]]:
    """The rows of `indices`, their log replays stepped together (`boxplan.eval.lockstep`); rows and
    rollouts as `run_one` makes them (network_batch 1: bit for bit; 0: one network call a step).
    A highway-env scenario runs on its own; when a step of the group raises, every scenario of the
    group runs again on its own, so that the error is one row's."""
    from boxplan.eval.lockstep import simulate_lockstep

    rows: dict[int, dict[str, Any]] = {}
    members: list[tuple[int, dict[str, Any], Scenario]] = []
    policies, runs = [], []
    params = run_vehicle(run_config, highway=False)
    wall = time.perf_counter()
    for index in indices:
        where = sources[index].where
        row = _new_row(index, spec, where)
        try:
            kind, item = sources[index]()
            if kind != "log":
                rows[index] = run_one(index, spec, ScenarioSource(where, lambda loaded=(kind, item): loaded), out, config, planner_cache, run_config)
                continue
            row["scenario_id"] = item.scenario_id
            check_sample_rate(item, config.dt)
            policy = make_policy(spec, item, planner_cache, run_config)
            runs.append(LogReplay(item, config, params))
            policies.append(policy)
            members.append((index, row, item))
        except Exception as e:  # this scenario's row; the group goes on
            _fail(row, e, where)
            row["wall_s"] = time.perf_counter() - wall
            rows[index] = row
    try:
        rollouts = simulate_lockstep(policies, runs, network_batch)
    except Exception:
        for index, _, _ in members:
            rows[index] = run_one(index, spec, sources[index], out, config, planner_cache, run_config)
        return [rows[i] for i in indices]
    for (index, row, log), rollout in zip(members, rollouts):
        try:
            _log_row(row, index, log, rollout, out, params)
        except Exception as e:
            _fail(row, e, sources[index].where)
        row["wall_s"] = (time.perf_counter() - wall) / max(len(members), 1)  # the group's, shared
        rows[index] = row
    return [rows[i] for i in indices]


def _highway_source(env: str, seed: int) -> ScenarioSource:
    return ScenarioSource(f"highway-env:{env} seed {seed}", lambda: ("highway", (env, seed)))


def _log_source(entry: ScenarioFile) -> ScenarioSource:
    return ScenarioSource(str(entry.path), lambda: ("log", entry.read()))


def scenario_sources(scenarios: str) -> list[ScenarioSource]:
    """One loader per scenario, in a deterministic order: the logs are listed, not read, so a broken
    file fails its own row, late. Raises ScenarioError (ValueError) for a source that holds no logs."""
    highway = parse_highway(scenarios)
    if highway is not None:
        from boxplan.scene.readers.highway import episode_seed

        return [_highway_source(highway.env, episode_seed(highway.seed, k)) for k in range(highway.episodes)]
    from boxplan.scene.readers import list_scenarios

    return [_log_source(entry) for entry in list_scenarios(scenarios)]


AGGREGATE_KEYS = (
    "score", "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
    "driving_direction_compliance", "ego_progress_along_expert_route", "time_to_collision_within_bound",
    "speed_limit_compliance", "ego_is_comfortable", "kinematic_feasibility", "crashed", "off_road", "progress_m",
    "plan_ms_mean",
)  # fmt: skip


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] == "ok"]
    summary: dict[str, Any] = {"scenarios": len(rows), "ok": len(ok), "failed": len(rows) - len(ok)}
    for key in AGGREGATE_KEYS:
        values = [r[key] for r in ok if r.get(key) is not None and not (isinstance(r[key], float) and math.isnan(r[key]))]
        if values:
            summary[key] = mean_score(np.asarray(values, dtype=np.float64)) if key == "score" else float(np.mean(values))
    return summary


def write_rows(out: Path, rows: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys and k != "traceback"]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(out / "results.csv", text.getvalue().encode())
    write_json_atomic(out / "results.json", rows)
    write_json_atomic(out / "summary.json", summary)


class RunFolderError(ValueError):
    """An out folder that holds something other than an earlier run of the same policy and source."""


def run_identity(spec: PolicySpec, scenarios: str) -> dict[str, Any]:
    """What makes a folder this run's own: the policy, the refine flag and the scenarios source."""
    return {"policy": spec.name, "refine": spec.refine, "scenarios": scenarios}


def _comparable(key: str, value: Any) -> Any:
    """Paths compared resolved (runs/x and ./runs/x are one checkpoint); the refine flag as a flag (run.json
    keeps the refiner's settings there, None without it); names as they are."""
    if key == "refine":
        return bool(value)
    if not isinstance(value, str) or value in BASELINES or value.startswith("highway-env:"):
        return value
    return str(Path(value).resolve())


def _written_name(name: str, written: Callable[[str], bool]) -> bool:
    """`written(name)`, or `name` is the temporary of such a file (write_bytes_atomic: .<name>.<x>.tmp)."""
    temporary = re.fullmatch(r"\.(.+)\.[^.]+\.tmp", name)
    return written(name) or (temporary is not None and written(temporary.group(1)))


def _strangers(out: Path) -> list[str]:
    """What in `out` a run did not write (names relative to `out`): a run writes its run.json, row files
    and rollouts/*.npz, each through a temporary."""
    top = [p for p in out.iterdir() if p.name != ROLLOUTS]
    found = [p.name for p in top if not (p.is_file() and _written_name(p.name, lambda n: n in (RUN_FILE, *ROW_FILES)))]
    rollouts = out / ROLLOUTS
    if rollouts.is_dir():
        found += [
            f"{ROLLOUTS}/{p.name}"
            for p in rollouts.iterdir()
            if not (p.is_file() and _written_name(p.name, lambda n: n.endswith(".npz")))
        ]
    elif rollouts.exists():
        found.append(ROLLOUTS)
    return sorted(found)


def _listing(names: list[str], limit: int = 6) -> str:
    """The first `limit` names, and how many more."""
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _earlier_run(out: Path) -> dict[str, Any] | None:
    """The folder's run.json, or None where it has none or one that is not a run description."""
    try:
        info = json.loads((out / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def _describe(run: dict[str, Any]) -> str:
    refine = "" if run.get("policy") in BASELINES else (" with the refiner" if run.get("refine") else " without the refiner")
    return f"{run.get('policy')!s}{refine} on {run.get('scenarios')!s}"


def prepare_out_folder(out: Path, identity: dict[str, Any]) -> None:
    """Make `out` ready for a run of `identity`: create it, or clear an earlier run of the same identity
    (its run.json, rows and rollouts; nothing else is touched). Raise RunFolderError, naming the folder
    and what is in it, for a file, for a folder of anything else, or for another run's folder."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out}: is a file, not a folder")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return
    earlier = _earlier_run(out)
    if earlier is None:
        raise RunFolderError(
            f"--out {out}: not empty and not a boxplan simulate run (no readable {RUN_FILE}; it holds "
            f"{_listing(sorted(p.name + ('/' if p.is_dir() else '') for p in out.iterdir()))}); "
            "pass a new or empty folder"
        )
    keys = [k for k in identity if not (k == "refine" and identity["policy"] in BASELINES)]  # no refiner there
    differs = [k for k in keys if _comparable(k, earlier.get(k)) != _comparable(k, identity[k])]
    if differs:
        raise RunFolderError(
            f"--out {out}: holds a run of {_describe(earlier)}, not of {_describe(identity)} "
            f"(differs in {', '.join(differs)}); pass another folder, or remove that one to replace it"
        )
    strangers = _strangers(out)
    if strangers:
        raise RunFolderError(
            f"--out {out}: an earlier run of {_describe(identity)}, but it also holds {_listing(strangers)}, "
            "which a rerun would not replace; move them away or pass another folder"
        )
    rollouts = list((out / ROLLOUTS).iterdir()) if (out / ROLLOUTS).is_dir() else []
    for path in [*rollouts, *out.iterdir()]:
        if path.is_file():  # all of them the earlier run's (_strangers found nothing else)
            path.unlink()


def run_record(spec: PolicySpec, scenarios: str, config: SimConfig, drives: dict[str, Any]) -> dict[str, Any]:
    """run.json: the run's identity, its simulation config and what it drove with."""
    return json.loads(json.dumps({**run_identity(spec, scenarios), "config": asdict(config), **drives}))


def _same_record(earlier: dict[str, Any], record: dict[str, Any]) -> list[str]:
    """The keys in which an earlier run.json differs from `record` (identity paths compared resolved)."""
    keys = sorted(set(earlier) | set(record))
    return [k for k in keys if _comparable(k, earlier.get(k)) != _comparable(k, record.get(k))]


def finished_rows(out: Path, record: dict[str, Any], sources: list[ScenarioSource]) -> dict[int, dict[str, Any]]:
    """For `--resume`: the ok rows of this very run (run.json equal to `record`: policy, source, config,
    vehicle, refiner settings and version) whose scenario is still at its index and whose rollout is
    there; every other rollout is removed. An empty or missing folder resumes nothing; a folder of
    anything else, or of another run, raises RunFolderError."""
    if not out.is_dir() or not any(out.iterdir()):
        return {}
    earlier = _earlier_run(out)
    if earlier is None:
        prepare_out_folder(out, {k: record[k] for k in ("policy", "refine", "scenarios")})  # raises
    differs = _same_record(earlier or {}, record)
    if differs:
        raise RunFolderError(
            f"--out {out}: --resume continues only the same run, but this folder's {RUN_FILE} differs in "
            f"{', '.join(differs)}; drop --resume to replace it, or pass another folder"
        )
    strangers = _strangers(out)
    if strangers:
        raise RunFolderError(f"--out {out}: an earlier run, but it also holds {_listing(strangers)}; move them away")
    try:
        saved = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        saved = []
    kept: dict[int, dict[str, Any]] = {}
    for row in saved if isinstance(saved, list) else []:
        index = row.get("index") if isinstance(row, dict) else None
        if not isinstance(index, int) or not 0 <= index < len(sources) or row.get("status") != "ok":
            continue
        rollout = out / ROLLOUTS / rollout_name(index, row.get("scenario_id", ""))
        if row.get("source") == sources[index].where and (rollout.is_file() or row.get("end_reason") is not None):
            kept[index] = row
    wanted = {rollout_name(i, r["scenario_id"]) for i, r in kept.items()}
    rollouts = out / ROLLOUTS
    for path in rollouts.iterdir() if rollouts.is_dir() else []:
        if path.name not in wanted:
            path.unlink()
    return kept


def run_simulations(
    spec: PolicySpec, scenarios: str, out: str | Path, config: SimConfig = SimConfig(), progress: bool = True,
    run_config: RunConfig = RunConfig(), workers: int = 1, resume: bool = False, task: Callable | None = None,
    lockstep: int = 1, network_batch: int = 1, ray: bool = False, ray_address: str | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run `spec` on every scenario of `scenarios`; write results to `out` as they come.

    run_config: the vehicle, limits and refiner settings (`--config`); run.json records them in full,
    with the package version.

    workers > 1: scenarios run in that many processes (`boxplan.eval.pool`), each on one torch thread;
    the rows, row files and rollouts are those of a serial run. resume: keep the finished (ok) rows of
    this same run in `out` (`finished_rows`) and run only the others. task: what a worker runs per
    scenario (`pool.run_index`; a module-level function, swapped by tests). lockstep K > 1 (in this
    process, or in each of the `workers`): K log replays at a time stepped together, their plans made
    in one `Planner.plan_batch` call a step (`run_lockstep`; network_batch 1 keeps the rows bit for bit those
    of a serial run, 0 puts each step's batch through the network in one call). ray: each scenario a
    Ray task (`boxplan.eval.ray_pool`) on the cluster at `ray_address`, or on a local cluster of
    `workers` CPUs (all of them with workers 1) when there is none; the rows and files again those of a
    serial run. Needs the [ray] extra (MissingExtra names its pip line).

    `out` is missing, empty, or an earlier run of the same policy, refine flag and source, which is
    replaced (see the module doc); anything else raises RunFolderError before a scenario runs. run.json
    is written first, so a folder left by an interrupted run is still known as this run's.
    """
    from tqdm import tqdm

    if lockstep > 1 and ray:
        raise ValueError("--lockstep runs in this process or in --workers processes: pass it without --ray")
    if ray:
        from boxplan.extras import require

        require("ray")  # before the out folder is touched
    out = Path(out)
    sources = scenario_sources(scenarios)
    identity = run_identity(spec, scenarios)
    params = run_vehicle(run_config, parse_highway(scenarios) is not None)  # a misplaced [vehicle]: refused here
    drives = run_config.record(params, refine=spec.is_planner and spec.refine)
    record = run_record(spec, scenarios, config, drives)
    done = finished_rows(out, record, sources) if resume else {}
    if not done:
        prepare_out_folder(out, identity)
    write_json_atomic(out / RUN_FILE, record)
    (out / ROLLOUTS).mkdir(exist_ok=True)
    rows = dict(done)
    bar = tqdm(total=len(sources), initial=len(done), desc=f"simulate {spec.name}", unit="scenario", disable=not progress)

    def on_row(row: dict[str, Any]) -> None:
        rows[row["index"]] = row
        summary = aggregate(list(rows.values()))
        write_rows(out, [rows[i] for i in sorted(rows)], summary)
        bar.update(1)
        bar.set_postfix(failed=summary["failed"], score=f"{summary.get('score', float('nan')):.3f}")

    todo = [i for i in range(len(sources)) if i not in done]
    if ray and todo:
        from boxplan.eval import pool, ray_pool

        ray_pool.run_ray(
            todo, scenarios, task or pool.run_index, (spec, out, config, run_config), [s.where for s in sources],
            policy_label(spec), on_row, address=ray_address, cpus=workers if workers > 1 else None,
        )
    elif workers > 1 and len(todo) > 1:
        from boxplan.eval import pool

        pool.run_parallel(
            todo, min(workers, len(todo)), scenarios, task or pool.run_index, (spec, out, config, run_config),
            [s.where for s in sources], policy_label(spec), on_row, lockstep, network_batch,
        )
    elif lockstep > 1:
        cache: dict = {}
        for group in range(0, len(todo), lockstep):
            for row in run_lockstep(todo[group : group + lockstep], spec, sources, out, config, cache, run_config, network_batch):
                on_row(row)
    else:
        cache = {}
        for i in todo:
            on_row(run_one(i, spec, sources[i], out, config, cache, run_config))
    bar.close()
    ordered = [rows[i] for i in sorted(rows)]
    summary = aggregate(ordered)
    summary.update({"policy": ordered[0]["policy"] if ordered else spec.name, "scenarios_source": scenarios, "reactive": config.reactive})
    write_rows(out, ordered, summary)
    return ordered, summary
