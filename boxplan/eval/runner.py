"""`boxplan simulate`: closed-loop runs of one policy over many scenarios, each recorded on its own.

Output folder::

    results.csv, results.json   one row per scenario (status ok | failed, scores, counts, timings)
    summary.json                the aggregate printed at the end
    rollouts/<n>.npz            what the report draws: ego track, tracked and raw plans, expert, agents, map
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.eval.highway import HIGHWAY_VEHICLE, HighwayRun, run_highway
from boxplan.eval.metrics import MetricMap, evaluate_closed_loop, mean_score
from boxplan.eval.policies import ConstantVelocityPolicy, ExpertPolicy, IDMPolicy, PlannerPolicy, Policy
from boxplan.eval.simulate import Rollout, SimConfig, simulate
from boxplan.kinematics import VehicleParams
from boxplan.scene.cache import write_bytes_atomic, write_json_atomic
from boxplan.scene.readers.highway import episode_seed
from boxplan.scene.scenario import MapType, Scenario
from boxplan.scene.sources import parse_highway

BASELINES = ("expert", "constant-velocity", "idm")


@dataclass(frozen=True)
class PolicySpec:
    """`expert`, `constant-velocity`, `idm`, or a checkpoint path (the planner; `refine` adds the QP)."""

    name: str
    refine: bool = True

    @property
    def is_planner(self) -> bool:
        return self.name not in BASELINES


def make_policy(spec: PolicySpec, log: Scenario | None, planner_cache: dict) -> Policy | None:
    """The policy for one scenario (`log` None in highway-env, where `expert` is highway-env's own)."""
    if spec.name == "expert":
        return ExpertPolicy(log) if log is not None else None
    if spec.name == "constant-velocity":
        return ConstantVelocityPolicy()
    if spec.name == "idm":
        return IDMPolicy()
    if "planner" not in planner_cache:
        from boxplan.planner import Planner
        from boxplan.refine import QPRefiner

        params = HIGHWAY_VEHICLE if log is None else VehicleParams()
        refiner = QPRefiner(params=params) if spec.refine else None
        planner_cache["planner"] = Planner.from_checkpoint(spec.name, refiner=refiner, params=params)
    return PlannerPolicy(planner_cache["planner"])


def _metric_map(scenario: Scenario) -> MetricMap:
    return MetricMap.from_scenario(scenario)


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
        _metric_map(log),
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
        row["ego_is_comfortable"] = float(ego_is_comfortable(ego[:, :3], run.scene.dt, params=HIGHWAY_VEHICLE).score.reshape(-1)[0])
        row["kinematic_feasibility"] = float(
            kinematic_feasibility(ego[:, :3], run.scene.dt, params=HIGHWAY_VEHICLE).score.reshape(-1)[0]
        )
    return row


def save_rollout(
    path: Path, log: Scenario, steps: np.ndarray, ego: np.ndarray, plans: np.ndarray, raw: np.ndarray,
    statuses: list[str], params: VehicleParams, expert: Scenario | None,
) -> None:
    """Everything the report draws for one run, as plain arrays (no pickles).

    steps [S]: scene steps of the run; ego [S, 5] the driven ego; plans / raw [S-1, T, 3] world-frame plans
    (tracked / before refinement); expert_track [L, 5] with expert_valid [L]: the logged ego over the whole
    log (has_expert False in highway-env, where nobody logged one); agents [N, S, 5] over the run's steps.
    """
    lanes = [f.polyline for f in log.map_features if f.type in (MapType.LANE, MapType.ROAD_EDGE, MapType.ROAD_LINE, MapType.LANE_BOUNDARY)]
    lane_points = np.concatenate(lanes) if lanes else np.zeros((0, 2))
    lane_splits = np.cumsum([len(x) for x in lanes])[:-1] if lanes else np.zeros(0, dtype=np.int64)
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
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
    )
    write_bytes_atomic(path, buffer.getvalue())


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:80]


def _status_counts(statuses: list[str]) -> str:
    return ";".join(f"{k}={v}" for k, v in sorted(Counter(statuses).items()))


def run_one(index: int, spec: PolicySpec, scenario_source: Callable[[], tuple[str, Any]], out: Path, config: SimConfig, planner_cache: dict) -> dict[str, Any]:
    """One scenario; any exception becomes a failed row, never an aborted run."""
    row: dict[str, Any] = {"index": index, "scenario_id": "", "policy": spec.name if not spec.is_planner else ("planner" if spec.refine else "planner-raw")}
    wall = time.perf_counter()
    try:
        kind, item = scenario_source()
        if kind == "log":
            log: Scenario = item
            row["scenario_id"] = log.scenario_id
            policy = make_policy(spec, log, planner_cache)
            params = VehicleParams()
            rollout = simulate(log, policy, config, params)
            row.update(log_replay_row(log, rollout, params))
            row["steps"] = len(rollout.steps) - 1
            plans, raw, statuses, seconds = rollout.plans, rollout.raw, rollout.statuses, rollout.plan_seconds
            save_rollout(out / "rollouts" / f"{index:04d}_{_safe_name(log.scenario_id)}.npz", rollout.scene, rollout.steps, rollout.ego, plans, raw, statuses, params, log)
        else:
            env, seed = item
            policy = make_policy(spec, None, planner_cache)
            run = run_highway(env, policy, seed, config.duration_s)
            row["scenario_id"] = run.scenario_id
            row.update(highway_row(run))
            row["steps"] = len(run.steps) - 1
            plans, raw, statuses, seconds = run.plans, run.raw, run.statuses, run.plan_seconds
            if len(plans):
                name = f"{index:04d}_{_safe_name(run.scenario_id)}.npz"
                save_rollout(out / "rollouts" / name, run.scene, run.steps, run.scene.ego[run.steps], plans, raw, statuses, HIGHWAY_VEHICLE, None)
        row["plan_status"] = _status_counts(statuses)
        row["plan_ms_mean"] = float(np.mean(seconds) * 1e3) if len(seconds) else None
        row["status"] = "ok"
    except Exception as e:  # a failing scenario is recorded, the run goes on
        row["status"] = "failed"
        row["error"] = f"{type(e).__name__}: {e}"
        row["traceback"] = traceback.format_exc(limit=6)
    row["wall_s"] = time.perf_counter() - wall
    return row


def scenario_sources(scenarios: str) -> list[Callable[[], tuple[str, Any]]]:
    """One zero-argument loader per scenario (so a broken file fails its own row, late)."""
    highway = parse_highway(scenarios)
    if highway is not None:
        return [
            (lambda k=k: ("highway", (highway.env, episode_seed(highway.seed, k))))
            for k in range(highway.episodes)
        ]
    from boxplan.scene.readers import read_scenarios

    logs = read_scenarios(scenarios)
    return [(lambda log=log: ("log", log)) for log in logs]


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


def run_simulations(
    spec: PolicySpec, scenarios: str, out: str | Path, config: SimConfig = SimConfig(), progress: bool = True
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run `spec` on every scenario of `scenarios`; write results to `out` as they come."""
    from tqdm import tqdm

    out = Path(out)
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    sources = scenario_sources(scenarios)
    rows: list[dict[str, Any]] = []
    cache: dict = {}
    bar = tqdm(sources, desc=f"simulate {spec.name}", unit="scenario", disable=not progress)
    for i, source in enumerate(bar):
        rows.append(run_one(i, spec, source, out, config, cache))
        summary = aggregate(rows)
        write_rows(out, rows, summary)
        bar.set_postfix(failed=summary["failed"], score=f"{summary.get('score', float('nan')):.3f}")
    summary = aggregate(rows)
    summary.update({"policy": rows[0]["policy"] if rows else spec.name, "scenarios_source": scenarios, "reactive": config.reactive})
    write_rows(out, rows, summary)
    (out / "run.json").write_text(json.dumps({"policy": spec.name, "refine": spec.refine, "scenarios": scenarios}))
    return rows, summary
