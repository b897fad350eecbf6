"""Hand-made `boxplan simulate` output folders (the layout of boxplan/eval/runner.py), for report tests.

A straight road along +x at 10 m/s: the logged ego drives at constant speed, the driven ego follows it
exactly, and each plan of T = 20 poses starts 0.1 s after its step. Plans are chosen per test (constant
speed, constant acceleration, shifted sideways, turning) so that their checks are known by hand.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.eval.report.data import rollout_name

DT = 0.1
SPEED = 10.0
T = 20
FIRST_STEP = 20  # the run starts 2 s into the log, as simulate does
RUN_STEPS = 12  # S: 11 plans
LOG_STEPS = (
    FIRST_STEP + RUN_STEPS + 12
)  # the expert's full horizon fits for the first 4 plans (see expert_plan_count)


def expert_plan_count() -> int:
    """Plans k (steps FIRST_STEP + k) whose expert window [step + 1, step + T] lies inside the log."""
    return sum(FIRST_STEP + k + T < LOG_STEPS for k in range(RUN_STEPS - 1))


def logged_ego(steps: int = LOG_STEPS, speed: float = SPEED) -> np.ndarray:
    """[L, 5] constant speed along +x from the origin."""
    t = DT * np.arange(steps)
    return np.column_stack(
        [speed * t, np.zeros(steps), np.zeros(steps), np.full(steps, speed), np.zeros(steps)]
    )


def plan_times() -> np.ndarray:
    """[T] s after the plan's step."""
    return DT * np.arange(1, T + 1)


def constant_speed_plans(ego: np.ndarray, speed: float = SPEED, lateral: float = 0.0) -> np.ndarray:
    """[S-1, T, 3] along +x from each step's ego, optionally shifted sideways by `lateral` m."""
    t = plan_times()
    x = ego[:-1, 0:1] + speed * t[None]
    return np.stack([x, np.full_like(x, lateral), np.zeros_like(x)], axis=-1)


def accelerating_plans(ego: np.ndarray, accel: float, speed: float = SPEED) -> np.ndarray:
    """[S-1, T, 3] along +x at constant acceleration `accel` from each step's ego."""
    t = plan_times()
    x = ego[:-1, 0:1] + speed * t[None] + 0.5 * accel * t[None] ** 2
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=-1)


def turning_plans(ego: np.ndarray, yaw_rate: float, speed: float = SPEED) -> np.ndarray:
    """[S-1, T, 3] arcs at constant speed and yaw rate from each step's ego (heading +x)."""
    t = plan_times()
    yaw = yaw_rate * t
    radius = speed / yaw_rate
    x = ego[:-1, 0:1] + radius * np.sin(yaw)[None]
    y = radius * (1.0 - np.cos(yaw))[None] + np.zeros_like(x)
    return np.stack([x, y, np.broadcast_to(yaw, x.shape)], axis=-1)


@dataclass
class FakeScenario:
    """One scenario row and, unless `rollout` is False, its rollout. raw / plans: [S-1, T, 3] or None
    (constant speed); driven: [S, 3] the recorded vehicle state (speed, accel, steering), or None for
    a rollout written before it was recorded; status 'failed' writes a failed row and no rollout."""

    scenario_id: str
    raw: np.ndarray | None = None
    plans: np.ndarray | None = None
    statuses: list[str] | None = None
    status: str = "ok"
    rollout: bool = True
    corrupt: bool = False
    expert: bool = True
    driven: np.ndarray | None = None
    row: dict[str, Any] = field(default_factory=dict)


def write_rollout(path: Path, s: FakeScenario, index: int) -> None:
    """The rollout of row `index` (recording its index and scenario id, as the runner does)."""
    log = logged_ego()
    steps = np.arange(FIRST_STEP, FIRST_STEP + RUN_STEPS)
    ego = log[steps]
    plans = s.plans if s.plans is not None else constant_speed_plans(ego)
    raw = s.raw if s.raw is not None else plans
    statuses = s.statuses or ["raw"] * len(plans)
    agents = np.zeros((1, RUN_STEPS, 5), np.float32)
    agents[0, :, 0] = ego[:, 0] + 30.0  # a car 30 m ahead at the same speed, on the other lane
    agents[0, :, 1] = 3.5
    agents[0, :, 3] = SPEED
    lanes = [np.array([[0.0, y], [60.0, y]]) for y in (-1.75, 1.75, 5.25)]
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        index=np.array(index),
        scenario_id=np.array(s.scenario_id, dtype=np.str_),
        steps=steps,
        timestamps=DT * steps,
        ego=ego,
        has_expert=np.array(s.expert),
        expert_track=log if s.expert else np.zeros((0, 5)),
        expert_valid=np.ones(len(log), bool) if s.expert else np.zeros(0, bool),
        plans=plans.astype(np.float32),
        raw=raw.astype(np.float32),
        statuses=np.array(statuses, dtype=np.str_),
        agents=agents,
        agents_valid=np.ones((1, RUN_STEPS), bool),
        agents_size=np.array([[4.5, 1.9]]),
        agents_type=np.array([1]),
        lane_points=np.concatenate(lanes).astype(np.float32),
        lane_splits=np.cumsum([len(x) for x in lanes])[:-1].astype(np.int64),
        ego_size=np.array([5.176, 2.297]),
        **({"driven": s.driven} if s.driven is not None else {}),
    )
    path.write_bytes(b"not a zip file" if s.corrupt else buffer.getvalue())


def write_run(
    root: Path,
    scenarios: list[FakeScenario],
    policy: str = "planner",
    refine: bool = True,
    summary: dict[str, Any] | None = None,
    source: str = "tests/fake-logs",
) -> Path:
    """A simulate-like folder: results.json / .csv, summary.json, run.json, rollouts/<n>.npz."""
    (root / "rollouts").mkdir(parents=True, exist_ok=True)
    rows = []
    for i, s in enumerate(scenarios):
        row: dict[str, Any] = {"index": i, "scenario_id": s.scenario_id, "policy": policy, "status": s.status}
        if s.status == "ok":
            row.update(steps=RUN_STEPS - 1, plan_ms_mean=12.5)
            if s.rollout:
                write_rollout(root / "rollouts" / rollout_name(i, s.scenario_id), s, i)
        else:
            row["error"] = "RuntimeError: the tracker diverged"
        row.update(s.row)
        rows.append(row)
    (root / "results.json").write_text(json.dumps(rows))
    base = {"scenarios": len(rows), "ok": sum(r["status"] == "ok" for r in rows), "policy": policy}
    (root / "summary.json").write_text(json.dumps({**base, **(summary or {})}))
    (root / "run.json").write_text(json.dumps({"policy": policy, "refine": refine, "scenarios": source}))
    return root
