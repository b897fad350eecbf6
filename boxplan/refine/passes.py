"""The refiner's SQP passes: the first pass's linearisation along the raw path, the passes that
re-linearise around the previous solution, and how each plan's pass is chosen.

The first QP is linearised along the raw path (`path.py`): the car is predicted along it from its
state under the longitudinal limits, the tracking frames are matched there and the limits linearised
along the path's tangents at the predicted speed (the raw yaw is read only where the plan stops: a
network's raw heading can be far from where its positions go). Each further pass re-linearises around the previous
solution (heading, speed, how the heading turns with the velocity: `RefineProblem.relinearise`) and
matches the tracking frames to its positions; the solver starts from the previous solution. Each
plan keeps the pass whose solution breaks its limits least when they are linearised around its own
heading (`self_violation`); with more than one pass a plan is SOLVED only when that is within
SELF_TOLERANCE, so that the limits measured on its poses hold, and a plan whose pass is within it
skips the passes left, as does one whose last pass gained little (STALL).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from boxplan.kinematics.compiled import wrap
from boxplan.refine.path import RawPath, Tracking, predict_progress, stopping_progress
from boxplan.refine.problem import FAMILIES, Bounds, PlanValues, RefineProblem, no_coupling

SELF_TOLERANCE = np.array([0.025, 0.025, 0.05, 0.025, 0.025, 0.05])
"""Per family (problem.FAMILIES; m/s, m/s^2, m/s^3): how far a solution may break its limits linearised
around its own heading and speed and still be SOLVED (half the tolerances the measured limits are
tested with, 0.05 m/s^2 and 0.1 m/s^3, to leave room for the measurement's finite differences)."""

CURVATURE = FAMILIES.index("curvature")
LOCK_FIRST = 1e6
"""Added to the merit of a pass whose curvature is beyond SELF_TOLERANCE: on a path tighter than the
steering lock some limit must give, and the lock is the one a car cannot exceed at all (a pass that
holds it ranks before any that does not, whatever their other limits)."""

STALL = 0.9
"""A pass whose merit (own-heading excess over SELF_TOLERANCE) is above this fraction of the best so far
ends the passes for that plan: on plans whose limits cannot be met from the initial state the merit
stays put from pass to pass, and the later passes only cost time."""


@dataclass
class Solve:
    """One plan's solve: x [n] or None, iterations and status, seconds, which solver gave x."""

    x: np.ndarray | None
    iterations: int
    status: int
    seconds: float
    solver: str


Solver = Callable[[PlanValues, np.ndarray, np.ndarray, np.ndarray], list[Solve]]
"""A back end as the passes call it: (vals, todo, last, warm) -> one Solve per plan of todo."""


@dataclass
class PassResult:
    """One SQP pass over the batch: solutions [B, n], statuses [B], solvers, and the linearisation."""

    x: np.ndarray
    status: np.ndarray
    solver: list[str]
    theta: np.ndarray
    coupling: np.ndarray
    bounds: Bounds


@dataclass
class PassQP:
    """One SQP pass's QPs, as `QPRefiner.refine(..., trace=[])` records them: the plans solved in it
    `plans` [P] (indices into the batch) and, for the whole batch, the QP data beyond (raw, x0):
    tracking, theta [B, T+1], vref [B, T], coupling [B, COUPLING_ROWS, T+1], the warm-start control
    points [B, T+3, 2] the solutions are offsets from, the solutions x [B, n] and which exist ok [B]."""

    plans: np.ndarray
    tracking: Tracking
    theta: np.ndarray
    vref: np.ndarray
    coupling: np.ndarray
    points: np.ndarray
    x: np.ndarray
    ok: np.ndarray
    problem: RefineProblem | None = None
    """The problem these QPs are of when it is not the refiner's own (`QPRefiner.hard`'s: plans that
    brake harder than comfort)."""


@dataclass
class Passes:
    """The outcome of the passes, per plan its chosen pass's: solutions x [B, n], ok [B] (some pass
    solved it), status [B] (the solver's code; a plan no pass solved: its first pass's), solver [B],
    theta [B, T+1], coupling, bounds (its linearisation), the last pass's values (the warm-start
    points are every pass's), iterations and seconds [B] over all passes, and relaxed [B]: solved,
    but beyond SELF_TOLERANCE linearised around its own heading."""

    x: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    solver: list[str]
    theta: np.ndarray
    coupling: np.ndarray
    bounds: Bounds
    vals: PlanValues
    iterations: np.ndarray
    seconds: np.ndarray
    relaxed: np.ndarray


def take(passes: list[PassResult], chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray, np.ndarray, Bounds]:
    """Each plan's arrays from its `chosen` [B] pass: (x, status, solver, theta, coupling, bounds)."""
    if np.all(chosen == len(passes) - 1):  # one pass, or every plan's best is the last
        p = passes[-1]
        return p.x, p.status, p.solver, p.theta, p.coupling, p.bounds
    rows = np.arange(len(chosen))

    def pick(arrays: list[np.ndarray]) -> np.ndarray:
        return np.stack(arrays)[chosen, rows]

    bounds = Bounds(*(pick([getattr(p.bounds, f) for p in passes]) for f in ("lo", "hi", "beta")))
    solver = [passes[c].solver[b] for b, c in enumerate(chosen)]
    return (
        pick([p.x for p in passes]), pick([p.status for p in passes]), solver,
        pick([p.theta for p in passes]), pick([p.coupling for p in passes]), bounds,
    )  # fmt: skip



def first_pass(
    problem: RefineProblem, raw: np.ndarray, ego: np.ndarray
) -> tuple[RawPath, np.ndarray, Tracking, np.ndarray, np.ndarray, np.ndarray]:
    """The raw plans' paths and the first pass's linearisation, for raw [B, T, 3] and ego [B, 5]:
    (paths, predicted progress [B, T], tracking, theta [B, T+1], vref [B, T], coupling
    [B, COUPLING_ROWS, T+1]: no turn with the velocity, the lateral-jerk row's braking term at the
    predicted acceleration, straight: a_n = 0).

    The car is predicted along each path by chasing the raw progress under the longitudinal limits
    (`path.predict_progress`); the tracking frames are matched there, and the limits are linearised
    along the path's tangents there at the predicted speed, turned from the ego's yaw (knot 0) no
    faster than kappa_max per metre of predicted travel (a car at rest cannot set off sideways). The raw yaw is
    read only where the plan stops (`path.STOP_KNOTS`): elsewhere a network's raw heading can be far
    (0.3 rad and more) from where its positions go.
    """
    lim = problem.limits
    path = RawPath.of(raw, ego, problem.dt)
    path.progress = np.maximum(path.progress, stopping_progress(path, ego, lim.a_min, lim.j_lon, lim.v_max))
    progress, speed, accel = predict_progress(path, ego, lim.a_min, lim.a_max, lim.j_lon, lim.v_max)
    tracking = path.at(progress)
    theta = np.empty((len(raw), problem.horizon + 1))
    _drivable_headings(np.ascontiguousarray(ego[:, 2]), tracking.heading, progress, lim.kappa_max, theta)
    coupling = problem.jerk_terms(accel, np.zeros_like(accel), speed, no_coupling(len(raw), problem.horizon))
    return path, progress, tracking, theta, speed, coupling


def self_violation(
    problem: RefineProblem, x: np.ndarray, vals: PlanValues, x0: np.ndarray, theta: np.ndarray, vref: np.ndarray, ok: np.ndarray,
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """[B] largest limit excess of solutions x [B, n], linearised at their own heading and speed,
    as a multiple of SELF_TOLERANCE (<= 1: within it), LOCK_FIRST added where the curvature is
    beyond it; that linearisation (headings, speeds, coupling: `RefineProblem.relinearise`),
    which the next SQP pass uses; and the solutions' knot positions [B, T, 2]."""
    pb = problem
    sig = pb.knot_signals(pb.control_points(x, vals.points))
    excess, *relinearised = pb.relinearise(sig["velocity"], sig["accel"], x0, theta, vref, ok, SELF_TOLERANCE)
    lock = excess[:, CURVATURE]
    return np.where(lock > 1.0, LOCK_FIRST + lock, excess.max(axis=1)), tuple(relinearised), sig["positions"]


def sqp(
    problem: RefineProblem, raw: np.ndarray, ego: np.ndarray, x0: np.ndarray, solve: Solver, sqp_passes: int,
    soft: bool = True, trace: list[PassQP] | None = None,
) -> Passes:
    """The SQP passes over a batch: raw [B, T, 3], ego [B, 5], x0 [B, 6] (`qp.initial_state`);
    solve(vals, todo, last, warm) the back end (plans `todo` of `vals`, starting from `last` [B, n]
    where `warm` [B]) -> one `Solve` per plan of todo. trace: each pass's `PassQP` appended."""
    B, pb = raw.shape[0], problem
    base = pb.base_points(raw[..., :2], x0)  # shared by every pass
    path, progress, tracking, theta, vref, coupling = first_pass(pb, raw, ego)
    iters, seconds = np.zeros(B, dtype=np.int64), np.zeros(B)
    first_status = np.zeros(B, dtype=np.int64)  # a plan that no pass solves reports its first
    # Each plan keeps the pass whose solution breaks its limits least when they are linearised
    # around its own heading and speed (an SQP iterate can move away: on a U-turn tighter than the
    # minimum radius the third pass's heading is 0.17 rad off its linearisation's).
    passes: list[PassResult] = []
    best, chosen = np.full(B, np.inf), np.full(B, -1)
    done = np.zeros(B, dtype=bool)  # settled (holds its own limits) or stalled (a pass did not help)
    last, last_ok = np.zeros((B, pb.n)), np.zeros(B, dtype=bool)
    relinearised = (theta, vref, coupling)  # set by each pass's merit before the next reads it
    matched = progress
    for sqp_pass in range(sqp_passes):
        if sqp_pass > 0:
            if done.all():
                break
            theta, vref, coupling = relinearised  # around `last`, from the merit of the pass before
            if not np.array_equal(matched, progress):
                progress, tracking = matched, path.at(matched)
        # The warm-start points depend on (raw, x0) only: every pass shares them, so the solutions
        # of all passes are read with the same `vals.points`.
        vals = pb.values(raw[..., :2], x0, tracking, theta, vref, soft=soft, coupling=coupling, base=base)
        x, x_ok, status, solver = np.zeros((B, pb.n)), np.zeros(B, dtype=bool), np.zeros(B, dtype=np.int64), ["clamp"] * B
        todo = np.flatnonzero(~done)
        # Later passes start from the previous pass's solution (same warm-start points).
        for b, r in zip(todo, solve(vals, todo, last, last_ok)):
            iters[b] += r.iterations
            seconds[b] += r.seconds
            status[b], solver[b] = r.status, r.solver
            if r.x is not None:
                x[b], x_ok[b] = r.x, True
            elif sqp_pass == 0:
                first_status[b] = r.status
        last, last_ok = x, x_ok
        # One pass is one QP, taken as it is; with more, each plan keeps its best pass.
        merit, positions = np.zeros(B), None
        if sqp_passes > 1:
            merit, relinearised, positions = self_violation(pb, x, vals, x0, theta, vref, x_ok)
        merit = np.where(x_ok, merit, np.inf)
        better = x_ok & (merit <= best)
        if sqp_pass > 0:  # re-linearising again will not help a plan whose last pass gained little
            done |= ~better | (merit > STALL * best)
        best[better], chosen[better] = merit[better], sqp_pass
        passes.append(PassResult(x, status, solver, theta, coupling, vals.bounds))
        if trace is not None:
            trace.append(PassQP(todo, tracking, theta, vref, coupling, vals.points, x, x_ok))
        done |= best <= 1.0
        if positions is not None and sqp_pass + 1 < sqp_passes and not done.all():
            # The next pass's tracking frames, matched to these solutions (only when there is one).
            matched = np.where(x_ok[:, None], path.match(positions), progress)
    ok = chosen >= 0
    xs, status, solver, theta_out, coupling_out, bounds_out = take(passes, np.where(ok, chosen, 0))
    status = np.where(ok, status, first_status)
    solver = [s if good else "clamp" for s, good in zip(solver, ok)]
    return Passes(xs, ok, status, solver, theta_out, coupling_out, bounds_out, vals, iters, seconds, ok & (best > 1.0))


@njit(cache=True)
def _drivable_headings(ego_yaw, heading, progress, kappa_max, theta) -> None:  # noqa: ANN001
    """theta [B, T+1] <- the ego's yaw [B], then the path headings [B, T] each turned from the one before
    by at most kappa_max times the progress [B, T] made in between."""
    B, T = heading.shape
    for p in range(B):
        theta[p, 0] = ego_yaw[p]
        s_prev = 0.0
        for k in range(T):
            step = kappa_max * max(progress[p, k] - s_prev, 0.0)
            turn = heading[p, k] - theta[p, k]
            turn = wrap(turn)
            theta[p, k + 1] = theta[p, k] + min(max(turn, -step), step)
            s_prev = progress[p, k]
