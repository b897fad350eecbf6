"""The yardstick's calibration: the logged human expert, replayed closed loop, scored as nuPlan scores it.

    python bench/calibration.py [--data ../shared/data]

For every log under --data: the expert's log replay (its logged future, jitter filtered, tracked by the
LQR tracker and the bicycle model, 15 s from t = 2 s) with every multiplier metric and the closed-loop
score; then the logged track itself, comfort measured on its poses as logged and as nuPlan measures logged
motion (`boxplan.eval.metrics.measured`), with what is still uncomfortable after the filter (the real
discomfort: signal, seconds of it, its peak). The last line compares the mean score with nuPlan's published
log-replay score on Val14 (CLS-NR 0.94).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from boxplan.eval.metrics import MULTIPLIER_SCORES, ego_is_comfortable
from boxplan.eval.metrics.measured import measured_poses
from boxplan.eval.policies import ExpertPolicy
from boxplan.eval.runner import log_replay_row
from boxplan.eval.simulate import simulate
from boxplan.kinematics import VehicleParams
from boxplan.scene.readers import list_scenarios

NUPLAN_LOG_REPLAY = 0.94
"""nuPlan's log-replay CLS-NR on Val14 (tuplan_garage's published table)."""


def discomfort(poses: np.ndarray, dt: float) -> str:
    """What fails nuPlan's comfort bounds on `poses` [T, 3]: 'signal s peak' per failing signal."""
    result = ego_is_comfortable(poses, dt)
    parts = []
    for name, check in result.checks.items():
        bad = ~check.within[0]
        if bad.any():
            peak = check.values[0][bad][np.argmax(np.abs(check.values[0][bad]))]
            parts.append(f"{name} {bad.sum() * dt:.1f} s peak {peak:+.1f} (steps {np.flatnonzero(bad)[0]}-{np.flatnonzero(bad)[-1]})")
    return "; ".join(parts) or "-"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    args = parser.parse_args()
    params = VehicleParams()
    print(f"{'log':<18} {'score':>6} " + " ".join(f"{m[:10]:>10}" for m in ("collisions", "drivable", "progress", "direction"))
          + f" {'ttc':>4} {'comf':>4} | logged: comfortable steps raw / measured | still uncomfortable")  # fmt: skip
    scores = []
    for entry in list_scenarios(args.data):
        log = entry.read()
        row = log_replay_row(log, simulate(log, ExpertPolicy(log)), params)
        scores.append(row["score"])
        poses = log.ego[log.ego_valid, :3]
        raw = ego_is_comfortable(poses, log.dt).within.mean()
        measured = measured_poses(poses)
        filtered = ego_is_comfortable(measured, log.dt).within.mean()
        print(
            f"{log.scenario_id[:18]:<18} {row['score']:>6.3f} " + " ".join(f"{row[m]:>10.0f}" for m in MULTIPLIER_SCORES)
            + f" {row['time_to_collision_within_bound']:>4.0f} {row['ego_is_comfortable']:>4.0f} |"
            f" {100 * raw:5.1f} % / {100 * filtered:5.1f} % | {discomfort(measured, log.dt)}",
            flush=True,
        )  # fmt: skip
    if not scores:
        print(f"no logs under {args.data}", file=sys.stderr)
        return 1
    mean = float(np.mean(scores))
    print(f"calibration: expert log replay {mean:.3f} over {len(scores)} logs, {mean / NUPLAN_LOG_REPLAY:.2f}x nuPlan's {NUPLAN_LOG_REPLAY}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
