"""One run's report numbers: pass counts per plan kind and check, distributions, displacement cost,
refiner statuses, per-scenario rows and the worst scenarios.

Scenarios are checked one at a time and reduced to counts, histograms and a few scalars at once, so
memory stays flat over long runs. Pass rates are shares of plans (all plans of all reported
scenarios), not means of per-scenario shares.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from boxplan.kinematics import Limits, VehicleParams
from boxplan.kinematics.params import from_dict

from .analysis import (
    CHECKS,
    HIST_SIGNALS,
    KINDS,
    OVERALL,
    ScenarioChecks,
    check_rollout,
    hist_edges,
    is_number,
    rate,
)
from .data import (
    ReportError,
    RunInput,
    find_rollout,
    load_rollout,
    rollout_name,
    rollout_owner_error,
    row_index,
)


@dataclass
class KindSummary:
    """One plan kind in one scenario: how many plans, and the shares passing the two conjunctions."""

    plans: int
    comfortable: float | None
    feasible: float | None


@dataclass
class ScenarioReport:
    """One scenario's row of the report. status: 'ok' or 'failed' (error says why)."""

    index: int
    scenario_id: str
    status: str
    error: str
    row: dict[str, Any]
    rollout: str = ""
    plans: int = 0
    kinds: dict[str, KindSummary] = field(default_factory=dict)
    displacement_mean: float | None = None
    displacement_max: float | None = None
    violation_share: float | None = None
    """Share of the ranked kind's plans (refined, else raw) failing comfort or feasibility."""
    worst_plan: int | None = None
    worst_check: str = ""
    worst_severity: float | None = None
    """Peak |signal| / bound of the worst plan's worst check (> 1 fails)."""
    statuses: Counter = field(default_factory=Counter)

    @property
    def score(self) -> float | None:
        """The closed-loop score (CLS) of log-replay rows."""
        value = self.row.get("score")
        return float(value) if isinstance(value, (int, float)) and is_number(value) else None


@dataclass
class RunReport:
    """Everything the page, CSV and JSON show about one run.

    counts: kind -> check key or 'comfortable' / 'feasible' -> (passed, plans);
    hist: kind -> signal -> [HIST_BINS] per-step counts (out-of-range values in the end bins);
    edges: signal -> [HIST_BINS + 1]; displacement_mean / _max: [P_all] per plan (m, finite plans only).
    """

    key: str
    run: RunInput
    params: VehicleParams
    limits: Limits
    scenarios: list[ScenarioReport]
    counts: dict[str, dict[str, list[int]]]
    hist: dict[str, dict[str, np.ndarray]]
    edges: dict[str, np.ndarray]
    displacement_mean: np.ndarray
    displacement_max: np.ndarray
    statuses: Counter
    refined_present: bool
    expert_present: bool
    title: str = ""
    """Shown instead of the run's name (policy · source) when set: `build_report` adds the folder to
    names that two runs share."""

    @property
    def label(self) -> str:
        return self.title or self.run.name

    @property
    def kinds(self) -> tuple[str, ...]:
        """The plan kinds this run has: raw, then refined (if refinement ran), then expert (if logged)."""
        return tuple(
            k
            for k in KINDS
            if (k != "refined" or self.refined_present) and (k != "expert" or self.expert_present)
        )

    @property
    def ranked_kind(self) -> str:
        return "refined" if self.refined_present else "raw"

    @property
    def ok(self) -> list[ScenarioReport]:
        return [s for s in self.scenarios if s.status == "ok"]

    @property
    def failed(self) -> list[ScenarioReport]:
        return [s for s in self.scenarios if s.status != "ok"]

    def plans(self, kind: str) -> int:
        return self.counts[kind]["comfortable"][1]

    def pass_rate(self, kind: str, check: str) -> float | None:
        passed, total = self.counts[kind][check]
        return rate(passed, total)

    def displacement(self) -> dict[str, float | None]:
        """Mean over plans of each plan's mean and largest raw-to-refined distance, and the extremes (m)."""
        m, x = self.displacement_mean, self.displacement_max
        if not self.refined_present or not len(m):
            return {"mean_m": None, "mean_max_m": None, "p95_max_m": None, "max_m": None, "plans": 0}
        return {
            "mean_m": float(m.mean()),
            "mean_max_m": float(x.mean()),
            "p95_max_m": float(np.percentile(x, 95)),
            "max_m": float(x.max()),
            "plans": int(len(m)),
        }

    def mean_of_rows(self, key: str) -> float | None:
        """Mean of a numeric row field over ok scenarios (e.g. plan_ms_mean, refine_ms_mean)."""
        values = [float(s.row[key]) for s in self.ok if is_number(s.row.get(key))]
        return float(np.mean(values)) if values else None

    def worst(self, count: int = 5, by: str = "violation") -> list[ScenarioReport]:
        """The `count` worst ok scenarios with plans: by violation share then severity, or by CLS (lowest)."""
        ranked = [s for s in self.ok if s.plans and s.worst_plan is not None]
        if by == "score":
            ranked = [s for s in ranked if s.score is not None]
            ranked.sort(key=lambda s: (s.score, -(s.violation_share or 0.0), -(s.worst_severity or 0.0)))
        elif by == "violation":
            ranked = [s for s in ranked if (s.worst_severity or 0.0) > 0.0]
            ranked.sort(key=lambda s: (-(s.violation_share or 0.0), -(s.worst_severity or 0.0)))
        else:
            raise ValueError(f"rank_by must be 'violation' or 'score', got {by!r}")
        return ranked[:count]


def run_params(run: RunInput) -> VehicleParams:
    """The ego's parameters: those the run recorded in its run.json, else highway-env's vehicle for
    highway-env runs and the default (nuPlan's) for log replay."""
    if isinstance(run.info.get("vehicle"), dict):
        return from_dict(VehicleParams, run.info["vehicle"], f"{run.path / 'run.json'} vehicle")
    if run.is_highway:
        from boxplan.eval.highway import HIGHWAY_VEHICLE  # imports highway-env: only when needed

        return HIGHWAY_VEHICLE
    return VehicleParams()


def run_limits(run: RunInput) -> Limits:
    """The limits the run recorded in its run.json, else the defaults."""
    if isinstance(run.info.get("limits"), dict):
        return from_dict(Limits, run.info["limits"], f"{run.path / 'run.json'} limits")
    return Limits()


def _share(passed: np.ndarray) -> float | None:
    return float(passed.mean()) if len(passed) else None


def _failed(index: int, sid: str, row: dict[str, Any], error: str, rollout: str = "") -> ScenarioReport:
    return ScenarioReport(index, sid, "failed", error, row, rollout)


def scenario_report(index: int, row: dict[str, Any], path: str, checks: ScenarioChecks) -> ScenarioReport:
    """Reduce one scenario's checks to its report row."""
    sid = str(row.get("scenario_id", ""))
    kinds = {
        k: KindSummary(c.count, _share(c.passed["comfortable"]), _share(c.passed["feasible"]))
        for k, c in checks.kinds.items()
    }
    ranked = checks.kinds[checks.ranked_kind]
    out = ScenarioReport(
        index, sid, "ok", "", row, path, plans=ranked.count, kinds=kinds, statuses=checks.statuses
    )
    if checks.refined_differs:
        finite = np.isfinite(checks.displacement_mean)
        if finite.any():
            out.displacement_mean = float(checks.displacement_mean[finite].mean())
            out.displacement_max = float(checks.displacement_max[finite].max())
    if ranked.count:
        bad = ~(ranked.passed["comfortable"] & ranked.passed["feasible"])
        out.violation_share = float(bad.mean())
        severity, which = ranked.worst()
        plan = int(np.argmax(severity))
        out.worst_plan = int(ranked.plan_index[plan])
        out.worst_check = CHECKS[int(which[plan])].key
        out.worst_severity = float(severity[plan])
    return out


class _Accumulator:
    """Counts, histograms and displacements summed over a run's scenarios."""

    def __init__(self, params: VehicleParams, limits: Limits) -> None:
        self.edges = {s.name: hist_edges(s, params, limits) for s in HIST_SIGNALS}
        keys = [c.key for c in CHECKS] + list(OVERALL)
        self.counts = {k: {c: [0, 0] for c in keys} for k in KINDS}
        self.hist = {
            k: {s: np.zeros(len(e) - 1, dtype=np.int64) for s, e in self.edges.items()} for k in KINDS
        }
        self.mean: list[np.ndarray] = []
        self.peak: list[np.ndarray] = []
        self.statuses: Counter = Counter()
        self.refined = False
        self.expert = False

    def add(self, checks: ScenarioChecks) -> None:
        self.refined |= checks.refined_differs
        self.expert |= "expert" in checks.kinds
        self.statuses.update(checks.statuses)
        for kind, c in checks.kinds.items():
            for key, passed in c.passed.items():
                self.counts[kind][key][0] += int(passed.sum())
                self.counts[kind][key][1] += c.count
            for name, values in checks.signals[kind].items():
                e = self.edges[name]
                clipped = np.clip(values.ravel(), e[0], e[-1])  # outliers land in the end bins
                self.hist[kind][name] += np.histogram(clipped, bins=e)[0]
        finite = np.isfinite(checks.displacement_mean) & np.isfinite(checks.displacement_max)
        self.mean.append(checks.displacement_mean[finite])
        self.peak.append(checks.displacement_max[finite])


def _scenario(
    run: RunInput,
    row: dict[str, Any],
    position: int,
    params: VehicleParams,
    limits: Limits,
    acc: _Accumulator,
) -> ScenarioReport:
    """One row: a failed row, a missing or unreadable rollout, or one written for another row become
    failed scenario rows."""
    index = row_index(row, position)
    sid = str(row.get("scenario_id", "") or "")
    if row.get("status", "ok") != "ok":
        return _failed(index, sid, row, f"simulation failed: {row.get('error') or 'no error recorded'}")
    path = find_rollout(run.path, index, sid)
    if path is None:
        return _failed(index, sid, row, f"rollout missing (no rollouts/{rollout_name(index, sid)})")
    try:
        rollout = load_rollout(path)
        mismatch = rollout_owner_error(rollout, index, sid)
        if mismatch:
            return _failed(index, sid, row, f"rollout of another row: {mismatch}", path.name)
        checks = check_rollout(rollout, params, limits)
    except (ReportError, ValueError) as err:
        return _failed(index, sid, row, f"rollout unreadable: {err}", path.name)
    acc.add(checks)
    return scenario_report(index, row, path.name, checks)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Torch on one thread for the while: each scenario's arrays are small ([P, T] ~ 10^4 values), and
    on a busy machine the thread pool's hand-offs made the checks five times slower than one thread."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def analyse_run(
    run: RunInput,
    key: str,
    limits: Limits | None = None,
    params: VehicleParams | None = None,
    progress: bool = False,
) -> RunReport:
    """Check every plan of every scenario of a run folder. Failed rows and missing or unreadable
    rollouts become failed scenario rows; they never abort the report."""
    from tqdm import tqdm

    limits = limits or run_limits(run)
    params = params or run_params(run)
    acc = _Accumulator(params, limits)
    scenarios: list[ScenarioReport] = []
    rows = tqdm(run.rows, desc=f"report {run.policy}", unit="scenario", disable=not progress, leave=False)
    with one_thread():
        for position, row in enumerate(rows):
            scenarios.append(_scenario(run, row, position, params, limits, acc))
    return RunReport(
        key=key,
        run=run,
        params=params,
        limits=limits,
        scenarios=scenarios,
        counts=acc.counts,
        hist=acc.hist,
        edges=acc.edges,
        displacement_mean=np.concatenate(acc.mean) if acc.mean else np.zeros(0),
        displacement_max=np.concatenate(acc.peak) if acc.peak else np.zeros(0),
        statuses=acc.statuses,
        refined_present=acc.refined,
        expert_present=acc.expert,
    )


def finite_or_none(x: Any) -> Any:
    """JSON-safe number: NaN / inf -> None; numpy scalars -> Python."""
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x
