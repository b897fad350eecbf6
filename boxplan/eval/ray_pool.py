"""`boxplan simulate --ray [ADDRESS]`: scenarios as Ray tasks, on a cluster or on this machine.

Each scenario index is one Ray task (one CPU, never retried). The task lists the scenarios itself, once
per worker process (the listing is deterministic, so index i is the same scenario on every node), runs
`run_one` into a scratch folder and hands back the row with the bytes of its rollout file; the driver
writes every file of the out folder, so the workers need no shared out folder, only the scenarios at
the same path (and boxplan installed). The driver takes the rows as they finish (`ray.wait`) and the
row files are written in index order, so the outputs are those of a serial run. A task whose worker
process dies (a segfault, os._exit, the node lost) fails its own row; Ray runs the others on.

Without an address, a local cluster of `cpus` CPUs is started for the run and shut down after it; in
a process already connected to Ray (`ray.init` called before) that connection is used and kept.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from boxplan.eval import pool
from boxplan.extras import require
from boxplan.scene.cache import write_bytes_atomic

ROLLOUTS = "rollouts"  # runner.ROLLOUTS (runner imports this module lazily, not the other way)


@contextmanager
def connected(address: str | None, cpus: int | None) -> Iterator[Any]:
    """The `ray` module, connected to the cluster at `address` ("auto": the one this machine's `ray
    start` runs), or to a local cluster of `cpus` CPUs (None: all) started here. A connection made
    here is shut down after the block; one made before it is left as it was. Raises MissingExtra
    without the [ray] extra."""
    require("ray")
    import ray

    if ray.is_initialized():
        yield ray
        return
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def scenario_task(task: pool.Task, index: int, scenarios: str, args: tuple) -> tuple[dict[str, Any], dict[str, bytes]]:
    """In a Ray worker: the row of scenario `index` and its rollout files (name -> bytes)."""
    pool.ensure_worker(scenarios)
    with tempfile.TemporaryDirectory(prefix="boxplan-ray-") as scratch:
        out = Path(scratch)
        (out / ROLLOUTS).mkdir()
        spec, _, config, run_config = args
        row = task(index, spec, out, config, run_config)
        files = {p.name: p.read_bytes() for p in sorted((out / ROLLOUTS).iterdir())}
    return row, files


def lost_row(index: int, policy: str, where: str, error: BaseException, wall: float) -> dict[str, Any]:
    """The failed row of a scenario whose Ray task ended without a row (its worker died, its node was
    lost, or the task could not run)."""
    first = str(error).strip().splitlines()[0] if str(error).strip() else ""
    running = where or f"scenario {index}"
    text = f"{type(error).__name__}: the Ray task running {running} ended without a row ({first})"
    return pool.failed_row(index, policy, where, text, wall)


def run_ray(
    indices: list[int], scenarios: str, task: pool.Task, args: tuple, sources_where: list[str], policy: str,
    on_row: Callable[[dict], None], address: str | None = None, cpus: int | None = None,
) -> None:
    """Run every index of `indices` as a Ray task; args: (spec, out, config, run_config) as for
    `pool.run_parallel` (out is the driver's folder: the rollout files are written there, here)."""
    out = Path(args[1])
    with connected(address, cpus) as ray:
        remote = ray.remote(num_cpus=1, max_retries=0)(scenario_task)
        shared = ray.put((args[0], None, args[2], args[3]))  # the task's args once, not per scenario
        wall = time.perf_counter()
        pending = {remote.remote(task, index, scenarios, shared): index for index in indices}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                try:
                    row, files = ray.get(ref)
                except ray.exceptions.RayError as e:  # no row came back: this scenario fails, the run goes on
                    row, files = lost_row(index, policy, sources_where[index], e, wall), {}
                for name, data in files.items():
                    write_bytes_atomic(out / ROLLOUTS / name, data)
                on_row(row)
