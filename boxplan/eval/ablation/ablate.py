"""`boxplan ablate`: train every variant of a grid with several seeds, evaluate each open loop and closed
loop on the held-out split, and tabulate mean +- 95% interval with the differences from the baseline.

Output folder::

    caches/<hash>/             feature caches rebuilt for variants whose features differ from --data's
    runs/<variant>/seed<k>/    one training run each, with its metrics.json (see runs.py)
    ablation.md .csv .json .html
"""

from __future__ import annotations

import multiprocessing
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from boxplan.eval.ablation.data import ClosedLoopPlan, closed_loop_plan, digest, source_specs, variant_cache
from boxplan.eval.ablation.grid import AblationGrid, GridError, Variant, load_grid, merge_features
from boxplan.eval.ablation.runs import RunTask, finished_record, run_task
from boxplan.eval.ablation.table import AblationTable, build_table, interval_text, metric_label, write_table
from boxplan.model.train import RESUME_MAY_DIFFER, TrainConfig
from boxplan.scene.cache import FeatureCache
from boxplan.scene.features import FeatureConfig


@dataclass
class AblationResult:
    """What `ablate` did. trained: (variant, seed) of the runs trained and evaluated by this call
    (the others were finished already); failed: (variant, seed) -> error text."""

    table: AblationTable
    paths: dict[str, Path]
    trained: list[tuple[str, int]] = field(default_factory=list)
    reused: list[tuple[str, int]] = field(default_factory=list)
    failed: dict[tuple[str, int], str] = field(default_factory=dict)


def _positive_int(value: Any, name: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def _train_identity(config: TrainConfig) -> dict[str, Any]:
    """The TrainConfig as hashed: without the fields that do not change what is computed."""
    d = config.to_dict()
    d["train"] = {k: v for k, v in d["train"].items() if f"train.{k}" not in RESUME_MAY_DIFFER}
    return d


def _matched_config(variant: Variant, features: FeatureConfig, where: str) -> TrainConfig:
    """The variant's TrainConfig with the model's agent inputs set from `features` (as `boxplan train`
    does), refused when the horizon or step does not fit the features."""
    model = replace(variant.train.model, agent_repr=features.agent_repr, agent_features=features.agent_features,
                    map_features=features.map_features)
    here = f"{where} variant {variant.name!r}"
    if model.horizon != features.sample.future_steps:
        raise GridError(
            f"{here}: model.horizon is {model.horizon} but its features have {features.sample.future_steps} "
            f"future steps; set model.horizon = {features.sample.future_steps} (or features.sample.future_steps)"
        )
    if abs(variant.train.dt - features.sample.dt) > 1e-9:
        raise GridError(f"{here}: train.dt is {variant.train.dt} s but its features step {features.sample.dt} s")
    return replace(variant.train, model=model)


def _check_log_sources(plan: ClosedLoopPlan) -> None:
    missing = [s for s in plan.log_sources if not Path(s).exists()]
    if missing:
        raise FileNotFoundError(
            f"the cache's log source(s) {missing} no longer exist: the closed loop replays their validation "
            "scenarios; name where they are now in the grid's [data] sources (or set [eval] closed_loop_scenarios = 0)"
        )


def plan_runs(
    grid: AblationGrid, cache: FeatureCache, seeds: int, out: Path, jobs: int, progress: bool
) -> list[RunTask]:
    """Every (variant, seed) as a RunTask, building the caches of variants with other features first."""
    specs = source_specs(cache.manifest, grid.data)
    plan = closed_loop_plan(specs, grid.eval.closed_loop_scenarios, grid.eval.seed_offset)
    _check_log_sources(plan)
    # What the runs train on: the same scenarios and samples (a rebuilt variant cache is checked to match)
    data_id = digest({"scenario_ids": cache.scenario_ids, "samples": len(cache),
                      "features": cache.manifest.get("feature_config")})  # fmt: skip
    caches: dict[str, Path] = {}
    tasks = []
    for variant in grid.variants:
        where = f"{grid.where} variant {variant.name!r} features"
        features = merge_features(cache.config, variant.features, where=where)
        key = digest(features.to_dict())
        if key not in caches:
            caches[key] = variant_cache(cache, features, out / "caches", grid.data, progress)
        base = _matched_config(variant, features, grid.where)
        for seed in range(seeds):
            config = replace(base, seed=seed)
            train_hash = digest({"train": _train_identity(config), "features": features.to_dict(), "data": data_id})
            config_hash = digest({"train_hash": train_hash, "eval": asdict(grid.eval), "closed_loop": asdict(plan)})
            tasks.append(RunTask(
                variant=variant.name, seed=seed, train=config, features=features.to_dict(), cache=caches[key],
                run_dir=out / "runs" / variant.name / f"seed{seed}", train_hash=train_hash,
                config_hash=config_hash, eval=grid.eval, closed_loop=plan,
                progress=progress and jobs == 1, threads=1 if jobs > 1 else None,
            ))  # fmt: skip
    return tasks


def _error_text(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def run_in_worker(task: RunTask) -> dict[str, Any]:
    """`run_task` in a worker process of its own (--jobs, --ray): on numba's work-queue threading
    layer, as simulate's workers (`boxplan.eval.pool.workqueue_numba`)."""
    from boxplan.eval.pool import workqueue_numba

    workqueue_numba()
    return run_task(task)


def execute_ray(
    tasks: list[RunTask], address: str | None, cpus: int | None, on_done: Callable[[RunTask, dict | None, str | None], None]
) -> None:
    """Run `tasks` as Ray tasks (one CPU each, never retried) on the cluster at `address`, or on a local
    one of `cpus` CPUs; on_done as each ends (`ray.wait`), a run whose task raised or whose worker died
    with its error. Each run writes its own folder, so the out folder (and the caches) must be at the
    same path on every node: one machine, or a shared file system."""
    from boxplan.eval.ray_pool import connected

    with connected(address, cpus) as ray:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_in_worker)
        # one torch thread and no progress bar in a worker, as with --jobs
        pending = {remote.remote(replace(task, threads=1, progress=False)): task for task in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    record, error = ray.get(ref), None
                except ray.exceptions.RayError as e:  # the run's exception (RayTaskError), or a lost worker
                    cause = getattr(e, "cause", None)
                    record, error = None, _error_text(cause if isinstance(cause, BaseException) else e)
                on_done(task, record, error)


def execute(
    tasks: list[RunTask], jobs: int, progress: bool, on_done: Callable[[RunTask, dict | None, str | None], None],
    ray: bool = False, ray_address: str | None = None,
) -> None:
    """Run `tasks` (in this process with jobs 1, else in up to `jobs` spawned processes; with `ray` as
    Ray tasks, `execute_ray`), calling on_done(task, record, error) as each ends; a failing run never
    stops the others."""
    if ray and tasks:
        execute_ray(tasks, ray_address, jobs if jobs > 1 else None, on_done)
        return
    if jobs == 1 or len(tasks) <= 1:
        for task in tasks:
            try:
                on_done(task, run_task(task), None)
            except Exception as e:  # recorded; the next run goes on
                if progress:
                    tqdm.write(traceback.format_exc(limit=8))
                on_done(task, None, _error_text(e))
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=context) as pool:
        futures = {pool.submit(run_in_worker, task): task for task in tasks}
        for future in as_completed(futures):
            try:
                record, error = future.result(), None
            except Exception as e:  # a run's exception, or a worker that died
                record, error = None, _error_text(e)
            on_done(futures[future], record, error)


def ablate(
    grid: str | Path, data: str | Path, seeds: int, out: str | Path, jobs: int = 1, progress: bool = True,
    ray: bool = False, ray_address: str | None = None,
) -> AblationResult:
    """Train and evaluate every variant of `grid` with seeds 0..seeds-1 on the cache `data`, write the
    table under `out`; finished runs (metrics.json with the same config hash) are not run again.
    ray: every (variant, seed) a Ray task (`execute_ray`) on the cluster at `ray_address`, or on a local
    one of `jobs` CPUs (all of them with jobs 1); needs the [ray] extra."""
    seeds, jobs = _positive_int(seeds, "seeds"), _positive_int(jobs, "jobs")
    if ray:
        from boxplan.extras import require

        require("ray")  # before any cache is built
    spec = load_grid(grid)
    cache = FeatureCache(data)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan_runs(spec, cache, seeds, out, jobs, progress)
    records: dict[tuple[str, int], dict[str, Any]] = {}
    trained: list[tuple[str, int]] = []
    reused: list[tuple[str, int]] = []
    failed: dict[tuple[str, int], str] = {}
    todo = []
    for task in tasks:
        done = finished_record(task)
        if done is None:
            todo.append(task)
        else:
            records[(task.variant, task.seed)] = done
            reused.append((task.variant, task.seed))
    bar = tqdm(total=len(tasks), initial=len(reused), desc="ablate", unit="run", disable=not progress)

    def on_done(task: RunTask, record: dict | None, error: str | None) -> None:
        key = (task.variant, task.seed)
        if record is not None:
            records[key] = record
            trained.append(key)
        else:
            failed[key] = error or "unknown error"
            tqdm.write(f"ablate: {task.variant} seed {task.seed} failed: {error}")
        bar.update(1)
        bar.set_postfix(failed=len(failed), refresh=False)

    try:
        execute(todo, jobs, progress, on_done, ray, ray_address)
    finally:
        bar.close()
    failures = [{"variant": v, "seed": s, "error": e} for (v, s), e in sorted(failed.items())]
    table = build_table([v.name for v in spec.variants], spec.baseline.name, list(range(seeds)), records, failures)
    return AblationResult(table, write_table(table, out), trained, reused, failed)


def ablate_command(
    grid: Path, data: Path, seeds: int, out: Path, jobs: int, progress: bool = True, ray: bool = False,
    ray_address: str | None = None,
) -> int:
    """`boxplan ablate --grid <toml> --data <cache dir> --seeds N --out <dir> [--jobs N] [--ray [ADDRESS]]`:
    0 when every run finished, 1 when some failed (the table holds the others)."""
    result = ablate(grid, data, seeds, out, jobs, progress, ray, ray_address)
    table = result.table
    print(
        f"ablate: {len(table.variants)} variants × {seeds} seed(s): {len(result.trained)} run now, "
        f"{len(result.reused)} already finished, {len(result.failed)} failed; baseline {table.baseline}"
    )
    marked = table.marked()
    if seeds < 2:
        print("  one seed: no intervals, no differences marked")
    elif not marked:
        print("  no difference from the baseline has a 95% interval that excludes zero")
    for v, m, c in marked:
        print(f"  * {v}: {metric_label(m)} {interval_text(c.diff, signed=True)}")
    for (v, s), e in sorted(result.failed.items()):
        print(f"  failed: {v} seed {s}: {e}")
    for kind in ("md", "csv", "html"):
        print(f"{kind}: {result.paths[kind]}")
    return 1 if result.failed else 0


__all__ = ["AblationResult", "ablate", "ablate_command", "execute", "execute_ray", "plan_runs"]
