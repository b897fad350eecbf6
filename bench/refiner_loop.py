"""Is the refined plan ever worse than the raw one? The same network driven closed loop with and without
its refiner, in the four highway-env environments and on the shared logs, and the refined plans' limits
measured from the state the car was really in.

    python bench/refiner_loop.py --checkpoint runs/x/last.pt [--episodes 20] [--data ../shared/data]

Per setting (an environment, or the logs) it prints at-fault crashes, off-road episodes and mean progress,
raw beside refined, and whether refined is never worse on any of the three. highway-env attributes no
fault, so every ego crash there counts as at fault; on logs, an at-fault collision is nuPlan's. Feasibility
is `boxplan report`'s: the share of refined plans holding every limit (speed, acceleration, jerk, lateral
acceleration, curvature, steering rate) from the driven state. Episodes use seeds from HIGHWAY_SEED on,
past any recording this project trains on. The last line:

    refiner in closed loop: refined never worse than raw in <k> of <n> settings, refined plans feasible from the driven state in <p> % of steps
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HIGHWAY = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
HIGHWAY_SEED = 5000
LOGS = ("scenarionet/nuscenes_0", "scenarionet/nuscenes_1", "scenarionet/nuscenes_2", "scenarionet/nuscenes_4",
        "av2/sensor_logs")  # fmt: skip
PROGRESS_SLACK = 0.95
"""Refined progress counts as no worse at this share of raw's or more: the refiner's speed limits may
rightly slow a raw plan that overspeeds, and a few metres in hundreds is noise between two closed loops."""


@dataclass(frozen=True)
class Outcome:
    """One policy's closed loop over one setting's episodes."""

    episodes: int
    at_fault: int
    off_road: int
    progress_m: float


def outcome(rows: list[dict], highway: bool) -> Outcome:
    ok = [r for r in rows if r["status"] == "ok"]
    if highway:
        faults = sum(int(r.get("crashed", 0)) for r in ok)
        off = sum(int(r.get("off_road", 0)) for r in ok)
    else:
        faults = sum(r.get("no_ego_at_fault_collisions", 1.0) < 1.0 for r in ok)
        off = sum(r.get("drivable_area_compliance", 1.0) < 1.0 for r in ok)
    progress = sum(r["progress_m"] for r in ok) / len(ok) if ok else math.nan
    return Outcome(len(ok), faults, off, progress)


def never_worse(raw: Outcome, refined: Outcome) -> bool:
    return (
        refined.episodes == raw.episodes
        and refined.at_fault <= raw.at_fault
        and refined.off_road <= raw.off_road
        and refined.progress_m >= PROGRESS_SLACK * raw.progress_m
    )


def simulate(checkpoint: str, source: str, out: Path, refine: bool) -> list[dict]:
    from boxplan.eval.runner import PolicySpec, run_simulations

    rows, _ = run_simulations(PolicySpec(checkpoint, refine=refine), source, out, progress=False)
    return rows


def feasible_plans(run: Path, report: Path) -> tuple[float, int]:
    """(share of the run's refined plans feasible from the driven state, plan count)."""
    from boxplan.eval.report import build_report

    headline = build_report([run], report).runs[0]
    share = headline.feasible.get("refined")
    return (math.nan if share is None else share), headline.plans


def settings(data: Path, episodes: int) -> list[tuple[str, str, bool]]:
    """(name, simulate's --scenarios, is highway-env) per setting."""
    out = [(env, f"highway-env:{env}:{episodes}:{HIGHWAY_SEED}", True) for env in HIGHWAY]
    for part in LOGS:
        if not (data / part).exists():
            raise SystemExit(
                f"refiner_loop: {data / part} not found (the shared logs live in ../shared/data)"
            )
        out.append((part, str(data / part), False))
    return out


def describe(o: Outcome) -> str:
    return f"at-fault {o.at_fault:2d}  off road {o.off_road:2d}  progress {o.progress_m:6.1f} m"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a trained planner (boxplan train's last.pt)")
    parser.add_argument("--episodes", type=int, default=20, help="highway-env episodes per environment")
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="boxplan-refiner-loop-"))
    better = total = 0
    feasible = plans = 0.0
    for i, (name, source, highway) in enumerate(settings(Path(args.data), args.episodes)):
        raw = outcome(simulate(args.checkpoint, source, work / f"raw_{i}", refine=False), highway)
        refined_run = work / f"refined_{i}"
        refined = outcome(simulate(args.checkpoint, source, refined_run, refine=True), highway)
        share, count = feasible_plans(refined_run, work / f"report_{i}")
        ok = never_worse(raw, refined)
        better, total = better + ok, total + 1
        if count and not math.isnan(share):
            feasible, plans = feasible + share * count, plans + count
        print(
            f"{name:<24} {raw.episodes:3d} runs  raw: {describe(raw)}  refined: {describe(refined)}  "
            f"feasible {100 * share:5.1f} % of {count}  {'never worse' if ok else 'WORSE'}",
            flush=True,
        )
    p = 100 * feasible / plans if plans else math.nan
    print(
        f"refiner in closed loop: refined never worse than raw in {better} of {total} settings, "
        f"refined plans feasible from the driven state in {p:.1f} % of steps"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
