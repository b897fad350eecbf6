"""Speed of boxplan.perception.project_boxes on one sample's agents: 64 agents x 21 history steps.

Prints a table (wall-clock median, 90th percentile and minimum, and CPU-time median, in milliseconds per
call over repeats; on a shared machine the minimum and the CPU time are the steadier) and, last, the
headline ratio: median milliseconds per 64 x 21 call over the 2 ms budget (below 1 is within budget).

    .venv/bin/python bench/perception_projection.py [--repeats 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from boxplan.perception.mosaic import default_mosaic
from boxplan.perception.projection import project_boxes

BUDGET_MS = 2.0


def random_agents(rng: np.random.Generator, n: int, t: int, valid_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """[n, t, 8] boxes of cars, trucks and pedestrians within 60 m, moving straight; [n, t] valid."""
    start = rng.uniform(-60, 60, size=(n, 1, 2))
    vel = rng.uniform(-10, 10, size=(n, 1, 2))
    steps = np.arange(t)[None, :, None] * 0.1
    xy = start + vel * steps
    kind = rng.choice([1, 2, 6], size=n, p=[0.7, 0.1, 0.2])
    size = np.where(kind[:, None] == 6, [0.7, 0.7, 1.8], np.where(kind[:, None] == 2, [9.0, 2.5, 3.5], [4.6, 1.9, 1.6]))
    boxes = np.zeros((n, t, 8))
    boxes[..., :2] = xy
    boxes[..., 2] = size[:, None, 2] / 2
    boxes[..., 3] = np.arctan2(vel[..., 1], vel[..., 0])
    boxes[..., 4:7] = size[:, None, :]
    boxes[..., 7] = kind[:, None]
    valid = rng.random((n, t)) < valid_fraction
    return boxes, valid


def time_calls(boxes: np.ndarray, valid: np.ndarray, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU (this thread) milliseconds per call; CPU time is the steadier on a shared machine."""
    mosaic = default_mosaic()
    project_boxes(boxes, valid, mosaic)  # warm-up
    wall, cpu = np.empty(repeats), np.empty(repeats)
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        project_boxes(boxes, valid, mosaic)
        wall[i], cpu[i] = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'agents x steps':>16} {'valid':>6} {'wall median ms':>15} {'wall p90 ms':>12} {'wall min ms':>12} {'cpu median ms':>14}")
    headline = None
    for n, t, frac in [(64, 21, 1.0), (64, 21, 0.5), (16, 21, 1.0), (128, 21, 1.0)]:
        boxes, valid = random_agents(rng, n, t, frac)
        wall, cpu = time_calls(boxes, valid, args.repeats)
        med = float(np.median(wall))
        print(
            f"{f'{n} x {t}':>16} {frac:>6.2f} {med:>15.3f} {np.percentile(wall, 90):>12.3f} "
            f"{wall.min():>12.3f} {np.median(cpu):>14.3f}"
        )
        if (n, t, frac) == (64, 21, 1.0):
            headline = med
    print(f"64x21 all-valid wall median {headline:.3f} ms / {BUDGET_MS} ms budget = {headline / BUDGET_MS:.2f}")


if __name__ == "__main__":
    main()
