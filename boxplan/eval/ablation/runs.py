"""One ablation run: train a variant with one seed, then evaluate it open loop and closed loop.

Run folder ``<out>/runs/<variant>/seed<k>/``::

    last.pt, epoch_*.pt, history.json   the training run (boxplan.model.train)
    run.json                            the train hash the checkpoints belong to
    closed_loop/                        results.csv / results.json / summary.json / rollouts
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
from typing import Any

import numpy as np
import torch

from boxplan.eval.ablation.data import ClosedLoopPlan
from boxplan.eval.ablation.grid import EvalConfig
from boxplan.eval.open_loop import open_loop_eval
from boxplan.model.train import LAST, TrainConfig, split_indices, train
from boxplan.scene.cache import FeatureCache, write_json_atomic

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


def closed_loop_eval(task: RunTask, cache: FeatureCache, val_idx: np.ndarray, checkpoint: Path) -> dict[str, Any]:
    """Drive the checkpoint (with the refiner unless eval.refine is off) on the task's held-out
    highway-env episodes and on its validation split's logs; write results under closed_loop/."""
    from boxplan.eval.runner import PolicySpec, aggregate, run_one, scenario_sources, write_rows
    from boxplan.eval.simulate import SimConfig

    plan = task.closed_loop
    loaders = [("highway", load) for spec in plan.highway for load in scenario_sources(spec)]
    if plan.log_sources:
        from boxplan.scene.readers import read_scenarios

        wanted = _val_scenario_ids(cache, val_idx)[: plan.scenarios]
        found = {s.scenario_id: s for src in plan.log_sources for s in read_scenarios(src) if s.scenario_id in wanted}
        loaders += [("log", lambda s=found[i]: ("log", s)) for i in wanted if i in found]
    out = task.run_dir / CLOSED_LOOP
    if out.exists():
        shutil.rmtree(out)
    (out / "rollouts").mkdir(parents=True)
    spec = PolicySpec(str(checkpoint), refine=task.eval.refine)
    config = SimConfig(duration_s=float(task.eval.duration_s), reactive=task.eval.reactive)
    planners: dict[str, dict] = {"highway": {}, "log": {}}  # vehicle parameters differ per kind
    rows = [run_one(i, spec, load, out, config, planners[kind]) for i, (kind, load) in enumerate(loaders)]
    summary = aggregate(rows)
    write_rows(out, rows, summary)
    return summary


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
    for key, value in cl.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in _NOT_SCORES:
            metrics[f"cl_{key}"] = float(value)
    if cl:
        metrics["cl_failed"] = float(cl.get("failed", 0))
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


__all__ = ["METRICS", "RunTask", "closed_loop_eval", "finished_record", "run_task"]
