"""QPRefiner: every raw plan made drivable by one small QP (a few, with SQP passes).

The QP (variables, limits, cost) is `problem.RefineProblem`; its readable twin is
`reference.CvxpyRefineQP`; DESIGN.md beside this file says why it is formulated so. Three solvers
take it, all set up once per horizon (the patterns are fixed; P, the limit rows, q and the bounds
change per plan):
- backend="interior" (the default, the hot path): `interior.solve_plans`, a banded primal-dual
  interior point compiled with numba, on the plan's cost band and one-sided forms (H, b).
- backend="osqp": OSQP 1.x (`backends.OsqpBackend`).
- backend="piqp": piqp's sparse interior point (`backends.PiqpBackend`).
When the unconstrained optimum (one banded solve with the plan's P) already holds every limit it is the
QP's solution and no solver is called (solver_status NOT_CALLED).

A failed solve gets one restart with another method on the same QP: piqp after the interior point or
OSQP (a cold OSQP restart rescued none of the plans whose warm solve ran out of iterations), OSQP after
piqp; except when OSQP stopped on its time limit (the control loop's budget is spent). A second
failure hands back the raw plan through `fallback.kinematic_clamp`. The control path never raises on
a bad solve; bad input (wrong shape, non-finite) raises ValueError before any solve.

The SQP passes (default 3) and how each plan's pass is chosen: `passes.py`. The outputs:
`result.RefinedTrajectory`; a single plan [T, 3] comes back as B = 1 (`item(0)` or index [0]).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from numba import njit

from boxplan.kinematics import trajectory_derivatives
from boxplan.kinematics.compiled import wrap
from boxplan.kinematics.derivatives import DEFAULT_SPEED_EPS
from boxplan.kinematics.limits import limit_bounds
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.refine import interior
from boxplan.refine.backends import OSQP_TIME_LIMIT, PIQP_FAILED, PIQP_SOLVED, OsqpBackend, PiqpBackend
from boxplan.refine.fallback import kinematic_clamp
from boxplan.refine.passes import Passes, PassQP, Solve, first_pass, sqp
from boxplan.refine.path import Tracking, braking_progress
from boxplan.refine.problem import FAMILIES, PlanValues, RefineProblem, RefineWeights
from boxplan.refine.result import NOT_CALLED, RefinedTrajectory, RefineStatus
from boxplan.refine.violations import measured_violations

BACKENDS = ("interior", "osqp", "piqp")
"""The primary solvers `QPRefiner(backend=...)` takes; the restart after a failure is piqp (OSQP for piqp)."""
INTERIOR_SCREEN_MARGIN = 4.0
"""A limit family whose rows have more than this to spare at the interior point's start (compliance-scaled
units) is left out of the solve, and put back if the solution breaks it (`interior.solve_one`: the
answer is the whole QP's either way). A smaller margin leaves more out and re-solves more often; a
larger one keeps more rows in every iteration (bench/refine.py measures the interior point's time)."""
INTERIOR_TOLERANCES = dict(tol_p=1e-5, tol_d=1e-8, tol_gap=1e-6)
"""Stopping rule of the interior-point back end (`interior.solve_one`). The complementarity gap is the
one that sets the position error: along the raw path the cost is soft (`RefineWeights.along`), so a
small gap still leaves the progress loosely pinned; bench/refine.py measures the error against a
tight solve."""

MEASURED_TOLERANCE = 1e-6
"""The measured limit excess (each limit's unit) within which a plan holds its limits: the feasibility
metric's own (`boxplan.eval.metrics.feasibility`)."""
RELAXED_TOLERANCE = 1e-3
"""A linearised limit broken by more than this at the solution (compliance-scaled row units, about the
limit's own unit): the QP relaxed it."""

RETRACK_ROUNDS = 4
"""Times a plan still SOLVED_RELAXED is refined again with its own solution as the raw plan: a raw path
that loops or jogs sideways leaves the SQP passes far from where they linearised, and a solution that
is close to drivable, tracked again and linearised where it is, settles (on recorded closed-loop states
the refined plans feasible from the driven state went from 87.8 to 95 % in roundabout-v0, 84 to 95 % on a
nuScenes log)."""

HARD_BRAKING_GAP = 1.0
"""m. A raw plan whose progress falls this far behind the car braking at the comfort bounds asks to brake
harder than comfort allows (`QPRefiner.brakes_beyond_comfort`): it is refined at the vehicle's hard
braking bounds. Less would let a raw plan's jitter at a stop call for hard braking."""
HARD_BRAKING_SPEED = 1.0
"""m/s. Below this the car is all but stopped: no plan from there needs hard braking (a raw plan that
backs up from rest is refined to a stop anyway)."""

SPEED_FOR_HEADING = 0.3
"""m/s. Below about this speed the output heading blends back to the reference heading."""
CURVATURE_EPS = DEFAULT_SPEED_EPS
"""m/s, the regulariser of the measured curvature (`boxplan.kinematics.derivatives.curvature_of`)."""
SPEED_FOR_LIMITED_HEADING = 0.75
"""m/s. Below this speed the output heading turns no faster than the steering lock and rate allow, a
share of them growing to all at twice it (`_driven`). At 0.5 m/s, stops (the yield guard makes many)
broke the measured steering rate at 0.7-1.1 m/s, where the velocity's direction still swings with
centimetres of sideways motion; at 1.0 the heading jumped where the rule ends on a 2 m/s U-turn."""
HEADING_LIMIT_SHARE = 0.6
"""The share of the steering lock and steering rate the output heading may use below SPEED_FOR_LIMITED_HEADING."""
HEADING_RATE_SHARE = 0.89
"""Above twice SPEED_FOR_LIMITED_HEADING the heading's turn changes by at most this share of the steering
rate's step (the share the QP's lateral-jerk rows aim at: 1 - margin - MEASURED_MARGIN) while it closes
an offset from the velocity's heading or while the velocity turns faster than that."""
HEADING_LEASH = 0.3
"""rad. The most the heading lags the velocity's where the velocity turns faster than the steering rate
allows (a relaxed plan): beyond it the heading follows the velocity's turn, so it never drifts off the
way the car moves."""


class HeadingRule(NamedTuple):
    """How `_driven` turns the output heading (speeds m/s, curvatures 1/m, dt s): below hold_speed the
    heading blends back to the last one that moved faster; below limit_speed it turns per metre by at
    most kappa_cap and changes that turn by at most kappa_step a step, share of both growing to all of
    them at twice limit_speed."""

    hold_speed: float
    limit_speed: float
    share: float
    kappa_cap: float
    kappa_step: float
    turn_rate: float
    leash: float
    dt: float

    @classmethod
    def of(cls, params: VehicleParams, limits: Limits, dt: float) -> HeadingRule:
        """The refiner's rule for this vehicle (module constants SPEED_FOR_HEADING and after)."""
        share = HEADING_LIMIT_SHARE
        rate = limits.max_steering_rate * dt / params.wheelbase  # the turn's change a step at the steering rate
        return cls(SPEED_FOR_HEADING, SPEED_FOR_LIMITED_HEADING, share, share * params.kappa_max, share * rate,
                   HEADING_RATE_SHARE * rate, HEADING_LEASH, dt)


class DrivenSignals(NamedTuple):
    """`_driven`'s outputs, each [B, T]: heading (rad), speed (m/s), longitudinal acceleration (m/s^2)."""

    yaw: np.ndarray
    speed: np.ndarray
    accel_lon: np.ndarray

    @classmethod
    def empty(cls, batch: int, horizon: int) -> DrivenSignals:
        return cls(np.empty((batch, horizon)), np.empty((batch, horizon)), np.empty((batch, horizon)))


def _check_input(raw: np.ndarray, ego_state: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate and batch the inputs: raw [T, 3] or [B, T, 3], ego_state [S] or [B, S] with S = 5 or 6.
    Returns (raw [B, T, 3], ego [B, 5], curvature [B]: the sixth column, or zeros without one)."""
    raw = np.asarray(raw, dtype=np.float64)
    ego = np.asarray(ego_state, dtype=np.float64)
    if raw.ndim == 2:
        raw = raw[None]
    if raw.ndim != 3 or raw.shape[1:] != (horizon, 3):
        raise ValueError(f"raw must have shape [T, 3] or [B, T, 3] with T = {horizon} (x, y, yaw), got {np.shape(raw)}")
    if ego.ndim == 1:
        ego = np.repeat(ego[None], raw.shape[0], axis=0)  # a copy: the caller's array is never aliased
    if ego.ndim != 2 or ego.shape[0] != raw.shape[0] or ego.shape[1] not in (5, 6):
        raise ValueError(
            f"ego_state must have shape [5] or [B, 5] = [{raw.shape[0]}, 5] (x, y, yaw, speed, lon_accel), "
            f"or 6 columns with curvature (1/m) last, got {np.shape(ego_state)}"
        )
    if not np.isfinite(raw).all():
        raise ValueError("raw contains non-finite values (NaN or inf); expected finite [B, T, 3] poses")
    if not np.isfinite(ego).all():
        raise ValueError("ego_state contains non-finite values (NaN or inf); expected finite [B, 5] or [B, 6]")
    curvature = ego[:, 5].copy() if ego.shape[1] == 6 else np.zeros(len(ego))
    return raw, np.array(ego[:, :5]), curvature  # copies: the caller's array is never aliased


def initial_state(ego: np.ndarray, curvature: np.ndarray | None = None) -> np.ndarray:
    """Ego state [B, 5] (x, y, yaw, speed, lon_accel) and its path's curvature [B] (1/m; None: 0)
    -> QP knot 0 [B, 6] (p, v, a).

    a_0 is lon_accel along the heading plus speed^2 curvature across it: a car that is steering
    starts its plan on the turn it is in, not straight ahead.
    """
    out = np.empty((len(ego), 6))
    kappa = np.zeros(len(ego)) if curvature is None else np.ascontiguousarray(curvature, dtype=np.float64)
    _initial_state(np.ascontiguousarray(ego, dtype=np.float64), kappa, out)
    return out


@njit(cache=True)
def _initial_state(ego, curvature, out) -> None:  # noqa: ANN001
    """out [B, 6] <- `initial_state` of ego [B, 5] and curvature [B]."""
    for p in range(ego.shape[0]):
        c, s = np.cos(ego[p, 2]), np.sin(ego[p, 2])
        lateral = ego[p, 3] * ego[p, 3] * curvature[p]
        out[p, 0], out[p, 1] = ego[p, 0], ego[p, 1]
        out[p, 2], out[p, 3] = ego[p, 3] * c, ego[p, 3] * s
        out[p, 4], out[p, 5] = ego[p, 4] * c - lateral * s, ego[p, 4] * s + lateral * c


class QPRefiner:
    """Refine raw plans under kinematic-bicycle limits with a QP set up once (module docstring).

    params, limits: the vehicle and its limits; horizon: T steps of dt seconds; weights: the cost;
    sqp_passes: 1 linearises the limits along the raw path (`first_pass`), 2 and 3 re-linearise around
    the previous solution (heading, speed, the heading's turn with the velocity, and the tracking frames
    matched to its positions) and solve again (the solver starting from the previous solution); each
    plan keeps its best pass, and is SOLVED only when that pass holds its limits linearised around its
    own heading (`passes.SELF_TOLERANCE`; with 1 pass, SOLVED speaks of the one QP's linearisation);
    time_limit: seconds per OSQP solve; max_iter: OSQP iterations before the plan goes to the restart
    (piqp, whose interior point needs tens where ADMM stalls); rho: OSQP's ADMM step in the scaled
    problem (reset before a solve when the last one adapted it); eps: OSQP's absolute tolerance (scaled
    rows); interior_max_iter: interior-point iterations before the restart (Mehrotra's steps can stall
    on a near-degenerate plan; each costs far less than the piqp restart); backend: "interior" (the hot
    path), "osqp" or "piqp"; soft: False makes every limit hard (diagnostics only, OSQP or piqp: the QP
    can then be infeasible, and the refiner falls back); margin: the fraction every bound is pulled
    inside its limit (grown in from t0, `problem.LimitValues.inside`); hard_braking: plans whose raw plan
    brakes harder than comfort are refined at the vehicle's hard braking bounds (`QPRefiner.hard`; off by
    default, see DESIGN.md).
    """

    def __init__(
        self,
        params: VehicleParams = VehicleParams(),
        limits: Limits = Limits(),
        horizon: int = 80,
        dt: float = 0.1,
        weights: RefineWeights = RefineWeights(),
        sqp_passes: int = 3,
        time_limit: float = 0.1,
        *,
        rho: float = 3e-4,
        eps: float = 2e-6,
        max_iter: int = 500,
        interior_max_iter: int = 100,
        backend: str = "interior",
        soft: bool = True,
        margin: float = 0.01,
        hard_braking: bool = False,
    ) -> None:
        if not 0.0 <= margin < 0.5:
            raise ValueError(f"margin must be in [0, 0.5), got {margin}")
        if sqp_passes not in (1, 2, 3):
            raise ValueError(f"sqp_passes must be 1, 2 or 3, got {sqp_passes}")
        if not time_limit > 0:
            raise ValueError(f"time_limit must be > 0 seconds, got {time_limit}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "interior" and not soft:
            raise ValueError("soft=False (hard limits, for diagnostics) needs backend 'osqp' or 'piqp'")
        self.params, self.limits = params, limits
        self.horizon, self.dt = int(horizon), float(dt)
        self.sqp_passes, self.rho, self.soft = sqp_passes, float(rho), soft
        self.backend, self.max_iter, self.interior_max_iter = backend, int(max_iter), int(interior_max_iter)
        # The QP aims `margin` inside every limit (grown in from t0, so that the limit itself stays
        # reachable): a plan that rides a bound (braking at exactly -4.05 m/s^2) would fail nuPlan's
        # strict comparisons after the last rounding.
        self.margin = float(margin)
        self.problem = RefineProblem(self.horizon, self.dt, params, limits, weights, margin=self.margin)
        settings = dict(
            verbose=False,
            # Absolute only: a relative dual tolerance scales with |q|, which the raw plan's jitter
            # makes large, and let solves stop early (measured).
            eps_abs=eps,
            eps_rel=0.0,
            polishing=False,
            warm_starting=True,
            max_iter=self.max_iter,
            time_limit=time_limit,
            # Rows are compliance-scaled by hand (problem.py); Ruiz scaling on top took 10-20x more
            # iterations (measured).
            scaling=0,
            check_termination=5,
            check_dualgap=False,
            adaptive_rho_interval=25,
            rho=self.rho,
        )
        vals = self._setup_values()
        self.osqp = OsqpBackend(self.problem, vals, settings)
        self.piqp = PiqpBackend(self.problem, vals, soft=soft)  # the primary solver or the restart
        self._cols = np.ascontiguousarray(self.problem.form_cols[: self.horizon], dtype=np.int64)  # per knot
        w = self.problem.weights
        self._interior = interior.Settings(
            w.slack, w.slack_quadratic, self.interior_max_iter, **INTERIOR_TOLERANCES, margin=INTERIOR_SCREEN_MARGIN
        )
        # Plans whose raw plan brakes harder than comfort: the same refiner at the hard braking bounds.
        self.hard: QPRefiner | None = None
        if backend == "interior":
            self._warm_up(vals)
        if hard_braking:
            self.hard = QPRefiner(
                params, limits.hard_braking(), horizon, dt, weights, sqp_passes, time_limit, rho=rho, eps=eps,
                max_iter=max_iter, interior_max_iter=interior_max_iter, backend=backend, soft=soft, margin=margin,
                hard_braking=False,
            )  # fmt: skip

    # ----------------------------------------------------------------- solver plumbing
    def _setup_values(self) -> PlanValues:
        """A straight plan's values: what the solvers are set up with (the pattern is what matters)."""
        T = self.horizon
        raw = np.stack((np.arange(1, T + 1) * self.dt, np.zeros(T)), axis=-1)[None]
        x0 = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
        tracking = Tracking(raw.copy(), np.zeros((1, T)), np.ones((1, T)), np.zeros((1, T)))
        return self.problem.values(raw, x0, tracking, np.zeros((1, T + 1)), np.ones((1, T)), soft=self.soft)

    def _warm_up(self, vals: PlanValues) -> None:
        """Load (or, in a fresh checkout, compile: about 10 s) the interior point's machine code now, so
        that the first plan of a control loop does not wait for it: the set-up plan through the batch call."""
        self._solve_many(vals, np.zeros(1, dtype=np.int64), np.zeros((1, self.problem.n)), np.zeros(1, dtype=bool))
        self.refine(np.stack((np.arange(1, self.horizon + 1) * self.dt * 5.0, np.zeros(self.horizon), np.zeros(self.horizon)), -1),
                    np.array([0.0, 0.0, 0.0, 5.0, 0.0]))  # the set-up's other compiled passes

    def check_pattern(self, P=None, A=None) -> None:  # noqa: ANN001
        """Raise PatternMismatch unless P / A have exactly the OSQP back end's set-up pattern."""
        self.osqp.check_pattern(P, A)

    def write(self, q: np.ndarray, Px: np.ndarray, Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:  # noqa: E741
        """Write one plan's values into the OSQP back end (Px and Ax in their fixed CSC orders)."""
        self.osqp.write(q, Px, Ax, l, u)

    def _solve_many(self, vals: PlanValues, todo: np.ndarray, last: np.ndarray, warm: np.ndarray) -> list[Solve]:
        """Plans `todo` of `vals`, starting from `last` [B, n] where `warm` [B]. A plan whose unconstrained
        optimum holds every row has it as its solution (no solver call); the interior point takes the
        others in one compiled call (each plan's seconds: the call's time shared by iterations), OSQP and
        piqp one by one."""
        t0 = time.perf_counter()
        pb, P = self.problem, len(todo)
        q, band, Hk, bk = self._knot_rows(vals, todo)
        if self.backend != "interior":
            x_free = pb.unconstrained(q, band)
            holds = interior.rows_hold(Hk, self._cols, bk, x_free)
            free = np.zeros((P, pb.n))
            free[:, : pb.n_x] = x_free
            checked = (time.perf_counter() - t0) / P
            return [
                Solve(free[i], 0, NOT_CALLED, checked, "none") if holds[i]
                else self._solve_one(vals, plan, last[plan] if warm[plan] else None)
                for i, plan in enumerate(todo)
            ]  # fmt: skip
        n_x = pb.n_x
        x = np.empty((P, pb.n))
        status, count = np.empty(P, dtype=np.int64), np.empty(P, dtype=np.int64)
        start = last[todo, :n_x] if len(todo) != len(last) else last[:, :n_x]
        interior.solve_plans(band, q, Hk, self._cols, bk, pb.cost_scale, self._interior, start, warm[todo], x, status, count)
        elapsed = time.perf_counter() - t0
        share = [elapsed] if P == 1 else elapsed * (count + 1) / (count + 1).sum()
        out = []
        for i, plan in enumerate(todo):
            if status[i] == interior.NOT_CALLED:
                out.append(Solve(x[i], 0, NOT_CALLED, float(share[i]), "none"))
            elif status[i] == interior.SOLVED and np.isfinite(x[i]).all():
                out.append(Solve(x[i], int(count[i]), int(status[i]), float(share[i]), "interior"))
            else:  # the one restart: piqp on the same QP
                t1 = time.perf_counter()
                xr, it2, _, solver = self._try_piqp(vals, plan, rescue=True)
                seconds = float(share[i]) + time.perf_counter() - t1
                out.append(Solve(xr, int(count[i]) + it2, int(status[i]), seconds, solver if xr is not None else "clamp"))
        return out

    def _knot_rows(self, vals: PlanValues, todo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """q [P, n], the cost's bands [P, 2T, KD+1] and the one-sided rows of plans `todo`, knot-major:
        H [P, T, 2F, 8], b [P, T, 2F]."""
        if len(todo) == len(vals.q):  # the whole batch (the first pass): no copies
            return vals.q, vals.band, vals.Hk, vals.bk
        return vals.q[todo], vals.band[todo], vals.Hk[todo], vals.bk[todo]

    def _solve_one(self, vals: PlanValues, b: int, x_start: np.ndarray | None = None) -> Solve:
        """Plan b with OSQP or piqp (the one that is not `backend` as the restart)."""
        t0 = time.perf_counter()
        first = self._try_osqp if self.backend == "osqp" else self._try_piqp
        second = self._try_osqp if self.backend == "piqp" else self._try_piqp
        x, iters, status, solver = first(vals, b, rescue=False, x_start=x_start)
        if x is None and status != OSQP_TIME_LIMIT:  # out of time: no time for a restart either
            # The one restart is the other method on the same QP: a cold OSQP restart rescued none of the
            # plans whose warm solve ran out of iterations (stop-and-go plans, thousands of iterations);
            # piqp's interior point solved all of them in 15-25 iterations (measured).
            x, it2, status2, solver = second(vals, b, rescue=True)
            iters += it2
            status = status2 if self.backend == "piqp" else status
        return Solve(x, iters, status, time.perf_counter() - t0, solver if x is not None else "clamp")

    def _try_osqp(
        self, vals: PlanValues, b: int, rescue: bool, x_start: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, int, int, str]:
        self.osqp.write(vals.q[b], vals.Px[b], vals.Ax[b], vals.l[b], vals.u[b])
        x, iters, status = self.osqp.solve(cold=rescue, x_start=x_start)
        return x, iters, status, "osqp"

    def _try_piqp(
        self, vals: PlanValues, b: int, rescue: bool, x_start: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, int, int, str]:
        del x_start  # interior point: no warm start
        r = self.piqp.solve(vals, b)
        return r.x, r.iterations, (PIQP_SOLVED if r.x is not None else PIQP_FAILED), "piqp"

    # ----------------------------------------------------------------- the API
    def reference(self, raw: np.ndarray, ego: np.ndarray) -> tuple[Tracking, np.ndarray, np.ndarray, np.ndarray]:
        """The first pass's QP data beyond (raw, x0): (tracking, theta [B, T+1], vref [B, T], coupling
        [B, COUPLING_ROWS, T+1]) (`passes.first_pass`)."""
        raw, ego, _ = _check_input(raw, ego, self.horizon)
        _, _, tracking, theta, vref, coupling = first_pass(self.problem, raw, self.planning_start(ego))
        return tracking, theta, vref, coupling

    def refine(self, raw: np.ndarray, ego_state: np.ndarray, trace: list[PassQP] | None = None) -> RefinedTrajectory:
        """Refine raw plans.

        raw: [T, 3] or [B, T, 3] (x, y, yaw) at dt..T*dt, ego frame, geometric centre.
        ego_state: [5] or [B, 5] (x, y, yaw, speed, lon_accel) at t0 (a [5] is shared by all plans), or
        [6] / [B, 6] with the path's curvature at t0 last (1/m, tan(steering) / wheelbase: the plan then
        starts on the turn the car is in; without it the car is taken to be steering straight).
        trace: if a list, each SQP pass's QP and solutions are appended to it (`passes.PassQP`: what
        a reference solver must solve to do the same work; bench/refine.py), a re-tracking round's too
        (its `plans` index the plans of that round).
        Returns a RefinedTrajectory with batch dimension B (B = 1 for a [T, 3] input).
        """
        raw, ego, curvature = _check_input(raw, ego_state, self.horizon)
        if raw.shape[0] == 0:
            return self._empty(ego)
        hard = self.brakes_beyond_comfort(raw, ego)
        if self.hard is None or not hard.any():
            return self._refine(raw, ego, curvature, trace)
        # safety before comfort: these plans may brake down to the vehicle's hard bounds
        rows, comfort = np.flatnonzero(hard), np.flatnonzero(~hard)
        first = len(trace) if trace is not None else 0
        parts = [(rows, self.hard._refine(raw[rows], ego[rows], curvature[rows], trace))]
        for p in trace[first:] if trace is not None else []:
            p.problem = self.hard.problem
        if len(comfort):
            parts.append((comfort, self._refine(raw[comfort], ego[comfort], curvature[comfort], trace)))
        parts[0][1].hard_braking = np.ones(len(rows), dtype=bool)
        return RefinedTrajectory.combine(parts, len(raw), self.limits)

    def brakes_beyond_comfort(self, raw: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """[B] bool: raw plans [B, T, 3] that ask the car (ego [B, 5], moving at HARD_BRAKING_SPEED or
        more) to brake harder than comfort allows: somewhere their progress (the length of their
        polyline from the car, an upper bound of the progress along them) is HARD_BRAKING_GAP or more
        behind the progress of the car braking at the comfort bounds; and plans from a car that is
        braking harder than comfort (after such a plan): it releases its brakes at the hard jerk too,
        where comfort's would keep it braking for a second more. All False without hard braking."""
        if self.hard is None:
            return np.zeros(len(raw), dtype=bool)
        start = self.planning_start(ego)
        steps = np.diff(np.concatenate((start[:, None, :2], raw[..., :2]), axis=1), axis=1)
        progress = np.cumsum(np.sqrt((steps * steps).sum(-1)), axis=1)
        lim = self.problem.limits
        comfort = braking_progress(start, self.horizon, self.dt, lim.a_min, lim.j_lon, lim.v_max)
        behind = (progress < comfort - HARD_BRAKING_GAP).any(axis=1)
        braking = ego[:, 4] < self.limits.min_lon_accel
        return (ego[:, 3] >= HARD_BRAKING_SPEED) & (behind | braking)

    def _refine(self, raw: np.ndarray, ego: np.ndarray, curvature: np.ndarray, trace: list[PassQP] | None) -> RefinedTrajectory:
        """`refine` of checked inputs raw [B, T, 3], ego [B, 5], curvature [B], B >= 1, at this refiner's
        limits. A plan still relaxed is refined again from its own solution, up to RETRACK_ROUNDS times,
        each round kept where it is SOLVED or breaks its measured limits less (`_measured_excess`)."""
        out = self._refine_once(raw, ego, curvature, trace)
        if self.sqp_passes == 1:  # one pass is one QP, taken as it is
            return out
        rows = np.flatnonzero([s == RefineStatus.SOLVED_RELAXED for s in out.status])
        excess = self._measured_excess(out, rows)
        for _ in range(RETRACK_ROUNDS):
            if not len(rows):
                break
            again = self._refine_once(out.poses()[rows], ego[rows], curvature[rows], trace)
            now = self._measured_excess(again, np.arange(len(rows)))
            solved = np.array([st == RefineStatus.SOLVED for st in again.status])
            keep = (now < excess) | solved
            out.solve_time_s[rows] += again.solve_time_s  # every round's time and iterations count
            out.iterations[rows] += again.iterations
            for name in ("positions", "yaw", "speed", "acceleration", "velocity", "accel_xy", "solver_status"):
                getattr(out, name)[rows[keep]] = getattr(again, name)[keep]
            for family, values in out.model_violations.items():
                values[rows[keep]] = again.model_violations[family][keep]
            for i in np.flatnonzero(keep):
                out.status[rows[i]], out.solver[rows[i]] = again.status[i], again.solver[i]
            # a round that did not help would give the same again: only the improved, still relaxed, go on
            rows, excess = rows[keep & ~solved], now[keep & ~solved]
        return out

    def _measured_excess(self, out: RefinedTrajectory, rows: np.ndarray) -> np.ndarray:
        """[len(rows)] the plans' measured limit excess from their start states, each family's over its
        bound, summed (0: every limit held)."""
        if not len(rows):
            return np.zeros(0)
        worst = measured_violations(out.poses()[rows], out.ego_state[rows], self.dt, self.params, self.limits)
        scale = {name: max(abs(lo), abs(hi)) for name, (lo, hi) in limit_bounds(self.params, self.limits).items()}
        return sum(worst[name] / scale[name] for name in worst)

    def _refine_once(self, raw: np.ndarray, ego: np.ndarray, curvature: np.ndarray, trace: list[PassQP] | None) -> RefinedTrajectory:
        """One refinement (the SQP passes) of raw plans at this refiner's limits."""
        start = self.planning_start(ego)
        x0 = initial_state(start, curvature)
        done = sqp(self.problem, raw, start, x0, self._solve_many, self.sqp_passes, soft=self.soft, trace=trace)
        out = self._assemble(raw, ego, x0, done)
        if self.sqp_passes > 1:  # one pass is one QP: its status speaks of that QP's limits only
            for b in np.flatnonzero(done.relaxed):
                out.status[b] = RefineStatus.SOLVED_RELAXED  # holds its linearisation, not its own limits
            self._solved_as_measured(out)
        return out

    def _solved_as_measured(self, out: RefinedTrajectory) -> None:
        """SOLVED_RELAXED plans whose limits, measured on their poses from the state they start in, all
        hold (within MEASURED_TOLERANCE) are SOLVED after all: the rows are conservative where the
        measurement is not (the lateral-jerk row's braking term, floored at JERK_SPEED_FLOOR, reads a
        curving stop's shed lateral acceleration as steering)."""
        relaxed = np.array([s == RefineStatus.SOLVED_RELAXED for s in out.status])
        if not relaxed.any():
            return
        rows = np.flatnonzero(relaxed)
        poses = np.concatenate((out.positions[rows], out.yaw[rows, :, None]), axis=-1)
        worst = measured_violations(poses, out.ego_state[rows], self.dt, self.params, self.limits)
        held = np.logical_and.reduce([v <= MEASURED_TOLERANCE for v in worst.values()])
        for b in rows[held]:
            out.status[b] = RefineStatus.SOLVED

    def planning_start(self, ego: np.ndarray) -> np.ndarray:
        """The ego states [B, 5] the QP plans from: `ego` with its acceleration clipped into the
        longitudinal limits. From beyond them no plan is feasible at its first step anyway, and one
        that unwinds a -6 m/s^2 brake (highway-env's expert hands over braking so) at the jerk limit
        sheds 4 m/s more than one that starts at the limit; the measured violations still start from
        `ego` itself."""
        start = ego.copy()
        start[:, 4] = np.clip(start[:, 4], self.limits.min_lon_accel, self.limits.max_lon_accel)
        return start

    def _empty(self, ego: np.ndarray) -> RefinedTrajectory:
        """The result of an empty batch: every per-plan field of length 0."""
        T = self.horizon
        return RefinedTrajectory(
            positions=np.zeros((0, T, 2)), yaw=np.zeros((0, T)), speed=np.zeros((0, T)), acceleration=np.zeros((0, T)),
            velocity=np.zeros((0, T, 2)), accel_xy=np.zeros((0, T, 2)), status=[],
            model_violations={f: np.zeros(0) for f in FAMILIES}, solve_time_s=np.zeros(0),
            iterations=np.zeros(0, dtype=np.int64), solver_status=np.zeros(0, dtype=np.int64), solver=[], ego_state=ego,
            dt=self.dt, params=self.params, limits=self.limits,
        )

    def _assemble(self, raw: np.ndarray, ego: np.ndarray, x0: np.ndarray, done: Passes) -> RefinedTrajectory:
        """The outputs of the passes' chosen solutions (the clamp where no pass solved a plan)."""
        pb, dt = self.problem, self.dt
        x, ok, theta, bounds, coupling, vals = done.x, done.ok, done.theta, done.bounds, done.coupling, done.vals
        sig = pb.knot_signals(pb.control_points(x, vals.points))
        pos, vel, acc = sig["positions"], sig["velocity"], sig["accel"]
        driven = DrivenSignals.empty(*vel.shape[:2])
        _driven(vel, acc, ego[:, 2].copy(), HeadingRule.of(self.params, self.limits, dt), driven)
        yaw, speed, accel_lon = driven
        model, scaled = pb.worst_violations(pb.model_violations(vel, acc, x0, theta, bounds, coupling))  # [B, F], [B]
        relaxed = scaled > RELAXED_TOLERANCE
        statuses = [RefineStatus.SOLVED_RELAXED if relaxed[b] else RefineStatus.SOLVED for b in range(len(ok))]
        bad = np.flatnonzero(~ok)
        if len(bad):
            self._clamp(raw, ego, bad, pos, yaw, speed, vel, acc, accel_lon)
            model[bad] = np.nan  # the clamp is not the QP's solution
            for b in bad:
                statuses[b] = RefineStatus.FALLBACK_CLAMP
        return RefinedTrajectory(
            positions=pos,
            yaw=yaw,
            speed=speed,
            acceleration=accel_lon,
            velocity=vel,
            accel_xy=acc,
            status=statuses,
            model_violations={f: model[:, i] for i, f in enumerate(FAMILIES)},
            solve_time_s=done.seconds,
            iterations=done.iterations,
            solver_status=done.status,
            solver=done.solver,
            ego_state=ego,
            dt=dt,
            params=self.params,
            limits=self.limits,
        )

    def _clamp(self, raw, ego, bad, pos, yaw, speed, vel, acc, accel_lon) -> None:  # noqa: ANN001
        """Overwrite the plans `bad` in place with the kinematic clamp of their raw plans."""
        dt = self.dt
        clamped = kinematic_clamp(raw[bad], ego[bad], dt, self.params, self.limits)
        pos[bad], yaw[bad] = clamped[..., :2], clamped[..., 2]
        d = trajectory_derivatives(clamped, dt, self.params.wheelbase, start=ego[bad])
        speed[bad] = d.speed
        heading = np.stack((np.cos(yaw[bad]), np.sin(yaw[bad])), axis=-1)
        normal = np.stack((-heading[..., 1], heading[..., 0]), axis=-1)
        vel[bad] = d.speed[..., None] * heading
        acc[bad] = d.accel_lon[..., None] * heading + d.accel_lat[..., None] * normal
        accel_lon[bad] = d.accel_lon


@njit(cache=True)
def _approach(error, turn_prev, step, cap, per_turn) -> float:  # noqa: ANN001
    """The turn (1/m, as the metrics measure it) that closes a heading error (rad) without overshoot:
    the fastest whose unwinding at `step` per step still stops on the target (the turn that remains
    covers about turn^2 / (2 step per_turn) rad; half that is aimed at, since a car that speeds up
    covers more of it per step), and no more than the error in one step; changed from turn_prev by at
    most `step` and held within +-cap. per_turn: the metrics' turn per radian of heading change."""
    need = abs(error) * per_turn
    want = min(need, np.sqrt(abs(error) * step * per_turn))
    want = want if error >= 0.0 else -want
    turn = min(max(want, turn_prev - step), turn_prev + step)
    return min(max(turn, -cap), cap)


@njit(cache=True)
def _knots_to_stop(velocity, out) -> None:  # noqa: ANN001
    """out [T] <- for each knot of one plan's velocities [T, 2], how many knots on the next one slower
    than CURVATURE_EPS is (0 at such a knot; 1e9 where none follows): the plan's stop, where the measured
    curvature falls to 0 whatever the steering."""
    ahead = 1e9
    for k in range(velocity.shape[0] - 1, -1, -1):
        still = velocity[k, 0] ** 2 + velocity[k, 1] ** 2 < CURVATURE_EPS * CURVATURE_EPS
        ahead = 0.0 if still else ahead + 1.0
        out[k] = ahead


@njit(cache=True)
def _rejoin(own, own_prev, prev, turn_prev, offset_turn, per_turn, to_stop, rule):  # noqa: ANN001, ANN202
    """One knot above twice limit_speed: (heading, turn, offset_turn). The heading is the velocity's
    direction `own` plus an offset (what the slow part left, wrap(prev - own_prev)), which is closed
    by `_approach` on top of the velocity's own turn, the heading's turn changing by at most turn_rate
    a step and unwinding before a stop `to_stop` knots ahead. Where the velocity turns faster than that
    the offset may grow, up to the leash; beyond it the heading turns with the velocity."""
    hold_speed, limit_speed, share, kappa_cap, kappa_step, turn_rate, leash, dt = rule
    own_turn = wrap(own - own_prev) * per_turn
    offset = wrap(prev - own_prev)
    rate_ok = abs(own_turn - turn_prev) <= turn_rate and abs(own_turn) <= to_stop * turn_rate
    if offset == 0.0 and (offset_turn == 0.0 or rate_ok):
        return own, own_turn, 0.0
    want = own_turn + _approach(-offset, offset_turn, kappa_step, kappa_cap, per_turn)
    turn = min(max(want, turn_prev - turn_rate), turn_prev + turn_rate)
    reach = min(kappa_cap / share, to_stop * turn_rate)
    turn = min(max(turn, -reach), reach)
    moved = offset + (turn - own_turn) / per_turn  # the offset after this knot
    bound = max(leash, abs(offset))  # an offset never grows past the leash
    if abs(moved) > bound:
        moved = bound if moved > 0.0 else -bound
        turn = own_turn + (moved - offset) * per_turn
    if abs(moved) < 1e-6 and abs(turn - own_turn) <= kappa_step:
        return own, turn, 0.0  # closed: the velocity's heading from here on
    return wrap(own + moved), turn, turn - own_turn


@njit(cache=True)
def _driven(velocity, accel, ego_yaw, rule, out) -> None:  # noqa: ANN001
    """out (`DrivenSignals`) <- heading, speed and longitudinal acceleration [B, T] of knot velocities and
    accelerations [B, T, 2] (ego_yaw [B]: the heading before knot 1), turned by `rule` (`HeadingRule`).

    The heading is the velocity's; below hold_speed its target is held at the last knot that moved
    faster (or the ego's yaw), turned toward the velocity's own direction by (v / hold_speed)^2, so a
    stop does not turn the car on the spot; wrapped to (-pi, pi]. Below twice limit_speed the heading
    follows that target as a car would (`_approach`): turning per metre by at most kappa_cap and changing
    that turn by at most kappa_step per step (at walking pace the velocity's direction swings with
    millimetres of sideways motion, and a heading that followed it turned several times faster than the
    steering lock), easing its turn before it reaches the target so that it never overshoots, and
    unwinding it before the plan stops. Above, the heading rejoins the velocity's (`_rejoin`): a heading
    that jumped onto it where the slow rule ended broke the steering rate by several rad/s.
    """
    B, T, _ = velocity.shape
    hold_speed, limit_speed, share, kappa_cap, kappa_step, turn_rate, leash, dt = rule
    yaw, speed, accel_lon = out
    h2 = hold_speed * hold_speed
    to_stop = np.empty(T)
    for p in range(B):
        _knots_to_stop(velocity[p], to_stop)
        held = ego_yaw[p]
        prev, turn_prev = ego_yaw[p], 0.0
        own_prev, offset_turn, slow = ego_yaw[p], 0.0, False
        for k in range(T):
            vx, vy, ax, ay = velocity[p, k, 0], velocity[p, k, 1], accel[p, k, 0], accel[p, k, 1]
            v2 = vx * vx + vy * vy
            v = np.sqrt(v2)
            own = np.arctan2(vy, vx)
            if v2 >= h2:
                target = own
            else:
                target = wrap(held + wrap(own - held) * v2 / h2)
            # the curvature as every metric measures it: yaw rate * v / (v^2 + eps^2)
            per_turn = v / ((v2 + CURVATURE_EPS * CURVATURE_EPS) * dt)
            if v >= 2.0 * limit_speed:
                if slow:  # the turn stays continuous where the slow part ends
                    offset_turn = turn_prev - wrap(own - own_prev) * per_turn
                heading, kappa, offset_turn = _rejoin(own, own_prev, prev, turn_prev, offset_turn, per_turn, to_stop[k], rule)
            elif v > 0.0:
                # the share of the limits grows from `share` below limit_speed to all of them at twice it
                grow = 1.0 + (1.0 / share - 1.0) * min(max(v / limit_speed - 1.0, 0.0), 1.0)
                reach = min(grow * kappa_cap, to_stop[k] * kappa_step)  # unwound before the stop
                kappa = _approach(wrap(target - prev), turn_prev, grow * kappa_step, reach, per_turn)
                heading = wrap(prev + kappa / per_turn)
            else:
                kappa, heading = 0.0, prev
            if v2 >= h2:
                held = heading
            slow = v < 2.0 * limit_speed
            lock = kappa_cap / share
            prev, turn_prev, own_prev = heading, min(max(kappa, -lock), lock), own
            yaw[p, k] = heading
            speed[p, k] = v
            accel_lon[p, k] = ax * np.cos(heading) + ay * np.sin(heading)
