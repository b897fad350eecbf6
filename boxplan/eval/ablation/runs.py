"""One ablation run: train a variant with one seed, then evaluate it open loop and closed loop.

Run folder ``<out>/runs/<variant>/seed<k>/``::

    last.pt, epoch_*.pt, history.json   the training run (boxplan.model.train)
    run.json                            the train hash the checkpoints belong to
    closed_loop/                        results.csv / results.json / summary.json / rollouts; held-out
                                        logs are listed, then read one at a time, and a log that
                                        cannot be read fails only its own row. With [eval] refine =
                                        "both": closed_loop/raw/ and closed_loop/refined/, the same
                                        scenarios driven with raw and with refined plans
    metrics.json                        written last (atomically): the run is finished when it exists
                                        and its config hash is the run's

A run whose training is interrupted resumes from last.pt (when run.json's train hash is the run's);
checkpoints of another config are removed and the run trains from scratch.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from boxplan.eval.ablation.data import HIGHWAY_ID, ClosedLoopPlan
from boxplan.eval.ablation.grid import REFINED, EvalConfig
from boxplan.eval.open_loop import open_loop_eval
from boxplan.model.train import LAST, TrainConfig, split_indices, train
from boxplan.scene.cache import FeatureCache, write_json_atomic
from boxplan.scene.scenario import Scenario, ScenarioError

if TYPE_CHECKING:
    from boxplan.eval.runner import ScenarioSource

METRICS = "metrics.json"
RUN = "run.json"
CLOSED_LOOP = "closed_loop"
# Closed-loop summary entries that are counts or timings, not scores of the plan.
_NOT_SCORES = frozenset({"scenarios", "ok", "failed", "plan_ms_mean"})


@dataclass(frozen=True)
class RunTask:
    """Everything one run needs, picklable for a spawned worker process.

    train: the TrainConfig with this run's seed and the model matched to `features`
    (FeatureConfig.to_dict()); cache: the feature cache it trains on; train_hash: identity of the
    training (config, features, data); config_hash: train_hash plus the evaluation config.
    threads: torch threads in the worker (None: leave torch's default).
    """

    variant: str
    seed: int
    train: TrainConfig
    features: dict[str, Any]
    cache: Path
    run_dir: Path
    train_hash: str
    config_hash: str
    eval: EvalConfig
    closed_loop: ClosedLoopPlan
    progress: bool = False
    threads: int | None = None


def finished_record(task: RunTask) -> dict[str, Any] | None:
    """The run's metrics record when it is finished with this config, else None."""
    path = task.run_dir / METRICS
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    return record if isinstance(record, dict) and record.get("config_hash") == task.config_hash else None


def _finite(x: Any) -> Any:
    """JSON-safe: NaN and inf become None, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _val_scenario_ids(cache: FeatureCache, val_idx: np.ndarray) -> list[str]:
    ids = cache.scenario_ids
    order = dict.fromkeys(int(s) for s in cache.sample_keys()[val_idx, 0])
    return [ids[s] for s in order]


def _is_recording(scenario_id: str) -> bool:
    """A highway-env recording's id: such a scenario is in no log source."""
    return HIGHWAY_ID.match(scenario_id) is not None


def _not_found(scenario_id: str, unreadable: dict[str, str], log_sources: tuple[str, ...]) -> tuple[str, str]:
    """(where, error) of a held-out scenario that no readable log holds: the logs that could not be
    read (path -> error) are named, since one of them may be it."""
    if not unreadable:
        where = ", ".join(log_sources)
        return where, f"held-out scenario {scenario_id!r} is in none of the log sources {where}"
    where = next(iter(unreadable)) if len(unreadable) == 1 else ", ".join(log_sources)
    return where, f"held-out scenario {scenario_id!r} is in no readable log; unreadable: {'; '.join(unreadable.values())}"


def _read_wanted(log_sources: tuple[str, ...], wanted: list[str]) -> tuple[dict[str, Scenario], dict[str, str]]:
    """The wanted scenarios by id, and the logs that could not be read (path -> error): the logs are
    listed, then read one at a time until every wanted one is found. Raises ScenarioError for a source
    that holds no logs."""
    from boxplan.eval.runner import _error_text
    from boxplan.scene.readers import list_scenarios

    entries = [entry for source in log_sources for entry in list_scenarios(source)]
    found: dict[str, Scenario] = {}
    unreadable: dict[str, str] = {}
    for entry in entries:
        if len(found) == len(set(wanted)):
            break
        try:
            scenario = entry.read()
        except Exception as e:  # noted: it fails only a row whose scenario no other log holds
            unreadable[str(entry.path)] = _error_text(e, str(entry.path))
            continue
        if scenario.scenario_id in wanted:
            found.setdefault(scenario.scenario_id, scenario)
    return found, unreadable


def held_out_logs(log_sources: tuple[str, ...], wanted: list[str]) -> list[tuple[str, ScenarioSource]]:
    """(scenario id, source) for each id of `wanted`, in that order. A wanted scenario that no readable
    log holds gets a source that raises, naming the logs that could not be read, so a corrupt log fails
    only its own row."""
    from boxplan.eval.runner import ScenarioSource

    found, unreadable = _read_wanted(log_sources, wanted)
    out = []
    for scenario_id in wanted:
        if scenario_id in found:
            scenario = found[scenario_id]
            out.append((scenario_id, ScenarioSource(scenario.source, lambda s=scenario: ("log", s))))
            continue
        where, error = _not_found(scenario_id, unreadable, log_sources)

        def fail(error: str = error) -> tuple[str, Any]:
            raise ScenarioError(error)

        out.append((scenario_id, ScenarioSource(where, fail)))
    return out


def _closed_loop_runs(task: RunTask, cache: FeatureCache, val_idx: np.ndarray) -> list[tuple[str, str, Any]]:
    """(kind, scenario id, source) of every closed-loop scenario: the held-out highway-env episodes,
    then the first `closed_loop.scenarios` of the validation split's scenarios that are not highway-env
    recordings (a log that cannot be read fails only its own row)."""
    from boxplan.eval.runner import scenario_sources

    plan = task.closed_loop
    runs = [("highway", "", load) for spec in plan.highway for load in scenario_sources(spec)]
    if plan.log_sources:
        wanted = [i for i in _val_scenario_ids(cache, val_idx) if not _is_recording(i)][: plan.scenarios]
        runs += [("log", scenario_id, load) for scenario_id, load in held_out_logs(plan.log_sources, wanted)]
    return runs


def is_at_fault(row: dict[str, Any]) -> bool:
    """An at-fault collision in a finished row: nuPlan's on logs (collisions_at_fault > 0); highway-env
    attributes no fault, so there every ego crash counts as at fault (as bench/refiner_loop.py counts)."""
    if row.get("collisions_at_fault") is not None:
        return row["collisions_at_fault"] > 0
    return bool(row.get("crashed"))


def at_fault_share(rows: list[dict[str, Any]]) -> float | None:
    """Share of the finished rows with an at-fault collision (is_at_fault); None when none finished."""
    ok = [r for r in rows if r.get("status") == "ok"]
    return float(np.mean([is_at_fault(r) for r in ok])) if ok else None


def _drive(task: RunTask, runs: list[tuple[str, str, Any]], checkpoint: Path, refine: bool, out: Path) -> dict[str, Any]:
    """Drive every scenario of `runs` with the checkpoint's plans (refined or raw); rows under `out`."""
    from boxplan.eval.runner import PolicySpec, aggregate, run_one, write_rows
    from boxplan.eval.simulate import SimConfig

    if out.exists():
        shutil.rmtree(out)
    (out / "rollouts").mkdir(parents=True)
    spec = PolicySpec(str(checkpoint), refine=refine)
    config = SimConfig(duration_s=float(task.eval.duration_s), reactive=task.eval.reactive)
    planners: dict[str, dict] = {"highway": {}, "log": {}}  # vehicle parameters differ per kind
    rows = []
    for i, (kind, scenario_id, load) in enumerate(runs):
        row = run_one(i, spec, load, out, config, planners[kind])
        row["scenario_id"] = row["scenario_id"] or scenario_id  # a log not read: the id it stood for
        rows.append(row)
    summary = aggregate(rows)
    share = at_fault_share(rows)
    if share is not None:
        summary["at_fault"] = share
    write_rows(out, rows, summary)
    return summary


def closed_loop_eval(task: RunTask, cache: FeatureCache, val_idx: np.ndarray, checkpoint: Path) -> dict[str, Any]:
    """Drive the checkpoint on the task's held-out highway-env episodes and validation logs, once per
    drive mode of eval.modes (refined, raw or both), on the same scenarios each time.

    One mode: its summary, rows under closed_loop/. Both: {"raw": summary, "refined": summary}, rows
    under closed_loop/raw/ and closed_loop/refined/."""
    runs = _closed_loop_runs(task, cache, val_idx)
    modes = task.eval.modes
    root = task.run_dir / CLOSED_LOOP
    if len(modes) == 1:
        return _drive(task, runs, checkpoint, modes[0] == REFINED, root)
    if root.exists():
        shutil.rmtree(root)
    return {mode: _drive(task, runs, checkpoint, mode == REFINED, root / mode) for mode in modes}


def closed_loop_metrics(summary: dict[str, Any], modes: tuple[str, ...]) -> dict[str, float]:
    """The metrics record's closed-loop entries: cl_<key> (one mode) or cl_<key>@<mode> (both), with
    cl_failed counting failed scenario runs (over both modes)."""
    per_mode = {modes[0]: summary} if len(modes) == 1 else {m: summary.get(m, {}) for m in modes}
    out: dict[str, float] = {}
    failed = 0.0
    for mode, part in per_mode.items():
        suffix = "" if len(modes) == 1 else f"@{mode}"
        for key, value in part.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in _NOT_SCORES:
                out[f"cl_{key}{suffix}"] = float(value)
        failed += float(part.get("failed", 0))
    out["cl_failed"] = failed
    return out


def _train(task: RunTask, cache: FeatureCache):
    """Train, resuming last.pt when it belongs to this train hash; anything else there is removed."""
    run_dir = task.run_dir
    marker = run_dir / RUN
    try:
        same = json.loads(marker.read_text()).get("train_hash") == task.train_hash
    except (OSError, ValueError, AttributeError):  # absent, unreadable or not a dict: start afresh
        same = False
    resume = same and (run_dir / LAST).is_file()
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, {"variant": task.variant, "seed": task.seed, "train_hash": task.train_hash})
    return train(task.train, cache, run_dir, resume=resume, progress=task.progress, features=task.features)


def run_task(task: RunTask) -> dict[str, Any]:
    """Train and evaluate one (variant, seed); writes and returns its metrics record."""
    if task.threads is not None:
        torch.set_num_threads(task.threads)
    cache = FeatureCache(task.cache)
    start = time.perf_counter()
    result = _train(task, cache)
    trained = time.perf_counter()
    _, val_idx = split_indices(cache, task.train.val_fraction, task.train.seed)
    ol = open_loop_eval(result.model, cache, val_idx, task.eval.batch_size, task.train.dt)
    evaluated = time.perf_counter()
    drives = task.closed_loop.highway or task.closed_loop.log_sources
    cl = closed_loop_eval(task, cache, val_idx, result.checkpoint) if drives else {}
    metrics = {k: v for k, v in ol.items() if k not in ("ol_frames", "ol_scenarios")}
    if cl:
        metrics.update(closed_loop_metrics(cl, task.eval.modes))
    last = result.history[-1] if result.history else {}
    record = {
        "variant": task.variant,
        "seed": task.seed,
        "config_hash": task.config_hash,
        "train_hash": task.train_hash,
        "metrics": metrics,
        "open_loop": {"frames": int(ol["ol_frames"]), "scenarios": int(ol["ol_scenarios"]), "val_samples": len(val_idx)},
        "closed_loop": cl,
        "train": {
            "epochs": len(result.history),
            "last_epoch": {k: v for k, v in last.items() if isinstance(v, float)},
        },
        "seconds": {
            "train": trained - start,
            "open_loop": evaluated - trained,
            "closed_loop": time.perf_counter() - evaluated,
        },
        "config": {"train": task.train.to_dict(), "features": task.features, "eval": asdict(task.eval)},
    }
    record = _finite(record)
    write_json_atomic(task.run_dir / METRICS, record)
    return record


__all__ = ["METRICS", "RunTask", "at_fault_share", "closed_loop_eval", "is_at_fault", "closed_loop_metrics", "finished_record", "held_out_logs", "run_task"]
