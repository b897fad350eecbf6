"""Evaluation speed: every metric for many trajectories, vectorised against a plain per-step shapely loop;
closed-loop log replay in steps per second (a network fitted to the logs: `_common.py`).

    python bench/eval.py [--trajectories 10000] [--steps 80] [--loop-sample 40]

Metrics: one synthetic scene (a four-lane road in 50 m lane pieces with lane polygons and speed limits,
an intersection, 20 tracks: cars, parked cars, cones, pedestrians) and `--trajectories` ego trajectories
of `--steps` steps at 10 Hz around the logged ego (speed and lateral perturbations, some colliding or
leaving the road). Vectorised: `evaluate_closed_loop` (all closed-loop metrics, the CLS and kinematic
feasibility) plus `open_loop_metrics` on all trajectories at once. Loop: `tests/eval/metrics/loop.py`
(the devkit's procedure, one trajectory and one step at a time, shapely per box and point) on the
first `--loop-sample` trajectories, scaled to all of them by its time per trajectory (the loop is
linear in trajectories); the two are checked to give the same scores on that sample. One core
(torch and BLAS threads pinned to 1).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from boxplan.eval.metrics import MetricMap, evaluate_closed_loop, open_loop_metrics  # noqa: E402
from boxplan.model.perf import keep_freed_memory  # noqa: E402
from boxplan.scene.scenario import AgentType  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # the per-step oracle lives in the tests
from _common import bench_logs, planner_for  # noqa: E402

from tests.eval.metrics.loop import evaluate_loop, open_loop_loop  # noqa: E402

DT = 0.1
LANE_WIDTH = 3.5


def make_map(lanes: int = 4, pieces: int = 10, piece_length: float = 50.0) -> MetricMap:
    """`lanes` parallel lanes along +x from x = -50 m, each cut into `pieces` connected lane pieces."""
    centres, polygons, limits, links = [], [], [], []
    for lane in range(lanes):
        y = lane * LANE_WIDTH
        for piece in range(pieces):
            x0 = -50.0 + piece * piece_length
            x = np.linspace(x0, x0 + piece_length, 11)
            centres.append(np.column_stack([x, np.full_like(x, y)]))
            lo, hi = y - LANE_WIDTH / 2, y + LANE_WIDTH / 2
            polygons.append(np.array([[x0, lo], [x0 + piece_length, lo], [x0 + piece_length, hi], [x0, hi]]))
            limits.append(13.9 if lane < 2 else None)
            if piece:
                links.append((len(centres) - 2, len(centres) - 1))
    crossing = np.array([[140.0, -20.0], [160.0, -20.0], [160.0, 30.0], [140.0, 30.0]])
    return MetricMap.build(
        centres,
        lane_polygons=polygons,
        lane_speed_limits=limits,
        connections=links,
        drivable_polygons=[crossing],
        intersection_polygons=[np.array([[140.0, -2.0], [160.0, -2.0], [160.0, 12.0], [140.0, 12.0]])],
    )


def make_tracks(rng: np.random.Generator, steps: int) -> tuple[np.ndarray, ...]:
    t = np.arange(steps) * DT
    rows, kinds, sizes = [], [], []

    def add(x0: float, y0: float, heading: float, speed: float, kind: AgentType, size: tuple[float, float]) -> None:
        x = x0 + speed * t * math.cos(heading)
        y = y0 + speed * t * math.sin(heading)
        v = np.full(steps, speed)
        rows.append(np.column_stack([x, y, np.full(steps, heading), v * math.cos(heading), v * math.sin(heading)]))
        kinds.append(int(kind))
        sizes.append(size)

    for _ in range(12):  # traffic in the four lanes
        add(rng.uniform(-30, 250), LANE_WIDTH * rng.integers(0, 4), 0.0, rng.uniform(3, 14), AgentType.CAR, (4.6, 1.9))
    for _ in range(3):  # parked cars and cones at the road side
        add(rng.uniform(20, 300), -1.2, 0.0, 0.0, AgentType.CAR, (4.6, 1.9))
    for _ in range(3):
        add(rng.uniform(20, 300), rng.uniform(-1.5, 12), 0.0, 0.0, AgentType.TRAFFIC_CONE, (0.5, 0.5))
    for _ in range(2):  # pedestrians crossing at the intersection
        add(rng.uniform(142, 158), rng.uniform(14, 20), -math.pi / 2, rng.uniform(0.8, 1.6), AgentType.PEDESTRIAN, (0.6, 0.6))
    valid = rng.uniform(size=(len(rows), steps)) > 0.05
    return np.stack(rows), valid, np.array(sizes), np.array(kinds)


def make_trajectories(rng: np.random.Generator, count: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` ego trajectories [B, T, 3] around a logged ego driving lane 1 at 10 m/s, and that log [T, 3]."""
    t = np.arange(steps) * DT
    expert = np.column_stack([10.0 * t, np.full(steps, LANE_WIDTH), np.zeros(steps)])
    speed = rng.uniform(-2.0, 16.0, (count, 1))  # a few reverse
    accel = rng.uniform(-2.0, 2.0, (count, 1))
    x = speed * t + 0.5 * accel * t**2
    amplitude = rng.uniform(-LANE_WIDTH, 2.5 * LANE_WIDTH, (count, 1))
    y = LANE_WIDTH + amplitude * np.sin(rng.uniform(0.05, 0.6, (count, 1)) * t) + rng.normal(0.0, 0.3, (count, 1))
    yaw = np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1) + 1e-3)
    return np.stack([x, y, yaw], axis=-1), expert


def bench_metrics(trajectories: int = 10_000, steps: int = 80, loop_sample: int = 40, seed: int = 0) -> float:
    """Time all metrics both ways; print a table; return the speed-up of the vectorised metrics."""
    rng = np.random.default_rng(seed)
    scene_map = make_map()
    agents, valid, sizes, kinds = make_tracks(rng, steps)
    egos, expert = make_trajectories(rng, trajectories, steps)
    plans = egos[:, None]  # open loop: each trajectory as one plan (frame) against the log

    start = time.perf_counter()
    fast = evaluate_closed_loop(egos, DT, agents, valid, sizes, kinds, scene_map, expert)
    fast_open = open_loop_metrics(plans, np.broadcast_to(expert, plans.shape), DT)
    vectorised = time.perf_counter() - start

    sample = min(loop_sample, trajectories)
    start = time.perf_counter()
    slow = [evaluate_loop(egos[b], DT, agents, valid, sizes, kinds, scene_map, expert) for b in range(sample)]
    slow_open = [open_loop_loop(egos[b], expert, DT) for b in range(sample)]
    per_trajectory = (time.perf_counter() - start) / sample
    loop_total = per_trajectory * trajectories

    scores = fast.scores()
    agree = sum(
        all(abs(scores[name][b] - value) <= 1e-9 for name, value in slow[b].scores.items())
        and abs(fast_open.score[b] - slow_open[b]["score"]) <= 1e-9
        for b in range(sample)
    )
    ratio = loop_total / vectorised
    mean = {name: float(np.mean(v)) for name, v in scores.items()}
    print(f"scene: {scene_map.num_lanes} lanes, {agents.shape[0]} tracks; {trajectories} trajectories x {steps} steps")
    print(f"{'metric (mean over trajectories)':<36}{'score':>8}")
    for name, value in mean.items():
        print(f"  {name:<34}{value:>8.3f}")
    print(f"  {'open_loop_score':<34}{float(np.mean(fast_open.score)):>8.3f}")
    print(f"{'path':<36}{'s total':>10}{'ms / trajectory':>18}")
    print(f"{'vectorised (numpy + shapely 2)':<36}{vectorised:>10.2f}{1e3 * vectorised / trajectories:>18.3f}")
    print(f"{'per-step shapely loop (est.)':<36}{loop_total:>10.1f}{1e3 * per_trajectory:>18.3f}"
          f"   (timed on {sample} trajectories)")  # fmt: skip
    print(f"agreement on the loop sample: {agree}/{sample} trajectories with identical scores")
    if agree != sample:
        print("WARNING: the vectorised metrics and the loop disagree", file=sys.stderr)
    return ratio


def bench_log_replay(planner, logs: list, seconds: float = 15.0) -> float:  # noqa: ANN001
    """Closed-loop log replay (planner with refiner, LQR tracker, bicycle model) in simulated steps per
    second on one core, over the shared ScenarioNet logs (or a highway-env recording without them)."""
    from boxplan.eval.policies import PlannerPolicy
    from boxplan.eval.simulate import SimConfig, simulate

    policy = PlannerPolicy(planner)
    steps, wall = 0, 0.0
    for log in logs:
        r = simulate(log, policy, SimConfig(duration_s=seconds))
        steps += len(r.steps) - 1
        wall += r.wall_seconds
    rate = steps / wall
    print(f"{'log replay, planner + refiner + LQR':<44}{rate:10.0f} steps/s   ({steps} steps, {len(logs)} logs)")
    return rate


def bench_highway(planner, episodes: int = 2) -> float:  # noqa: ANN001
    """Closed loop in highway-env (roundabout-v0) with the same planner, steps per second."""
    from boxplan.eval.highway import run_highway
    from boxplan.eval.policies import PlannerPolicy

    policy = PlannerPolicy(planner)
    steps, wall = 0, 0.0
    for k in range(episodes):
        run = run_highway("roundabout-v0", policy, seed=100 + k, duration_s=10.0)
        steps += run.scene.num_steps - 1
        wall += run.wall_seconds
    rate = steps / wall
    print(f"{'highway-env roundabout, planner + refiner':<44}{rate:10.0f} steps/s   ({steps} steps)")
    return rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=80)
    parser.add_argument("--loop-sample", type=int, default=40)
    parser.add_argument("--checkpoint", default=None, help="trained checkpoint for the closed loops (default: fit one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    keep_freed_memory()  # as `boxplan simulate` does
    ratio = bench_metrics(args.trajectories, args.steps, args.loop_sample)
    logs, name = bench_logs()
    planner, path = planner_for(args.checkpoint, logs)
    print(f"closed loops with the network {path} (fitted to {name} unless --checkpoint)")
    replay = bench_log_replay(planner, logs)
    bench_highway(planner)
    print(f"eval: metrics {ratio:.0f}x faster than per-step loop, log replay {replay:.0f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
