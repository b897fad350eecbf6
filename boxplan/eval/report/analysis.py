"""Comfort and feasibility of every plan of a run, vectorised over plans, for raw, refined and expert plans.

Each plan [T, 3] (world frame, PLAN_DT steps) is checked from the state it was planned at: `start`
[5] = (x, y, yaw, speed, lon_accel) one step before its first pose. For raw and refined plans that is
the driven ego at the plan's step, with the vehicle's own speed and acceleration there as the simulator
recorded them (`plan_starts`; rollouts written before they were recorded fall back to estimates from the
driven poses). For the expert's plan at step k (the logged ego's next T poses) it is the logged ego at
that step, its speed and acceleration from the last few poses of the log up to that step, so no future
pose leaks in.

Checks: nuPlan's six comfort bounds (Savitzky-Golay filtered, `ego_is_comfortable`) and the six
kinematic-feasibility limits (unfiltered, `kinematic_feasibility`). A check's severity for a plan is
its peak |signal| over its bound (above 1 fails), what ranks the worst plans and scenarios.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from boxplan.eval.metrics import comfort_from_signals, feasibility_from_derivatives
from boxplan.eval.metrics.comfort import MIN_STEPS
from boxplan.eval.metrics.measured import measured_track
from boxplan.kinematics import Derivatives, Limits, VehicleParams, trajectory_derivatives
from boxplan.kinematics.limits import limit_bounds

from .data import PLAN_DT, Rollout

KINDS = ("raw", "refined", "expert")
"""raw: the policy's plan before refinement; refined: the plan tracked; expert: the logged ego's future."""

HISTORY = 5
"""Poses (up to and including the step) that give a start state its speed and acceleration."""


@dataclass(frozen=True)
class Check:
    """One bound: key 'comfort.<name>' or 'feasibility.<name>'."""

    group: str
    name: str
    label: str
    unit: str

    @property
    def key(self) -> str:
        return f"{self.group}.{self.name}"


COMFORT_CHECKS = (
    Check("comfort", "lon_accel", "Longitudinal acceleration", "m/s²"),
    Check("comfort", "lat_accel", "Lateral acceleration", "m/s²"),
    Check("comfort", "lon_jerk", "Longitudinal jerk", "m/s³"),
    Check("comfort", "jerk", "Jerk magnitude", "m/s³"),
    Check("comfort", "yaw_rate", "Yaw rate", "rad/s"),
    Check("comfort", "yaw_accel", "Yaw acceleration", "rad/s²"),
)
FEASIBILITY_CHECKS = (
    Check("feasibility", "speed", "Speed", "m/s"),
    Check("feasibility", "lon_accel", "Longitudinal acceleration", "m/s²"),
    Check("feasibility", "lon_jerk", "Longitudinal jerk", "m/s³"),
    Check("feasibility", "lat_accel", "Lateral acceleration", "m/s²"),
    Check("feasibility", "curvature", "Curvature", "1/m"),
    Check("feasibility", "steering_rate", "Steering rate", "rad/s"),
)
CHECKS = COMFORT_CHECKS + FEASIBILITY_CHECKS
CHECK_BY_KEY = {c.key: c for c in CHECKS}
OVERALL = ("comfortable", "feasible")
"""The two conjunctions: all six comfort bounds; all six feasibility limits."""


FEASIBILITY_FAMILY = {
    "speed": "speed", "lon_accel": "accel_lon", "lon_jerk": "jerk_lon", "lat_accel": "accel_lat",
    "curvature": "curvature", "steering_rate": "steering_rate",
}  # fmt: skip
"""Each feasibility check's limit family (boxplan.kinematics.limits, where the bounds are declared once)."""


def bounds(check: Check, params: VehicleParams, limits: Limits) -> tuple[float, float]:
    """(lower, upper) of a check's signal; lower < 0 < upper."""
    comfort = {
        "lon_accel": (limits.min_lon_accel, limits.max_lon_accel),
        "lat_accel": (-limits.max_abs_lat_accel, limits.max_abs_lat_accel),
        "lon_jerk": (-limits.max_abs_lon_jerk, limits.max_abs_lon_jerk),
        "jerk": (-limits.max_abs_jerk, limits.max_abs_jerk),
        "yaw_rate": (-limits.max_abs_yaw_rate, limits.max_abs_yaw_rate),
        "yaw_accel": (-limits.max_abs_yaw_accel, limits.max_abs_yaw_accel),
    }
    if check.group == "comfort":
        return comfort[check.name]
    low, high = limit_bounds(params, limits)[FEASIBILITY_FAMILY[check.name]]
    return (-high, high) if check.name == "speed" else (low, high)  # speed's bound is on |v|


@dataclass(frozen=True)
class HistSignal:
    """A signal whose per-step distribution the report draws, with the check that bounds it."""

    name: str
    label: str
    check: str


HIST_SIGNALS = (
    HistSignal("lon_accel", "Longitudinal acceleration (filtered)", "comfort.lon_accel"),
    HistSignal("lon_jerk", "Longitudinal jerk (filtered)", "comfort.lon_jerk"),
    HistSignal("yaw_rate", "Yaw rate (filtered)", "comfort.yaw_rate"),
    HistSignal("curvature", "Curvature", "feasibility.curvature"),
    HistSignal("steering_rate", "Steering rate", "feasibility.steering_rate"),
)
HIST_BINS = 60


def hist_edges(signal: HistSignal, params: VehicleParams, limits: Limits) -> np.ndarray:
    """[HIST_BINS + 1] fixed bin edges spanning the bounds and 75 % of their span either side."""
    lower, upper = bounds(CHECK_BY_KEY[signal.check], params, limits)
    span = upper - lower
    return np.linspace(lower - 0.75 * span, upper + 0.75 * span, HIST_BINS + 1)


@dataclass
class PlanChecks:
    """The checks of B plans of one kind in one scenario.

    plan_index: [B] which plan (step) each row is; passed: check key or 'comfortable' / 'feasible' ->
    [B] bool; severity: check key -> [B] peak |signal| / bound (inf for a non-finite plan);
    series: check key -> [B', T] the signal per step of the B' finite plans (finite_rows [B']).
    """

    plan_index: np.ndarray
    passed: dict[str, np.ndarray]
    severity: dict[str, np.ndarray]
    series: dict[str, np.ndarray]
    finite_rows: np.ndarray

    @property
    def count(self) -> int:
        return len(self.plan_index)

    def worst(self) -> tuple[np.ndarray, np.ndarray]:
        """([B] the largest severity over the checks, [B] the index into CHECKS of that check)."""
        if self.count == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        table = np.stack([self.severity[c.key] for c in CHECKS], axis=-1)
        table = np.where(np.isnan(table), np.inf, table)
        return table.max(axis=-1), table.argmax(axis=-1)


def _ratio(values: np.ndarray, lower: float, upper: float) -> np.ndarray:
    """[B, T] signal -> [B] peak of value / upper (value >= 0) or value / lower (value < 0)."""
    r = np.where(values >= 0, values / upper, values / lower)
    return r.max(axis=-1) if r.shape[-1] else np.zeros(r.shape[:-1])


def feasibility_signals(d: Derivatives) -> dict[str, np.ndarray]:
    """The six feasibility signals by check name, each [B, T]."""
    return {
        "speed": d.speed,
        "lon_accel": d.accel_lon,
        "lon_jerk": d.jerk_lon,
        "lat_accel": d.accel_lat,
        "curvature": d.curvature,
        "steering_rate": d.steering_rate,
    }


def check_plans(
    poses: np.ndarray,
    start: np.ndarray,
    plan_index: np.ndarray,
    params: VehicleParams,
    limits: Limits,
    dt: float = PLAN_DT,
) -> PlanChecks:
    """Comfort and feasibility of plans poses [B, T, 3] from start states [B, 5], all at once.

    Non-finite plans (or starts) fail every check. T >= 4 (the comfort filters' minimum).
    """
    poses = np.asarray(poses, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    b = len(poses)
    if poses.ndim != 3 or poses.shape[-1] != 3 or start.shape != (b, 5):
        raise ValueError(f"poses must be [B, T, 3] and start [B, 5], got {poses.shape} and {start.shape}")
    if b and poses.shape[1] < MIN_STEPS:
        raise ValueError(
            f"plans must have at least {MIN_STEPS} poses for the comfort filters, got {poses.shape[1]}"
        )
    finite = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(start).all(axis=1)
    rows = np.flatnonzero(finite)
    passed = {k: np.zeros(b, dtype=bool) for k in [c.key for c in CHECKS] + list(OVERALL)}
    severity = {c.key: np.full(b, np.inf) for c in CHECKS}
    series: dict[str, np.ndarray] = {}
    if len(rows):
        p, s = poses[rows], start[rows]
        d = trajectory_derivatives(p, dt, params.wheelbase, start=s)
        comfort = comfort_from_signals(d.accel_lon, d.accel_lat, p[..., 2], dt, limits)
        feasibility = feasibility_from_derivatives(d, params, limits)
        for check in COMFORT_CHECKS:
            bound = comfort.checks[check.name]
            passed[check.key][rows] = bound.passed
            severity[check.key][rows] = _ratio(bound.values, bound.lower, bound.upper)
            series[check.key] = bound.values
        signals = feasibility_signals(feasibility.derivatives)
        for check in FEASIBILITY_CHECKS:
            passed[check.key][rows] = feasibility.violations[check.name].max(axis=-1) <= 1e-6
            severity[check.key][rows] = _ratio(signals[check.name], *bounds(check, params, limits))
            series[check.key] = signals[check.name]
        passed["comfortable"][rows] = comfort.comfortable
        passed["feasible"][rows] = feasibility.passed
    return PlanChecks(np.asarray(plan_index, dtype=np.int64), passed, severity, series, rows)


def start_states(
    track: np.ndarray, valid: np.ndarray, index: np.ndarray, dt: float, history: int = HISTORY
) -> np.ndarray:
    """States (x, y, yaw, speed, lon_accel) [B, 5] at track[index] from the poses up to each index.

    track: [L, 5] (x, y, yaw, vx, vy); valid: [L]; index: [B] (each valid). Speed and acceleration are
    the last values of `trajectory_derivatives` over the last `history` valid poses up to the index;
    with fewer than 3 such poses, speed is the velocity along the heading and acceleration 0.
    """
    index = np.asarray(index, dtype=np.int64)
    out = np.zeros((len(index), 5))
    if not len(index):
        return out
    here = track[index]
    out[:, :3] = here[:, :3]
    out[:, 3] = here[:, 3] * np.cos(here[:, 2]) + here[:, 4] * np.sin(here[:, 2])
    positions = np.arange(len(valid))
    last_invalid = np.maximum.accumulate(np.where(valid, -1, positions))
    run = (positions - last_invalid)[index]  # valid poses ending at each index
    length = np.minimum(run, history)
    for m in range(3, history + 1):
        rows = np.flatnonzero(length == m)
        if not len(rows):
            continue
        windows = track[index[rows, None] + np.arange(-m + 1, 1)[None], :3]  # [n, m, 3]
        d = trajectory_derivatives(windows, dt)
        out[rows, 3] = d.speed[:, -1]
        out[rows, 4] = d.accel_lon[:, -1]
    return out


def plan_starts(r: Rollout) -> np.ndarray:
    """[P, 5] (x, y, yaw, speed, lon_accel) the raw and refined plans are checked from: the driven ego's
    centre pose at each plan's step with the vehicle's recorded speed and acceleration there (its
    `driven` state, what the planner started from); for a rollout that did not record it, speed and
    acceleration estimated from the driven poses up to that step (`start_states`)."""
    if r.driven is None:
        track, valid, index = ego_history_track(r)
        return start_states(track, valid, index, r.dt)
    p = r.num_plans
    return np.column_stack([r.ego[:p, :3], r.driven[:p, :2]])


def ego_history_track(r: Rollout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(track [L, 5], valid [L], index [P]): the driven ego written over the logged one, indexed by
    the plans' steps; the log's poses before the run are the ego's history there."""
    length = max(len(r.expert_track), int(r.steps.max()) + 1 if len(r.steps) else 0)
    track = np.zeros((length, 5))
    valid = np.zeros(length, dtype=bool)
    track[: len(r.expert_track)] = r.expert_track
    valid[: len(r.expert_valid)] = r.expert_valid
    track[r.steps] = r.ego
    valid[r.steps] = True
    return track, valid, r.steps[: r.num_plans]


def expert_plans(r: Rollout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The expert's plan at each step where its next T poses are all logged.

    Returns (plan_index [E], poses [E, T, 3], start [E, 5]); expert plan at step k =
    expert_track[steps[k] + 1 : steps[k] + 1 + T], the track measured as nuPlan measures logged
    motion (`measured_track`: its pose jitter filtered) so that the jitter is not scored as driving.
    """
    t = r.horizon
    if not r.has_expert or r.num_plans == 0:
        return np.zeros(0, np.int64), np.zeros((0, t, 3)), np.zeros((0, 5))
    at = r.steps[: r.num_plans]
    window = at[:, None] + 1 + np.arange(t)[None]  # [P, T]
    fits = (window[:, -1] < len(r.expert_track)) & (at < len(r.expert_track))
    ok = np.zeros(r.num_plans, dtype=bool)
    ok[fits] = r.expert_valid[window[fits]].all(axis=1) & r.expert_valid[at[fits]]
    rows = np.flatnonzero(ok)
    track = measured_track(r.expert_track, r.expert_valid, r.dt)
    poses = track[window[rows], :3]
    start = start_states(track, r.expert_valid, at[rows], r.dt)
    return rows, poses, start


@dataclass
class ScenarioChecks:
    """Every plan kind of one scenario, plus what refinement moved.

    kinds: kind -> PlanChecks (expert absent without a logged ego); displacement_mean /
    displacement_max: [P] per plan, the mean / largest distance (m) between raw and refined poses
    (NaN for a non-finite plan); statuses: refiner status counts; refined_differs: see Rollout.
    """

    kinds: dict[str, PlanChecks]
    displacement_mean: np.ndarray
    displacement_max: np.ndarray
    statuses: Counter
    refined_differs: bool
    signals: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """kind -> histogram signal name -> [B', T] values (for the distributions)."""

    @property
    def ranked_kind(self) -> str:
        """The kind whose violations rank scenarios: refined when refinement ran, else raw."""
        return "refined" if self.refined_differs else "raw"


def check_rollout(r: Rollout, params: VehicleParams, limits: Limits) -> ScenarioChecks:
    """All checks of one rollout (vectorised over its plans)."""
    start = plan_starts(r)
    plan_index = np.arange(r.num_plans)
    raw = check_plans(r.raw, start, plan_index, params, limits)
    differs = r.refined_differs
    refined = check_plans(r.plans, start, plan_index, params, limits) if differs else raw
    kinds = {"raw": raw, "refined": refined}
    if r.has_expert:
        rows, poses, expert_start = expert_plans(r)
        kinds["expert"] = check_plans(poses, expert_start, rows, params, limits)
    gap = np.hypot(*(np.asarray(r.raw[..., :2], np.float64) - r.plans[..., :2]).transpose(2, 0, 1))  # [P, T]
    with np.errstate(invalid="ignore"):
        mean = gap.mean(axis=-1) if gap.shape[-1] else np.zeros(r.num_plans)
        peak = gap.max(axis=-1) if gap.shape[-1] else np.zeros(r.num_plans)
    signals = {
        k: {s.name: v.series.get(s.check, np.zeros((0, r.horizon))) for s in HIST_SIGNALS}
        for k, v in kinds.items()
    }
    return ScenarioChecks(kinds, mean, peak, Counter(r.statuses.tolist()), differs, signals)


def signal_series(
    r: Rollout, plan: int, check_key: str, params: VehicleParams, limits: Limits
) -> dict[str, np.ndarray]:
    """kind -> [T] the check's signal along plan `plan` of each kind (expert only where logged)."""
    start = plan_starts(r)[plan : plan + 1]
    out = {}
    for kind, poses in (("raw", r.raw), ("refined", r.plans)):
        c = check_plans(poses[plan : plan + 1], start, np.array([plan]), params, limits)
        if len(c.finite_rows):
            out[kind] = c.series[check_key][0]
    rows, poses, expert_start = expert_plans(r)
    hit = np.flatnonzero(rows == plan)
    if len(hit):
        c = check_plans(poses[hit], expert_start[hit], rows[hit], params, limits)
        if len(c.finite_rows):
            out["expert"] = c.series[check_key][0]
    return out


def rate(passed: int, total: int) -> float | None:
    """passed / total, None for no plans."""
    return passed / total if total else None


def is_number(x: object) -> bool:
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, bool)
        and math.isfinite(float(x))
    )
