"""`boxplan simulate --workers N`: scenarios run in worker processes on this machine.

Each worker lists the scenarios itself (the listing is deterministic, so index i is the same scenario
everywhere) and runs `run_one` on the indices it is handed, writing its own rollout file; the rows come
back to the parent, which writes the row files in index order, so the outputs are those of a serial run.
A worker runs torch on one thread and numba on its work-queue layer (`one_core_process`): N workers
share N cores.

At most N scenarios are in flight, so when a worker dies (a segfault, os._exit) and the pool breaks,
the one that killed it is among those N. Each of them is then run again alone, in a pool of its own: the
one that dies again gets a failed row, the others their real rows, and the rest of the run goes on in a
fresh pool. With `--lockstep K` a task is a group of K scenarios stepped together in its worker
(`run_group`): at most N groups are in flight, and after a death each scenario of them runs again alone.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from boxplan.eval.run_config import RunConfig
from boxplan.eval.simulate import SimConfig

Task = Callable[[int, Any, Path, SimConfig, RunConfig], dict[str, Any]]
"""What a worker runs for one scenario index: (index, spec, out, config, run_config) -> row. A
module-level function, so that it can be sent to a worker."""

_WORKER: dict[str, Any] = {}
"""Per worker process: its scenario listing and its planner cache (one planner per process)."""


def workqueue_numba() -> None:
    """numba's work-queue threading layer for the network's compiled GNN tail in this process.
    numba's default, OpenMP, keeps a thread of its own spinning after every parallel call, and the
    torch ops beside it then run many times slower (a [21, 128] sin took 15 ms instead of 5 us on 2
    cores). The layer is chosen at numba's first parallel call, so this must run before the first
    plan (later it changes nothing). It sets the process's environment (numba re-reads its config
    when the environment changes): call it only from a command or a worker process, never on import."""
    import os

    import numba

    os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
    numba.config.THREADING_LAYER = "workqueue"


def one_core_process() -> None:
    """A worker process planning on one core: one torch thread (more only contend for the same
    cores) and numba's work-queue layer (`workqueue_numba`)."""
    import torch

    torch.set_num_threads(1)
    workqueue_numba()


def init_worker(scenarios: str) -> None:
    from boxplan.eval.runner import scenario_sources

    one_core_process()
    _WORKER["scenarios"] = scenarios
    _WORKER["sources"] = scenario_sources(scenarios)
    _WORKER["cache"] = {}


def ensure_worker(scenarios: str) -> None:
    """`init_worker` once per process and scenarios source (a Ray worker process runs many tasks)."""
    if _WORKER.get("scenarios") != scenarios:
        init_worker(scenarios)


def run_index(index: int, spec: Any, out: Path, config: SimConfig, run_config: RunConfig) -> dict[str, Any]:
    """The row of scenario `index`, run in this worker (`init_worker` ran first)."""
    from boxplan.eval.runner import run_one

    return run_one(index, spec, _WORKER["sources"][index], out, config, _WORKER["cache"], run_config)


PRELOAD = ("boxplan.planner", "boxplan.eval.runner", "torch._dynamo")
"""What the fork server imports once before it forks workers: torch and the planner's stack (and
torch._dynamo, which torch imports on the network's first build), seconds of CPU that each worker
would otherwise spend importing them again."""


def _context() -> multiprocessing.context.BaseContext:
    # Never fork this process: it may hold torch's thread pools and open files. The fork server is a
    # fresh process that has only imported modules (no torch op has run, so no thread pool exists).
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))  # takes effect when the server starts (once a process)
    return context


def _pool(workers: int, scenarios: str) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(workers, mp_context=_context(), initializer=init_worker, initargs=(scenarios,))


def failed_row(index: int, policy: str, where: str, error: str, wall: float) -> dict[str, Any]:
    """The failed row of a scenario that ended without a row of its own; `error` says why, `wall` is
    the perf_counter when it started."""
    return {
        "index": index, "scenario_id": "", "source": where, "policy": policy, "status": "failed",
        "error": error, "wall_s": time.perf_counter() - wall,
    }  # fmt: skip


def died_row(index: int, policy: str, where: str, wall: float) -> dict[str, Any]:
    """The failed row of a scenario whose worker process died while running it."""
    running = where or f"scenario {index}"
    return failed_row(index, policy, where, f"BrokenProcessPool: the worker process running {running} died (run alone, it died again)", wall)


def run_group(
    indices: list[int], spec: Any, out: Path, config: SimConfig, run_config: RunConfig, network_batch: int
) -> list[dict[str, Any]]:
    """The rows of `indices`, their log replays stepped together in this worker (`runner.run_lockstep`)."""
    from boxplan.eval.runner import run_lockstep

    sources, cache = _WORKER["sources"], _WORKER["cache"]
    return run_lockstep(indices, spec, sources, out, config, cache, run_config, network_batch)


Unit = tuple[int, ...]
"""What one pool task runs: one scenario index, or a lockstep group of them."""


def _run_pool(
    units: Iterator[Unit], workers: int, scenarios: str, submit: Callable[[ProcessPoolExecutor, Unit], Future],
    on_row: Callable[[dict], None],
) -> list[int]:
    """Run `units` on a pool of `workers`, at most `workers` in flight, handing each row to `on_row`.
    Returns the indices that were in flight when the pool broke (empty when it never did)."""
    in_flight: dict[Future, Unit] = {}
    suspects: list[int] = []
    with _pool(workers, scenarios) as pool:
        try:
            while True:
                while len(in_flight) < workers and (unit := next(units, None)) is not None:
                    in_flight[submit(pool, unit)] = unit
                if not in_flight:
                    return []
                done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for future in done:
                    unit = in_flight.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        suspects.extend(unit)
                        continue
                    for row in result if isinstance(result, list) else [result]:
                        on_row(row)
                if suspects:
                    return sorted(suspects + [i for unit in in_flight.values() for i in unit])
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def run_parallel(
    indices: list[int], workers: int, scenarios: str, task: Task, args: tuple, sources_where: list[str],
    policy: str, on_row: Callable[[dict], None], lockstep: int = 1, network_batch: int = 1,
) -> None:
    """Run every index of `indices` in worker processes, one at a time or (lockstep K > 1) in groups of
    K stepped together (`run_group`); a scenario whose worker dies gets a failed row."""

    def submit(pool: ProcessPoolExecutor, unit: Unit) -> Future:
        if len(unit) == 1:
            return pool.submit(task, unit[0], *args)
        return pool.submit(run_group, list(unit), *args, network_batch)

    remaining = iter([tuple(indices[i : i + lockstep]) for i in range(0, len(indices), lockstep)])
    while True:
        suspects = _run_pool(remaining, workers, scenarios, submit, on_row)
        if not suspects:
            return
        for index in suspects:  # alone, so that a death is this scenario's own
            wall = time.perf_counter()
            if _run_pool(iter([(index,)]), 1, scenarios, submit, on_row):
                on_row(died_row(index, policy, sources_where[index], wall))
