"""Scale of `boxplan simulate`: scenario-steps per second of log replay (the planner with its refiner),
serial, on worker processes, and in lockstep batches in one process.

    python bench/scale.py [--duration 15] [--copies 3] [--workers 2] [--checkpoint PATH] [--epochs 12] [--turns 2]

The shared ScenarioNet logs (copied `--copies` times into a temporary folder outside the checkout, so
that a lockstep batch of 32 has 32 scenarios) are driven for `--duration` simulated seconds each by a
network fitted to them (`_common.fitted_checkpoint`, `--epochs`; or `--checkpoint`). Every figure is a
whole `run_simulations` call, start-up and row files included: 1 worker (in this process, one torch
thread), `--workers` worker processes (one torch thread each: their start-up is timed, the numba
cache on disk spares them the compiling), and lockstep batches of 1, 8 and 32 in this process with
one network call a step (`--batch-network`), in `--turns` turns (1, 8, 32, 1, 8, 32, ...: each meets
the machine's changing load alike; the medians are reported, in steps/s and in CPU time a step), 32
with the network observation by observation (rows bit for bit the serial run's), and `--workers`
processes each stepping lockstep groups of 16 (one network call a step). A one-log run first compiles what compiles on first use. Every
process plans on numba's work-queue threading layer (`pool.one_core_process`). The cores are shared
with other work on this machine: the load average is printed before and after, and figures vary from
run to run; the CPU time a step (this process's, or the workers' own) is the steadier figure. Where
the kernel shares CPU between sessions first (Linux's autogroup), this session's workers together get
one session's share of a busy machine, so the workers' rate is also given as it would be on idle
cores, from their CPU time a step. Then: lockstep 8 and 32 against lockstep 1, and the time 1,000
scenarios of `--duration` would take at the fastest rate and from the serial and lockstep-32 CPU time
a step. Last line: the `--workers` rate against one worker.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FIT_EPOCHS, SHARED, bench_logs, fitted_checkpoint  # noqa: E402

from boxplan.eval.pool import one_core_process, run_index  # noqa: E402
from boxplan.eval.runner import PolicySpec, run_simulations  # noqa: E402
from boxplan.eval.simulate import SimConfig  # noqa: E402

LOCKSTEP = (1, 8, 32)


def timed_index(index: int, spec, out, config, run_config) -> dict:  # noqa: ANN001
    """`pool.run_index` with the worker's CPU seconds for the scenario and its pid (bench rows only)."""
    cpu = time.process_time()
    row = run_index(index, spec, out, config, run_config)
    return {**row, "cpu_s": time.process_time() - cpu, "pid": os.getpid()}


def autogroup() -> bool:
    """Whether the kernel shares CPU between sessions first (a session's processes share one share)."""
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def copied_logs(copies: int, into: Path) -> Path:
    """A folder of `copies` copies of every shared log file (the readers take no links out of a folder)."""
    files = sorted(p for p in SHARED.rglob("*.pkl") if not p.name.startswith("dataset_"))
    into.mkdir()
    for k in range(copies):
        for f in files:
            shutil.copyfile(f, into / f"{k}_{f.parent.name}_{f.name}")
    return into


def rate(label: str, scenarios: Path, checkpoint: Path, config: SimConfig, **kwargs) -> tuple[float, float]:  # noqa: ANN003
    """(scenario-steps per second, CPU ms a step) of one whole run; prints its table row. The CPU is this
    process's, or with workers (`timed_index`) the workers' own over their scenarios."""
    with tempfile.TemporaryDirectory() as out:
        start, cpu = time.perf_counter(), time.process_time()
        rows, summary = run_simulations(PolicySpec(str(checkpoint)), str(scenarios), out, config, progress=False, **kwargs)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    steps = sum(r.get("steps", 0) for r in rows if r["status"] == "ok")
    workers = {r["pid"] for r in rows if "pid" in r}
    if workers:
        cpu = sum(r["cpu_s"] for r in rows if "cpu_s" in r)
    # CPU time a step: what a run costs whatever else shares the cores
    own = f"{cpu / max(steps, 1) * 1e3:6.1f} CPU ms/step" if workers or kwargs.get("workers", 1) == 1 else " " * 17
    print(f"{label:<46}{steps / wall:8.1f} steps/s {own}  ({steps} steps, {summary['ok']} ok, {summary['failed']} failed, {wall:.0f} s)")
    if workers:
        print(f"{'':<46}the {len(workers)} workers ran {cpu / wall:.2f} CPUs on average over the run (of {os.cpu_count()})")
    return steps / wall, cpu / max(steps, 1) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=15.0, help="simulated seconds per scenario")
    parser.add_argument("--copies", type=int, default=3, help="copies of the shared logs (32 scenarios need 3)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes to compare with one")
    parser.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: fit one to the logs)")
    parser.add_argument("--epochs", type=int, default=FIT_EPOCHS, help="epochs of that fit (cached per count)")
    parser.add_argument("--turns", type=int, default=2, help="turns of lockstep 1, 8 and 32 (medians reported)")
    args = parser.parse_args()
    if not SHARED.exists():
        print(f"scale: needs the shared logs at {SHARED}")
        return 1
    one_core_process()  # as a worker: one torch thread, numba's work-queue layer (boxplan.eval.pool)
    logs, name = bench_logs()
    suffix = "" if args.epochs == FIT_EPOCHS else f"-{args.epochs}ep"
    checkpoint = Path(args.checkpoint) if args.checkpoint else fitted_checkpoint(logs, f"scenarionet{suffix}", args.epochs)
    config = SimConfig(duration_s=args.duration)
    print(f"log replay of {name}, {args.duration:g} s each, planner {checkpoint} with its refiner; {os.cpu_count()} CPUs")
    print(f"load average before: {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as folder:
        every = copied_logs(args.copies, Path(folder) / "logs")
        warm = Path(folder) / "warm-up"
        warm.mkdir()
        shutil.copyfile(next(every.iterdir()), warm / "log.pkl")
        # numba and oneDNN compile on first use (numba caches on disk, so workers reuse it): not timed
        rate("warm-up (not a figure)", warm, checkpoint, config)
        one, one_cpu = rate("1 worker (serial)", every, checkpoint, config)
        many, many_cpu = rate(f"{args.workers} workers", every, checkpoint, config, workers=args.workers, task=timed_index)
        # In turns (1, 8, 32, 1, 8, 32, ...): the load moves, and each batch size meets it alike.
        turns: dict[int, list[tuple[float, float]]] = {k: [] for k in LOCKSTEP}
        for turn in range(args.turns):
            for k in LOCKSTEP:
                label = f"lockstep {k}, one network call a step (turn {turn + 1})"
                turns[k].append(rate(label, every, checkpoint, config, lockstep=k, network_batch=0))
        lockstep = {k: float(np.median([r for r, _ in v])) for k, v in turns.items()}
        lockstep_cpu = {k: float(np.median([c for _, c in v])) for k, v in turns.items()}
        rate("lockstep 32, network per observation", every, checkpoint, config, lockstep=32, network_batch=1)
        both, _ = rate(
            f"{args.workers} workers x lockstep 16, one network call", every, checkpoint, config, workers=args.workers,
            lockstep=16, network_batch=0,
        )  # fmt: skip
    best = max(one, many, both, *lockstep.values())
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    for k in LOCKSTEP[1:]:
        print(
            f"lockstep {k}: {lockstep[k] / lockstep[1]:.2f}x lockstep 1 in steps/s, {lockstep_cpu[1] / lockstep_cpu[k]:.2f}x "
            f"in CPU time a step ({lockstep_cpu[k]:.1f} against {lockstep_cpu[1]:.1f} ms; medians of {args.turns} turns)"
        )
    # On cores nobody else uses, N workers run N CPUs: their rate is N / (their CPU time a step).
    print(
        f"{args.workers} workers on idle cores, from the CPU time a step: {args.workers * one_cpu / many_cpu:.2f}x one worker "
        f"({one_cpu:.1f} CPU ms a step serial, {many_cpu:.1f} in a worker)"
    )
    if autogroup():
        print("(this kernel shares CPU between sessions first: a session's workers together get one session's share)")
    steps = 1000 * round(args.duration / config.dt)  # a scenario's steps, when its log is long enough
    print(f"1,000 scenarios of {args.duration:g} s ({steps:,} steps) at {best:.1f} steps/s: {steps / best / 60:.0f} min")
    cores = os.cpu_count() or 1
    for label, ms in (("serial", one_cpu), ("lockstep 32", lockstep_cpu[32])):
        print(
            f"1,000 scenarios of {args.duration:g} s at {ms:.1f} CPU ms a step ({label}): {steps * ms / 1e3 / 60:.0f} "
            f"CPU-min, {steps * ms / 1e3 / 60 / cores:.1f} min on {cores} idle cores"
        )
    print(f"scale: {many:.1f} scenario-steps/s on {args.workers} workers, {many / one:.2f}x one worker")
    return 0


if __name__ == "__main__":
    sys.exit(main())
