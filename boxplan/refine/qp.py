"""QPRefiner: every raw plan made drivable by one small QP (a few, with SQP passes).

The QP (variables, limits, cost) is `problem.RefineProblem`; its readable twin is
`reference.CvxpyRefineQP`. Three solvers take it, all set up once per horizon (the patterns are fixed;
P, the limit rows, q and the bounds change per plan):
- backend="interior" (the default, the hot path): `interior.solve_one`, a banded primal-dual interior
  point compiled with numba, on the plan's cost band and one-sided forms (H, b).
- backend="osqp" (kept as a back end): OSQP 1.x with fixed CSC patterns; every call writes new values
  through the precomputed index maps (`update(q, l, u, Px, Ax)`), resets rho when the last solve
  adapted it, and warm-starts from the raw plan (x = 0) with the slack-bound duals at their value for
  inactive limits; no polishing, no Ruiz scaling, an iteration cap and a time limit. Its absolute
  tolerance is tight because the cost is soft along the raw path: a dual residual moves the progress
  along it far more than the position across it. ADMM needs hundreds of iterations on this QP.
- backend="piqp": piqp's sparse interior point (set up once, `update` per plan).
When the unconstrained optimum (one banded solve with the plan's P) already holds every limit it is the
QP's solution and no solver is called (osqp_status 0).

A failed solve gets one restart with another method on the same QP: piqp after the interior point or
OSQP (a cold OSQP restart rescued none of the plans whose warm solve ran out of iterations), OSQP after
piqp; except when OSQP stopped on its time limit (status 8: the control loop's budget is spent). A
second failure hands back the raw plan through `fallback.kinematic_clamp`. The control path never
raises on a bad solve; bad input (wrong shape, non-finite) raises ValueError before any solve.

Guards against OSQP 1.x traps:
- status codes: 1 solved, 2 solved inaccurate, 3 primal infeasible, ... (0.6's "negative is failure"
  is wrong on 1.x): only `OSQP_SOLVED` with a finite x counts as success (`osqp_succeeded`).
- values written in another pattern are accepted silently by OSQP: `write` checks lengths, and
  `check_pattern` checks a matrix against the pattern the solver was set up with (`PatternMismatch`).
- P must be upper-triangular (a lower-only P silently loses terms): built upper and checked at setup.

Passes (default 3): the first QP is linearised along the raw path (`path.py`): the car is predicted
along it from its state under the longitudinal limits, the tracking frames are matched there and the
limits linearised along the path's tangents at the predicted speed (the raw yaw is not read: a
network's raw heading can be far from where its positions go). Each further pass re-linearises around
the previous solution (heading, speed, how the heading turns with the velocity:
`RefineProblem.coupling`) and matches the tracking frames to its positions. Each plan keeps the pass
whose solution breaks its limits least when they are linearised around its own heading; with more than
one pass a plan is SOLVED only when that is within SELF_TOLERANCE, so that the limits measured on its
poses hold, and a plan whose pass is already within it skips the passes left.

Output convention: `refine` always returns batch-shaped arrays; a single plan [T, 3] comes back as
B = 1 (`item(0)` or index [0]).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from enum import Enum

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit

from boxplan.kinematics import trajectory_derivatives
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.refine import interior
from boxplan.refine.backends import PiqpSolver
from boxplan.refine.fallback import kinematic_clamp
from boxplan.refine.path import RawPath, Tracking, predict_progress, stopping_progress
from boxplan.refine.problem import FAMILIES, Bounds, PlanValues, RefineProblem, RefineWeights, no_coupling
from boxplan.refine.violations import measured_violations

OSQP_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)  # 1
OSQP_SOLVED_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)  # 2
OSQP_PRIMAL_INFEASIBLE = int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE)  # 3 on 1.x (negative on 0.6)
OSQP_TIME_LIMIT = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)  # 8
NOT_CALLED = 0
"""osqp_status of a plan whose unconstrained optimum held every limit (no solver call needed)."""
PIQP_FAILED = 11
"""osqp_status of a plan that piqp (as the primary back end) did not solve (OSQP's "unsolved")."""
BACKENDS = ("interior", "osqp", "piqp")
"""The primary solvers `QPRefiner(backend=...)` takes; the restart after a failure is piqp (OSQP for piqp)."""
INTERIOR_SCREEN_MARGIN = 4.0
"""A limit family whose rows have more than this to spare at the interior point's start (compliance-scaled
units) is left out of the solve, and put back if the solution breaks it (`interior.solve_one`: the
answer is the whole QP's either way). On the 60 harsh benchmark plans at T = 80: 56 % of the families
kept, 1.22x faster at the median and 1.12x in total (2: 1.31x and 1.02x, more re-solves; 8: 1.06x)."""
INTERIOR_TOLERANCES = dict(tol_p=1e-5, tol_d=1e-8, tol_gap=1e-6)
"""Stopping rule of the interior-point back end (`interior.solve_one`). The complementarity gap is the
one that sets the position error: along the raw path the cost is soft (`RefineWeights.along`), so a
small gap still leaves the progress loosely pinned; bench/refine.py measures the error against a
tight solve."""

RELAXED_TOLERANCE = 1e-3
"""A linearised limit broken by more than this at the solution (compliance-scaled row units, about the
limit's own unit): the QP relaxed it."""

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
stays put (1350, 1350, 1350 on a benchmark plan) and the later passes only cost time."""

SPEED_FOR_HEADING = 0.3
"""m/s. Below about this speed the output heading blends back to the reference heading."""


class RefineStatus(str, Enum):
    """What a refined plan is."""

    SOLVED = "solved"
    """The QP solved and held every (linearised) limit."""
    SOLVED_RELAXED = "solved_relaxed"
    """The QP solved with some slacks active: the limits could not all be met (e.g. from the initial
    state); the violations left are as small as the L1 penalty makes them. Also a solution that holds
    its QP's limits but breaks them by more than SELF_TOLERANCE linearised around its own heading
    (the re-linearisation did not settle in `sqp_passes`; not checked with sqp_passes = 1)."""
    FALLBACK_CLAMP = "fallback_clamp"
    """The QP failed twice (OSQP, then piqp): the raw plan passed through the kinematic clamp."""


def osqp_succeeded(status_val: int, x: np.ndarray | None, accept_inaccurate: bool = False) -> bool:
    """True for OSQP 1.x's SOLVED (1) with a finite solution (and SOLVED_INACCURATE (2) if asked).

    3 (primal infeasible; its x is junk of order 1e9), 4-6 (infeasible, inaccurate), 7 (max
    iterations), 8 (time limit), 9 (non-convex), 10, 11 all count as failures.
    """
    ok = {OSQP_SOLVED, OSQP_SOLVED_INACCURATE} if accept_inaccurate else {OSQP_SOLVED}
    return int(status_val) in ok and x is not None and bool(np.all(np.isfinite(x)))


class PatternMismatch(AssertionError):
    """Matrix values in another sparsity pattern than the solver was set up with."""


@dataclass
class RefinedTrajectory:
    """Refined plans, one row per plan (B = 1 for a single [T, 3] input).

    Signals at the T steps dt..T*dt (geometric centre, ego frame). `violations` are measured from
    (positions, yaw) with boxplan.kinematics.trajectory_derivatives (start = ego state), the way every
    metric measures a plan: family -> [B] largest excess over the limit (0 when held). They are
    computed when first read (the measurement costs about as much as the solve).
    """

    positions: np.ndarray
    """[B, T, 2] m"""
    yaw: np.ndarray
    """[B, T] rad, heading of the velocity (the reference heading near standstill)"""
    speed: np.ndarray
    """[B, T] m/s (>= 0)"""
    acceleration: np.ndarray
    """[B, T] m/s^2 along the heading"""
    curvature: np.ndarray
    """[B, T] 1/m (positive to the left)"""
    velocity: np.ndarray
    """[B, T, 2] m/s, the QP's velocity vectors"""
    accel_xy: np.ndarray
    """[B, T, 2] m/s^2, the QP's acceleration vectors"""
    status: list[RefineStatus]
    """[B]"""
    model_violations: dict[str, np.ndarray]
    """QP family -> [B], largest excess of the QP's own linearised limits at its solution (NaN for a clamp)"""
    solve_time_s: np.ndarray
    """[B] wall time of the fast-exit check and solver calls for each plan (all passes and restarts)"""
    iterations: np.ndarray
    """[B] solver iterations for each plan (all passes and restarts)"""
    osqp_status: np.ndarray
    """[B] OSQP status of the last solve of each plan (1 solved; 0 no solver call needed; for the piqp
    back end 1 means piqp solved and 11 that it did not)"""
    solver: list[str]
    """[B] what produced each plan: "osqp", "piqp", "none" (the unconstrained optimum held every
    limit) or "clamp" (the fallback)"""
    ego_state: np.ndarray
    """[B, 5] the ego states the plans start from (for the measured violations)"""
    dt: float
    params: VehicleParams
    limits: Limits
    _violations: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def violations(self) -> dict[str, np.ndarray]:
        """Measured family -> [B] (see the class docstring); computed on first use."""
        if self._violations is None:
            self._violations = measured_violations(self.poses(), self.ego_state, self.dt, self.params, self.limits)
        return self._violations

    def poses(self) -> np.ndarray:
        """[B, T, 3] (x, y, yaw)."""
        return np.concatenate((self.positions, self.yaw[..., None]), axis=-1)

    def __len__(self) -> int:
        return self.positions.shape[0]

    def item(self, i: int) -> RefinedTrajectory:
        """Plan i as a RefinedTrajectory with B = 1."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"plan index {i} out of range for a batch of {len(self)}")
        i = i % len(self)
        picked = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("dt", "params", "limits"):
                picked[f.name] = value
            elif f.name in ("status", "solver"):
                picked[f.name] = [value[i]]
            elif isinstance(value, dict):
                picked[f.name] = {k: v[i : i + 1] for k, v in value.items()}
            elif isinstance(value, np.ndarray):
                picked[f.name] = value[i : i + 1]
            else:
                picked[f.name] = value
        return RefinedTrajectory(**picked)


def _check_input(raw: np.ndarray, ego_state: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate and batch the inputs: raw [T, 3] or [B, T, 3], ego_state [5] or [B, 5]."""
    raw = np.asarray(raw, dtype=np.float64)
    ego = np.asarray(ego_state, dtype=np.float64)
    if raw.ndim == 2:
        raw = raw[None]
    if raw.ndim != 3 or raw.shape[1:] != (horizon, 3):
        raise ValueError(f"raw must have shape [T, 3] or [B, T, 3] with T = {horizon} (x, y, yaw), got {np.shape(raw)}")
    if ego.ndim == 1:
        ego = np.repeat(ego[None], raw.shape[0], axis=0)  # a copy: the caller's array is never aliased
    if ego.shape != (raw.shape[0], 5):
        raise ValueError(
            f"ego_state must have shape [5] or [B, 5] = [{raw.shape[0]}, 5] (x, y, yaw, speed, lon_accel), got {np.shape(ego_state)}"
        )
    if not np.isfinite(raw).all():
        raise ValueError("raw contains non-finite values (NaN or inf); expected finite [B, T, 3] poses")
    if not np.isfinite(ego).all():
        raise ValueError("ego_state contains non-finite values (NaN or inf); expected finite [B, 5]")
    owned = ego is not ego_state and ego.base is None  # a new array (converted or repeated), not the caller's
    return raw, ego if owned else ego.copy()


def initial_state(ego: np.ndarray) -> np.ndarray:
    """Ego state [B, 5] (x, y, yaw, speed, lon_accel) -> QP knot 0 [B, 6] (p, v, a).

    The ego state carries no lateral acceleration: a_0 points along the heading.
    """
    out = np.empty((len(ego), 6))
    _initial_state(np.ascontiguousarray(ego, dtype=np.float64), out)
    return out


@njit(cache=True)
def _initial_state(ego, out) -> None:  # noqa: ANN001
    """out [B, 6] <- `initial_state` of ego [B, 5]."""
    for p in range(ego.shape[0]):
        c, s = np.cos(ego[p, 2]), np.sin(ego[p, 2])
        out[p, 0], out[p, 1] = ego[p, 0], ego[p, 1]
        out[p, 2], out[p, 3] = ego[p, 3] * c, ego[p, 3] * s
        out[p, 4], out[p, 5] = ego[p, 4] * c, ego[p, 4] * s


@dataclass
class _Solve:
    """One plan's solve: x [n] or None, iterations and status, seconds, which solver gave x."""

    x: np.ndarray | None
    iterations: int
    status: int
    seconds: float
    solver: str


@dataclass
class _Pass:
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


def _take(passes: list[_Pass], chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray, np.ndarray, Bounds]:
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


class QPRefiner:
    """Refine raw plans under kinematic-bicycle limits with a QP set up once (module docstring).

    params, limits: the vehicle and its limits; horizon: T steps of dt seconds; weights: the cost;
    sqp_passes: 1 linearises the limits along the raw path (`first_pass`), 2 and 3 re-linearise around
    the previous solution (heading, speed, the heading's turn with the velocity, and the tracking frames
    matched to its positions) and solve again (the solver starting from the previous solution); each
    plan keeps its best pass, and is SOLVED only when that pass holds its limits linearised around its
    own heading (SELF_TOLERANCE; with 1 pass, SOLVED speaks of the one QP's linearisation);
    time_limit: seconds per OSQP solve; max_iter: OSQP iterations before the plan goes to the restart
    (piqp, whose interior point needs tens where ADMM stalls); rho: OSQP's ADMM step in the scaled
    problem (reset before a solve when the last one adapted it); eps: OSQP's absolute tolerance (scaled
    rows); interior_max_iter: interior-point iterations before the restart (Mehrotra's steps can stall
    on a near-degenerate plan; each costs far less than the piqp restart); backend: "interior" (the hot
    path), "osqp" or "piqp"; soft: False makes every limit hard (diagnostics only, OSQP or piqp: the QP
    can then be infeasible, and the refiner falls back); margin: the fraction every bound is pulled
    inside its limit (grown in from t0, `problem.LimitValues.inside`).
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
        self.settings = dict(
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
        P = self.problem.P_csc(vals.Px[0])
        if sp.tril(P, -1).nnz:
            raise PatternMismatch("P must be passed upper-triangular")
        self._solver = osqp.OSQP()
        self._solver.setup(P, vals.q[0], self.problem.A_csc(vals.Ax[0]), vals.l[0], vals.u[0], **self.settings)
        self._piqp = PiqpSolver(self.problem, vals, soft=soft)  # the primary solver or the restart
        self._cols = np.ascontiguousarray(self.problem.form_cols[: self.horizon], dtype=np.int64)  # per knot
        self._rho_dirty = False
        if backend == "interior":
            self._warm_up(vals)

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

    def check_pattern(self, P: sp.spmatrix | None = None, A: sp.spmatrix | None = None) -> None:
        """Raise PatternMismatch unless P / A have exactly the set-up pattern (OSQP would not notice)."""
        pb = self.problem
        for name, m, ptr, idx in (("P", P, pb.P_indptr, pb.P_indices), ("A", A, pb.A_indptr, pb.A_indices)):
            if m is None:
                continue
            c = sp.csc_matrix(m)
            if not c.has_sorted_indices:
                c.sort_indices()
            if not (np.array_equal(c.indptr, ptr) and np.array_equal(c.indices, idx)):
                raise PatternMismatch(
                    f"{name} has another sparsity pattern ({c.nnz} entries) than the solver was set up with "
                    f"({len(idx)}); write values through the problem's index map instead"
                )

    def write(self, q: np.ndarray, Px: np.ndarray, Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:  # noqa: E741
        """Write one plan's values into the solver (Px and Ax in their fixed CSC orders)."""
        pb = self.problem
        nP = len(pb.P_indices)
        if Px.shape != (nP,) or Ax.shape != (pb.A_nnz,) or q.shape != (pb.n,) or l.shape != (pb.m,) or u.shape != (pb.m,):
            raise PatternMismatch(
                f"q, Px, Ax, l, u must have {pb.n}, {nP}, {pb.A_nnz}, {pb.m}, {pb.m} entries, "
                f"got {q.shape}, {Px.shape}, {Ax.shape}, {l.shape}, {u.shape}"
            )
        self._solver.update(q=q, l=l, u=u, Px=Px, Ax=Ax)

    def _start(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of a solve from the raw plan: x = 0, and the duals of inactive soft limits."""
        pb = self.problem
        y = np.zeros(pb.m)
        y[pb.slack_rows] = -pb.weights.slack * pb.cost_scale  # s = 0 held by s >= 0 alone
        return np.zeros(pb.n), y

    def _osqp(self, cold: bool, x_start: np.ndarray | None = None) -> tuple[np.ndarray | None, int, int]:
        """One OSQP solve of the written values (warm: from x_start [n] if given, else the raw plan).
        -> (x or None, iterations, status)."""
        solver = self._solver
        if self._rho_dirty:
            solver.update_settings(rho=self.rho)  # the last solve adapted rho to another plan
            self._rho_dirty = False
        if cold:
            solver.warm_start(x=np.zeros(self.problem.n), y=np.zeros(self.problem.m))
        else:
            x, y = self._start()
            solver.warm_start(x=x if x_start is None else x_start, y=y)
        res = solver.solve(raise_error=False)
        self._rho_dirty = int(res.info.rho_updates) > 0
        status = int(res.info.status_val)
        ok = osqp_succeeded(status, res.x, accept_inaccurate=cold)
        return (res.x.copy() if ok else None), int(res.info.iter), status

    def _solve_many(self, vals: PlanValues, todo: np.ndarray, last: np.ndarray, warm: np.ndarray) -> list[_Solve]:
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
                _Solve(free[i], 0, NOT_CALLED, checked, "none") if holds[i]
                else self._solve_one(vals, plan, last[plan] if warm[plan] else None)
                for i, plan in enumerate(todo)
            ]  # fmt: skip
        n_x = pb.n_x
        x = np.empty((P, pb.n))
        status, count = np.empty(P, dtype=np.int64), np.empty(P, dtype=np.int64)
        interior.solve_plans(
            band, q, Hk, self._cols, bk, pb.weights.slack, pb.weights.slack_quadratic, pb.cost_scale,
            last[todo, :n_x] if len(todo) != len(last) else last[:, :n_x], warm[todo],
            self.interior_max_iter, INTERIOR_TOLERANCES["tol_p"], INTERIOR_TOLERANCES["tol_d"], INTERIOR_TOLERANCES["tol_gap"],
            INTERIOR_SCREEN_MARGIN, x, status, count,
        )
        elapsed = time.perf_counter() - t0
        share = [elapsed] if P == 1 else elapsed * (count + 1) / (count + 1).sum()
        out = []
        for i, plan in enumerate(todo):
            if status[i] == interior.NOT_CALLED:
                out.append(_Solve(x[i], 0, NOT_CALLED, float(share[i]), "none"))
            elif status[i] == interior.SOLVED and np.isfinite(x[i]).all():
                out.append(_Solve(x[i], int(count[i]), int(status[i]), float(share[i]), "interior"))
            else:  # the one restart: piqp on the same QP
                t1 = time.perf_counter()
                xr, it2, _, solver = self._try_piqp(vals, plan, rescue=True)
                seconds = float(share[i]) + time.perf_counter() - t1
                out.append(_Solve(xr, int(count[i]) + it2, int(status[i]), seconds, solver if xr is not None else "clamp"))
        return out

    def _knot_rows(self, vals: PlanValues, todo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """q [P, n], the cost's bands [P, 2T, KD+1] and the one-sided rows of plans `todo`, knot-major:
        H [P, T, 2F, 8], b [P, T, 2F]."""
        if len(todo) == len(vals.q):  # the whole batch (the first pass): no copies
            return vals.q, vals.band, vals.Hk, vals.bk
        return vals.q[todo], vals.band[todo], vals.Hk[todo], vals.bk[todo]

    def _solve_one(self, vals: PlanValues, b: int, x_start: np.ndarray | None = None) -> _Solve:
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
        return _Solve(x, iters, status, time.perf_counter() - t0, solver if x is not None else "clamp")

    def _try_osqp(
        self, vals: PlanValues, b: int, rescue: bool, x_start: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, int, int, str]:
        self.write(vals.q[b], vals.Px[b], vals.Ax[b], vals.l[b], vals.u[b])
        x, iters, status = self._osqp(cold=rescue, x_start=x_start)
        return x, iters, status, "osqp"

    def _try_piqp(
        self, vals: PlanValues, b: int, rescue: bool, x_start: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, int, int, str]:
        del x_start  # interior point: no warm start
        r = self._piqp.solve(vals, b)
        return r.x, r.iterations, (OSQP_SOLVED if r.x is not None else PIQP_FAILED), "piqp"

    # ----------------------------------------------------------------- the API
    def first_pass(
        self, raw: np.ndarray, ego: np.ndarray
    ) -> tuple[RawPath, np.ndarray, Tracking, np.ndarray, np.ndarray, np.ndarray]:
        """The raw plans' paths and the first pass's linearisation, for raw [B, T, 3] and ego [B, 5]:
        (paths, predicted progress [B, T], tracking, theta [B, T+1], vref [B, T], coupling
        [B, COUPLING_ROWS, T+1]: no turn with the velocity, the lateral-jerk row's braking term at the
        predicted acceleration, straight: a_n = 0).

        The car is predicted along each path by chasing the raw progress under the longitudinal limits
        (`path.predict_progress`); the tracking frames are matched there, and the limits are linearised
        along the path's tangents there at the predicted speed, turned from the ego's yaw (knot 0) no
        faster than kappa_max per metre of predicted travel (a car at rest cannot set off sideways). The raw yaw is
        not read: a network's raw heading can be far (0.3 rad and more) from where its positions go.
        """
        lim = self.problem.limits
        path = RawPath.of(raw[..., :2], ego, self.dt)
        path.progress = np.maximum(path.progress, stopping_progress(path, ego, lim.a_min, lim.j_lon, lim.v_max))
        progress, speed, accel = predict_progress(path, ego, lim.a_min, lim.a_max, lim.j_lon, lim.v_max)
        tracking = path.at(progress)
        theta = np.empty((len(raw), self.horizon + 1))
        _drivable_headings(np.ascontiguousarray(ego[:, 2]), tracking.heading, progress, lim.kappa_max, theta)
        coupling = self.problem.jerk_terms(accel, np.zeros_like(accel), speed, no_coupling(len(raw), self.horizon))
        return path, progress, tracking, theta, speed, coupling

    def reference(self, raw: np.ndarray, ego: np.ndarray) -> tuple[Tracking, np.ndarray, np.ndarray, np.ndarray]:
        """The first pass's QP data beyond (raw, x0): (tracking, theta [B, T+1], vref [B, T], coupling
        [B, COUPLING_ROWS, T+1]) (`first_pass`)."""
        raw, ego = _check_input(raw, ego, self.horizon)
        _, _, tracking, theta, vref, coupling = self.first_pass(raw, ego)
        return tracking, theta, vref, coupling

    def refine(self, raw: np.ndarray, ego_state: np.ndarray, trace: list[PassQP] | None = None) -> RefinedTrajectory:
        """Refine raw plans.

        raw: [T, 3] or [B, T, 3] (x, y, yaw) at dt..T*dt, ego frame, geometric centre.
        ego_state: [5] or [B, 5] (x, y, yaw, speed, lon_accel) at t0 (a [5] is shared by all plans).
        trace: if a list, each SQP pass's QP and solutions are appended to it (`PassQP`: what a
        reference solver must solve to do the same work; bench/refine.py).
        Returns a RefinedTrajectory with batch dimension B (B = 1 for a [T, 3] input).
        """
        raw, ego = _check_input(raw, ego_state, self.horizon)
        B, pb = raw.shape[0], self.problem
        if B == 0:
            return self._empty(ego)
        x0 = initial_state(ego)
        base = pb.base_points(raw[..., :2], x0)  # shared by every pass
        path, progress, tracking, theta, vref, coupling = self.first_pass(raw, ego)
        iters, seconds = np.zeros(B, dtype=np.int64), np.zeros(B)
        first_status = np.zeros(B, dtype=np.int64)  # a plan that no pass solves reports its first
        # Each plan keeps the pass whose solution breaks its limits least when they are linearised
        # around its own heading and speed (an SQP iterate can move away: on a U-turn tighter than the
        # minimum radius the third pass's heading is 0.17 rad off its linearisation's).
        passes: list[_Pass] = []
        best, chosen = np.full(B, np.inf), np.full(B, -1)
        done = np.zeros(B, dtype=bool)  # settled (holds its own limits) or stalled (a pass did not help)
        last, last_ok = np.zeros((B, pb.n)), np.zeros(B, dtype=bool)
        relinearised = (theta, vref, coupling)  # set by each pass's merit before the next reads it
        matched = progress
        for sqp_pass in range(self.sqp_passes):
            if sqp_pass > 0:
                if done.all():
                    break
                theta, vref, coupling = relinearised  # around `last`, from the merit of the pass before
                if not np.array_equal(matched, progress):
                    progress, tracking = matched, path.at(matched)
            # The warm-start points depend on (raw, x0) only: every pass shares them, so the solutions
            # of all passes are read with the same `vals.points`.
            vals = pb.values(raw[..., :2], x0, tracking, theta, vref, soft=self.soft, coupling=coupling, base=base)
            x, x_ok, status, solver = np.zeros((B, pb.n)), np.zeros(B, dtype=bool), np.zeros(B, dtype=np.int64), ["clamp"] * B
            todo = np.flatnonzero(~done)
            # Later passes start from the previous pass's solution (same warm-start points).
            for b, r in zip(todo, self._solve_many(vals, todo, last, last_ok)):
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
            if self.sqp_passes > 1:
                merit, relinearised, positions = self._self_violation(x, vals, x0, theta, vref, x_ok)
            merit = np.where(x_ok, merit, np.inf)
            take = x_ok & (merit <= best)
            if sqp_pass > 0:  # re-linearising again will not help a plan whose last pass gained little
                done |= ~take | (merit > STALL * best)
            best[take], chosen[take] = merit[take], sqp_pass
            passes.append(_Pass(x, status, solver, theta, coupling, vals.bounds))
            if trace is not None:
                trace.append(PassQP(todo, tracking, theta, vref, coupling, vals.points, x, x_ok))
            done |= best <= 1.0
            if positions is not None and sqp_pass + 1 < self.sqp_passes and not done.all():
                # The next pass's tracking frames, matched to these solutions (only when there is one).
                matched = np.where(x_ok[:, None], path.match(positions), progress)
        ok = chosen >= 0
        xs, status, solver, theta_out, coupling_out, bounds_out = _take(passes, np.where(ok, chosen, 0))
        status = np.where(ok, status, first_status)
        solver = [s if good else "clamp" for s, good in zip(solver, ok)]
        out = self._assemble(raw, ego, x0, xs, ok, theta_out, bounds_out, coupling_out, vals, iters, seconds, status, solver)
        if self.sqp_passes > 1:  # one pass is one QP: its status speaks of that QP's limits only
            for b in np.flatnonzero(ok & (best > 1.0)):
                out.status[b] = RefineStatus.SOLVED_RELAXED  # holds its linearisation, not its own limits
        return out

    def _empty(self, ego: np.ndarray) -> RefinedTrajectory:
        """The result of an empty batch: every per-plan field of length 0."""
        T = self.horizon
        return RefinedTrajectory(
            positions=np.zeros((0, T, 2)), yaw=np.zeros((0, T)), speed=np.zeros((0, T)), acceleration=np.zeros((0, T)),
            curvature=np.zeros((0, T)), velocity=np.zeros((0, T, 2)), accel_xy=np.zeros((0, T, 2)), status=[],
            model_violations={f: np.zeros(0) for f in FAMILIES}, solve_time_s=np.zeros(0),
            iterations=np.zeros(0, dtype=np.int64), osqp_status=np.zeros(0, dtype=np.int64), solver=[], ego_state=ego,
            dt=self.dt, params=self.params, limits=self.limits,
        )

    def _self_violation(
        self, x: np.ndarray, vals: PlanValues, x0: np.ndarray, theta: np.ndarray, vref: np.ndarray, ok: np.ndarray,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """[B] largest limit excess of solutions x [B, n], linearised at their own heading and speed,
        as a multiple of SELF_TOLERANCE (<= 1: within it), LOCK_FIRST added where the curvature is
        beyond it; that linearisation (headings, speeds, coupling: `RefineProblem.relinearise`),
        which the next SQP pass uses; and the solutions' knot positions [B, T, 2]."""
        pb = self.problem
        sig = pb.knot_signals(pb.control_points(x, vals.points))
        excess, *relinearised = pb.relinearise(sig["velocity"], sig["accel"], x0, theta, vref, ok, SELF_TOLERANCE)
        lock = excess[:, CURVATURE]
        return np.where(lock > 1.0, LOCK_FIRST + lock, excess.max(axis=1)), tuple(relinearised), sig["positions"]

    def _assemble(
        self,
        raw: np.ndarray,
        ego: np.ndarray,
        x0: np.ndarray,
        x: np.ndarray,
        ok: np.ndarray,
        theta: np.ndarray,
        bounds: Bounds,
        coupling: np.ndarray,
        vals: PlanValues,
        iters: np.ndarray,
        seconds: np.ndarray,
        osqp_status: np.ndarray,
        solver: list[str],
    ) -> RefinedTrajectory:
        pb, dt = self.problem, self.dt
        sig = pb.knot_signals(pb.control_points(x, vals.points))
        pos, vel, acc = sig["positions"], sig["velocity"], sig["accel"]
        yaw, speed, accel_lon, curvature = (np.empty(vel.shape[:2]) for _ in range(4))
        _driven(vel, acc, ego[:, 2].copy(), SPEED_FOR_HEADING, yaw, speed, accel_lon, curvature)
        model, scaled = pb.worst_violations(pb.model_violations(vel, acc, x0, theta, bounds, coupling))  # [B, F], [B]
        relaxed = scaled > RELAXED_TOLERANCE
        statuses = [RefineStatus.SOLVED_RELAXED if relaxed[b] else RefineStatus.SOLVED for b in range(len(ok))]
        bad = np.flatnonzero(~ok)
        if len(bad):
            self._clamp(raw, ego, bad, pos, yaw, speed, vel, acc, accel_lon, curvature)
            model[bad] = np.nan  # the clamp is not the QP's solution
            for b in bad:
                statuses[b] = RefineStatus.FALLBACK_CLAMP
        return RefinedTrajectory(
            positions=pos,
            yaw=yaw,
            speed=speed,
            acceleration=accel_lon,
            curvature=curvature,
            velocity=vel,
            accel_xy=acc,
            status=statuses,
            model_violations={f: model[:, i] for i, f in enumerate(FAMILIES)},
            solve_time_s=seconds,
            iterations=iters,
            osqp_status=osqp_status,
            solver=solver,
            ego_state=ego,
            dt=dt,
            params=self.params,
            limits=self.limits,
        )

    def _clamp(self, raw, ego, bad, pos, yaw, speed, vel, acc, accel_lon, curvature) -> None:  # noqa: ANN001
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
        accel_lon[bad], curvature[bad] = d.accel_lon, d.curvature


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
            turn = np.arctan2(np.sin(turn), np.cos(turn))
            theta[p, k + 1] = theta[p, k] + min(max(turn, -step), step)
            s_prev = progress[p, k]


@njit(cache=True)
def _driven(velocity, accel, ego_yaw, hold_speed, yaw, speed, accel_lon, curvature) -> None:  # noqa: ANN001
    """Heading, speed, longitudinal acceleration and curvature [B, T] of knot velocities and
    accelerations [B, T, 2] (ego_yaw [B]: the heading before knot 1).

    The heading is the velocity's; below hold_speed it is held at the last knot that moved faster (or
    the ego's yaw), turned toward the velocity's own direction by (v / hold_speed)^2, so a stop does
    not turn the car on the spot and the heading is continuous where the speed crosses hold_speed (a
    jump there is a steering-rate spike); wrapped to (-pi, pi]. Curvature (v x a) / (v^2 + 0.1^2)^1.5
    is regularised to 0 at standstill.
    """
    B, T, _ = velocity.shape
    h2 = hold_speed * hold_speed
    for p in range(B):
        held = ego_yaw[p]
        for k in range(T):
            vx, vy, ax, ay = velocity[p, k, 0], velocity[p, k, 1], accel[p, k, 0], accel[p, k, 1]
            v2 = vx * vx + vy * vy
            own = np.arctan2(vy, vx)
            if v2 >= h2:
                heading = own
                held = own
            else:
                turn = own - held
                nudge = np.arctan2(np.sin(turn), np.cos(turn)) * v2 / h2
                heading = np.arctan2(np.sin(held + nudge), np.cos(held + nudge))
            yaw[p, k] = heading
            speed[p, k] = np.sqrt(v2)
            accel_lon[p, k] = ax * np.cos(heading) + ay * np.sin(heading)
            curvature[p, k] = (vx * ay - vy * ax) / (v2 + 0.01) ** 1.5
