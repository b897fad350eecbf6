"""The refiner's quadratic program: variables, limits, cost, a fixed sparsity pattern, per-plan values.

Motion model: exact constant-jerk integration, written in its banded form
---------------------------------------------------------------------------
The plan is a state (p, v, a) per knot with the jerk constant on each step of dt and the exact
integration as equality rows:
    v_k = v_{k-1} + dt/2 (a_{k-1} + a_k)
    p_k = p_{k-1} + dt v_{k-1} + dt^2/3 a_{k-1} + dt^2/6 a_k
Every such trajectory (piecewise cubic, C^2, knots at the steps) is a uniform cubic B-spline and the
other way round, so it has control points c_{-1} .. c_{T+1} (2D) with
    p_k = (c_{k-1} + 4 c_k + c_{k+1}) / 6
    v_k = (c_{k+1} - c_{k-1}) / (2 dt)
    a_k = (c_{k+1} - 2 c_k + c_{k-1}) / dt^2
    j_k = (a_k - a_{k-1}) / dt = (c_{k+1} - 3 c_k + 3 c_{k-1} - c_{k-2}) / dt^3     (step k-1 -> k)
and these satisfy the two integration rows identically (substitute and expand). The measured initial
state (p_0, v_0, a_0) fixes c_{-1}, c_0, c_1 (three equations, three points); c_2 .. c_{T+1} are free
and map one-to-one onto the jerks j_1 .. j_T. So this QP is the one `reference.py` writes with p, v, a
and the integration rows (the two agree to solver tolerance), with the equality rows solved once, by
hand: 2T variables, every limit row touching four consecutive control points, no dynamics rows at all.

Decision variables: delta = c_{2..T+1} - c_bar, the control points' offsets from a warm start c_bar
built from the raw plan (c_bar_j = raw_j, extrapolated at the end), interleaved (x, y) per point;
then one L1 slack per limit family and knot.

Cost: the raw plan tracked along and across its own path
---------------------------------------------------------
Per knot k, in the frame (t_k, n_k) of the raw path's tangent at the point matched to the iterate
(`path.py`), with the target g_k there (the raw knot's progress, on the tangent line):
    w_pos(k) [along (t_k . (p_k - g_k))^2 + (n_k . (p_k - g_k))^2]       w_pos ramps up toward the end
  + w_head [along (t_k . v_k - vraw_k)^2 + (n_k . v_k)^2]                 velocity along the path at the
                                                                          raw plan's speed
  + w_acc |a_k|^2 + w_jerk |j_k|^2 + slack costs,
with along = weights.along << 1: a raw plan that cannot be met in time (too fast or too slow for the
car's state) costs little for being late or early on its path and much for leaving it, so the QP slows
down or speeds up along the path; with one isotropic weight it bought the missing deceleration with an
S-swerve (the squared error along the path falls faster than the squared error across it grows).
Each knot's weight matrix is along t t' + n n' = along I + (1 - along) n n': P is a fixed isotropic
part plus per-knot rank-one blocks over three control points, so it is banded (half-bandwidth 7 in the
interleaved order, as the limit rows) and built per plan in one pass (`_cost`).

Limits (per knot k = 1..T, linearised around a reference heading theta_k, unit tangent t_k and normal
n_k, and a reference speed vref_k: the raw path's tangent and the predicted speed there on the first
pass, the previous solution's own on later, SQP, passes):
    speed       t_k . v_k                                   in [0, v_max]
    accel_lon   t_k . a_k                                   in [a_min, a_max]
    jerk_lon    (t_k . a_k - t_{k-1} . a_{k-1}) / dt        in [-j_max, j_max]
    accel_lat   |n_k . a_k| <= alpha + beta t_k . v_k       the smaller of a_lat_max and the
                                                            yaw-rate line yaw_rate_max t_k . v_k
    curvature   |n_k . a_k| <= kappa_max vh (2 t_k . v_k - vh),  vh = clip(vref, 0, v_cross)
    jerk_lat    |n_k . (a_k - a_{k-1}) / dt| <= kappa_rate_max vref^2
The curvature row is the tangent of kappa_max v^2 at vh: since v^2 >= vh (2 v - vh) for every v, it
implies a_lat <= kappa_max v^2 at whatever speed the solution drives (a bound at the reference speed
alone let the QP slow down and turn tighter). Its tangent point is capped at the speed v_cross =
yaw_rate_max / kappa_max above which the yaw-rate line is the tighter one, so that it only binds at low
speed. Where the reference speed is below `speed_floor` the curvature and lateral-jerk bounds are their
secants through standstill and the reference speed (kappa_max vs t.v, kappa_rate_max vs t.v, vs =
max(vref, SECANT_MIN)): lines through v = 0, like the yaw-rate line, so that all three vanish at rest
and a car near standstill can neither shift sideways nor set off in a direction it is not heading. The lateral rows are pairs
n.a - beta t.v <= alpha and n.a + beta t.v >= -alpha (jerk_lat: n.j) that share one slack; the others
are two-sided rows.

Margin: every bound is pulled inside its limit by `margin` (a fraction), so that a plan that rides a
bound passes strict comparisons after rounding, but the margin grows in as (t / margin_ramp)^2 from
t0: a car at exactly the speed limit (or braking at exactly the limit) can reach the inner bound with
a small jerk, where a margin from the first knot on asked for more jerk than the limit allows.

On a re-linearisation (`values(..., coupling=...)`) the heading is the previous solution's velocity
direction u, and it turns with the velocity: a . u(v) = u . a + omega n . v and a . n(v) = n . a -
(u . a_ref / |v_ref|) n . v to first order (omega = n . a_ref / |v_ref|, n . v_ref = 0). These terms
enter the accel_lon, jerk_lon (both knots) and lateral rows, inside their fixed pattern; without them a
solution that wants more than a_max puts the rest of its acceleration sideways and turns its velocity,
and the next linearisation chases it. The first pass has none: its headings are the raw path's, along
which the stiff cross-track cost keeps the velocity.

Lateral jerk stands for the steering rate: delta' = L kappa' / (1 + (L kappa)^2) and
kappa' v^2 = n . j - 3 (n . a)(u . a) / |v|, so the row is g (n . j + c_n n . a + c_t t . a + c_0),
the second term linearised at the reference motion (a_n, a_t, v: the prediction on the first pass,
a_n = 0 there, the previous solution later): c_n = -3 a_t / v, c_t = -3 a_n / v, c_0 = 3 a_n a_t / v,
v at least JERK_SPEED_FLOOR, and g = 1 / (1 + (L kappa_ref)^2), kappa_ref = a_n / v^2 (the steering's
own gain: a tight turn may change its curvature faster). Without the braking term a plan that brakes
in a curve, or to a stop, holds its lateral acceleration while the speed falls, and its curvature,
and the steering, turn ever faster.

Longitudinal jerk differentiates the projected signal (t_k . a_k - t_{k-1} . a_{k-1}), as
boxplan.kinematics measures it (a circle at constant speed has none); lateral jerk is the jerk vector's
normal component, which is also zero on a circle and does not see the reference heading's jitter (the
projected difference picks up omega_ref * a_lon, which at a stop is all noise).

Soft limits: every limit row pair has a slack s >= 0: r_up - s <= hi, r_lo + s >= lo, with cost
weights.slack * s + weights.slack_quadratic / 2 * s^2. The L1 part is an exact penalty: s = 0
whenever the hard limits can be met and the weight exceeds their multipliers; the small quadratic part
only matters when a slack is active, and keeps the slack columns of the KKT matrix non-singular.

Row scaling: each limit row is divided by sqrt(g' P^-1 g), its compliance under the cost of a straight
path along x (longitudinal rows act along it, lateral rows across), so that the multipliers of all
families are of one size and one slack weight serves them all. Slacks are measured in these units.

Solver scaling: the QP handed to the solvers is the cost times `cost_scale` (the same minimiser).
OSQP applies one absolute tolerance to its primal and dual residuals; the factor sets the dual one
against the primal one (compliance-scaled rows), and 1e-3 measured fewest iterations for positions
within a few millimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numba import njit

from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.refine import interior
from boxplan.refine.path import Tracking

FAMILIES: tuple[str, ...] = ("speed", "accel_lon", "jerk_lon", "accel_lat", "curvature", "jerk_lat")
"""Limit families, in the order of their rows and slacks."""

LATERAL = (3, 4, 5)
"""Families whose bound is a line alpha + beta * (t . v) in the speed (a pair of one-sided rows)."""

COUPLING_ROWS = 6
"""Per-knot terms of the linearisation beyond heading and speed (`coupling`): 0, 1 how a . u(v) and
a . n(v) turn with the velocity; 2, 3, 4 the lateral-jerk row's terms c_n n . a + c_t t . a + c_0
(the braking term of the curvature's rate); 5 the gain g that row is multiplied by (1: none)."""

def no_coupling(batch: int, horizon: int) -> np.ndarray:
    """[B, COUPLING_ROWS, T+1] the coupling of rows at a fixed heading with no braking term (gain 1)."""
    out = np.zeros((batch, COUPLING_ROWS, horizon + 1))
    out[:, 5] = 1.0
    return out


SECANT_MIN = 0.3
"""m/s. Below speed_floor the curvature and lateral-jerk bounds are secants of kappa v^2 through
standstill and max(vref, SECANT_MIN): exact at the reference speed, and never below zero."""

JERK_SPEED_FLOOR = 2.0
"""m/s. The lateral-jerk row's braking term divides by at least this speed: below it 3 a / v grows
without bound, and the row's coefficients with it."""


@dataclass(frozen=True)
class RefineWeights:
    """Cost weights of the refiner's QP (SI units; each multiplies a squared residual)."""

    position: float = 1.0
    """Per m^2 of distance from the raw path (across it) at the first knot."""
    position_end: float = 4.0
    """Position weight at the last knot, as a multiple of `position` (linear ramp in between)."""
    along: float = 0.3
    """Weight of the errors along the raw path (progress, speed) as a fraction of those across it:
    small, so that a raw plan the car cannot meet in time is followed later (or earlier) on its path
    rather than beside it."""
    progress: float = 0.005
    """Weight of the progress error along the raw path (being behind or ahead of it) as a fraction of
    the cross-track weight (`along` weighs the speed along it)."""
    along_huber: float = 2.0
    """m. Beyond this lead or lag the progress error weighs as its distance, not its square (Huber; as
    a square reweighted by along_huber / |lead| at each pass's linearisation): a raw plan far out of
    reach pulls with a bounded force, which a shorter line inside a curve cannot buy much of."""
    accel: float = 0.02
    """Per (m/s^2)^2 of acceleration."""
    jerk: float = 0.01
    """Per (m/s^3)^2 of jerk."""
    heading: float = 1.0
    """Per (m/s)^2 of velocity across the raw path (along it: times `along`, from the raw plan's speed)."""
    slack: float = 1e4
    """Per unit of limit violation, in compliance-scaled row units (L1: exact above the multipliers).
    1e3 lost to the position cost on hard braking (a plan braking at 6 m/s^2 came back at -6.3 m/s^2
    although braking within the limit was feasible); 1e4 holds it at the same speed on the benchmark,
    1e5 too but 2.5x slower."""
    slack_quadratic: float = 1.0
    """Per unit^2 of violation (scaled units): keeps the slack columns well conditioned."""

    def __post_init__(self) -> None:
        for name in ("position", "position_end", "along", "progress", "along_huber", "accel", "jerk", "heading", "slack", "slack_quadratic"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"RefineWeights.{name} must be finite and >= 0, got {value!r}")
        if self.position <= 0.0:
            raise ValueError(f"RefineWeights.position must be > 0 (the plan must be tracked), got {self.position}")
        if not self.along_huber > 0.0:
            raise ValueError(f"RefineWeights.along_huber must be > 0 m, got {self.along_huber}")
        if not 0.0 < self.along <= 1.0:
            raise ValueError(f"RefineWeights.along must be in (0, 1] (a fraction of the cross-track weights), got {self.along}")
        if self.slack_quadratic <= 0.0:
            raise ValueError(f"RefineWeights.slack_quadratic must be > 0, got {self.slack_quadratic}")


@dataclass
class Bounds:
    """Per family and knot: rows r_up - beta t.v <= hi and r_lo + beta t.v >= lo.  Each [B, F, T]."""

    lo: np.ndarray
    hi: np.ndarray
    beta: np.ndarray


@dataclass(frozen=True)
class LimitValues:
    """The limits the QP enforces, as plain numbers (derived once from VehicleParams and Limits)."""

    v_max: float
    a_min: float
    a_max: float
    j_lon: float
    a_lat: float
    kappa_max: float
    yaw_rate_max: float
    kappa_rate_max: float
    speed_floor: float = 0.5
    """m/s. Below this reference speed the curvature and lateral-jerk bounds are their secants through
    standstill and the reference speed (`bounds`)."""
    margin: float = 0.0
    """Fraction every bound is pulled inside its limit, once grown in (`inside`)."""
    margin_ramp: float = 1.0
    """s. The margin grows in as (t / margin_ramp)^2 from t0 (module docstring)."""

    @classmethod
    def from_params(cls, params: VehicleParams, limits: Limits, margin: float = 0.0) -> LimitValues:
        return cls(
            margin=margin,
            v_max=limits.max_speed,
            a_min=limits.min_lon_accel,
            a_max=limits.max_lon_accel,
            j_lon=limits.max_abs_lon_jerk,
            a_lat=limits.max_abs_lat_accel,
            kappa_max=params.kappa_max,
            yaw_rate_max=limits.max_abs_yaw_rate,
            kappa_rate_max=limits.max_steering_rate / params.wheelbase,
        )

    @property
    def v_cross(self) -> float:
        """Speed below which the curvature bound kappa_max v^2 is tighter than the yaw-rate bound."""
        return self.yaw_rate_max / self.kappa_max

    def inside(self, horizon: int, dt: float) -> np.ndarray:
        """[T] the factor each knot's bounds are multiplied by: 1 - margin min(1, (k dt / margin_ramp)^2)."""
        t = np.arange(1, horizon + 1) * dt
        return 1.0 - self.margin * np.minimum(1.0, (t / self.margin_ramp) ** 2)

    def bounds(self, vref: np.ndarray, inside: np.ndarray | None = None) -> Bounds:
        """Bounds per family and knot at the reference speeds.  vref [B, T] -> Bounds of [B, F, T].

        speed [0, v_max]; accel_lon [a_min, a_max]; jerk_lon +-j_lon; accel_lat the tighter of a_lat and
        the yaw-rate line yaw_rate_max * v (exact, where it is the tighter); curvature the tangent of
        kappa_max v^2 at vh = clip(vref, 0, v_cross); jerk_lat +-kappa_rate_max vref^2. Below
        speed_floor the last two are their secants through v = 0 and vs = max(vref, SECANT_MIN),
        kappa_max vs v and kappa_rate_max vs v: exact at the reference speed and lines through v = 0,
        so that near standstill a millimetre sideways is not free (a constant bound there allowed
        curvatures of several 1/m at walking pace, and a car that starts from rest could set off in
        any direction), and, unlike a tangent at a small vh (which is negative below vh / 2), never
        infeasible. The cone they make with speed >= 0 has its tip at rest. Every bound
        of knot k is then multiplied by inside [T] (the margin; default: `inside(T, 0.1)`).
        Compiled (`_bounds`).
        """
        B, T = vref.shape
        if inside is None:
            inside = self.inside(T, 0.1)
        lo, hi, beta = (np.zeros((B, len(FAMILIES), T)) for _ in range(3))
        _bounds(
            np.ascontiguousarray(vref, dtype=np.float64), self.v_max, self.a_min, self.a_max, self.j_lon, self.a_lat,
            self.kappa_max, self.yaw_rate_max, self.kappa_rate_max, self.speed_floor, self.v_cross,
            np.ascontiguousarray(inside, dtype=np.float64), lo, hi, beta,
        )
        return Bounds(lo=lo, hi=hi, beta=beta)


@dataclass(frozen=True)
class Stencils:
    """Weights over the control points (c_{k-2}, c_{k-1}, c_k, c_{k+1}) of knot k."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    acc_prev: np.ndarray
    jerk: np.ndarray

    @classmethod
    def of(cls, dt: float) -> Stencils:
        acc = np.array([0.0, 1.0, -2.0, 1.0]) / dt**2
        acc_prev = np.array([1.0, -2.0, 1.0, 0.0]) / dt**2
        return cls(
            pos=np.array([0.0, 1.0, 4.0, 1.0]) / 6.0,
            vel=np.array([0.0, -1.0, 0.0, 1.0]) / (2.0 * dt),
            acc=acc,
            acc_prev=acc_prev,
            jerk=(acc - acc_prev) / dt,
        )


def knot_matrix(stencil: np.ndarray, knots: np.ndarray, n_points: int) -> np.ndarray:
    """Rows `stencil` at each knot over all control points (array index j + 1 holds c_j).

    stencil [4] over c_{k-2..k+1}; knots [K] -> [K, n_points]. A knot-0 stencil may not use c_{-2}.
    """
    out = np.zeros((len(knots), n_points))
    for row, k in enumerate(knots):
        for j, w in enumerate(stencil):
            if w != 0.0:
                out[row, k - 1 + j] = w
    return out


def initial_points(x0: np.ndarray, dt: float) -> np.ndarray:
    """(p_0, v_0, a_0) [B, 6] -> the fixed control points c_{-1}, c_0, c_1 [B, 3, 2]."""
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    out = np.empty((len(x0), 3, 2))
    for p in range(len(x0)):
        _fixed_points(x0[p], dt, out[p])
    return out


@njit(cache=True)
def _fixed_points(x0, dt, out) -> None:  # noqa: ANN001
    """out [3, 2] <- c_{-1}, c_0, c_1 of one plan's (p_0, v_0, a_0) x0 [6]."""
    for d in range(2):
        p0, v0, a0 = x0[d], x0[2 + d], x0[4 + d]
        c0 = p0 - a0 * (dt * dt / 6.0)
        out[1, d] = c0
        out[2, d] = c0 + dt * v0 + a0 * (dt * dt / 2.0)
        out[0, d] = c0 - dt * v0 + a0 * (dt * dt / 2.0)


@njit(cache=True)
def _base_points(raw_xy, x0, dt, out) -> None:  # noqa: ANN001
    """out [B, T+3, 2] <- `RefineProblem.base_points` of raw_xy [B, T, 2] and x0 [B, 6]."""
    B, T, _ = raw_xy.shape
    for p in range(B):
        _fixed_points(x0[p], dt, out[p, 0:3])
        for k in range(1, T):
            out[p, k + 2, 0], out[p, k + 2, 1] = raw_xy[p, k, 0], raw_xy[p, k, 1]
        for d in range(2):
            out[p, T + 2, d] = 2.0 * raw_xy[p, T - 1, d] - raw_xy[p, T - 2, d]


@dataclass
class PlanValues:
    """One batch of QP data in the fixed pattern: row b of every array is plan b's QP.

    The sparse solvers' form (Px, Ax, l, u) is built on first use: the interior-point path reads only
    the cost's band, the one-sided forms (H, b) and q.
    """

    q: np.ndarray
    """[B, n]"""
    band: np.ndarray
    """[B, 2T, KD+1] the lower band of each plan's cost Hessian P over the offsets (unscaled:
    band[i, d] = P[i, i - d])"""
    points: np.ndarray
    """[B, T+3, 2] the warm-start control points c_bar (fixed ones included); x = 0 is this plan."""
    Hk: np.ndarray
    """[B, T, 2F, 8] the scaled one-sided limit forms h . delta <= b over each knot's 8 variables,
    knot-major (rows f < F: family f's upper rows; F + f: its lower rows, negated)."""
    bk: np.ndarray
    """[B, T, 2F] their right-hand sides."""
    bounds: Bounds
    """the physical bounds the rows were built from"""
    soft: bool = True
    problem: RefineProblem | None = field(default=None, repr=False)
    _sparse: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def H(self) -> np.ndarray:
        """[B, 2FT, 8] the forms in problem order (side, family, knot), as the sparse solvers' rows."""
        B, T, R, C = self.Hk.shape
        return np.swapaxes(self.Hk, 1, 2).reshape(B, R * T, C)

    @property
    def b(self) -> np.ndarray:
        """[B, 2FT] their right-hand sides in problem order."""
        B, T, R = self.bk.shape
        return np.swapaxes(self.bk, 1, 2).reshape(B, R * T)

    def _sparse_form(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._sparse is None:
            self._sparse = self.problem.sparse_form(self.H, self.b, self.soft)
        return self._sparse

    @property
    def Px(self) -> np.ndarray:
        """[B, nnz(P)] CSC data of the upper triangle of cost_scale * P (slacks included)."""
        return self.problem.p_data(self.band)

    @property
    def Ax(self) -> np.ndarray:
        """[B, nnz(A)] CSC data of A."""
        return self._sparse_form()[0]

    @property
    def l(self) -> np.ndarray:  # noqa: E743
        """[B, m] lower bounds of A's rows."""
        return self._sparse_form()[1]

    @property
    def u(self) -> np.ndarray:
        """[B, m] upper bounds of A's rows."""
        return self._sparse_form()[2]


@dataclass(frozen=True)
class _Rows:
    """A fixed sparse matrix [M, N] in compressed rows, applied to batches of 2D points [B, N, 2]."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray

    @classmethod
    def of(cls, dense: np.ndarray) -> _Rows:
        m = sp.csr_matrix(dense)
        m.sort_indices()
        return cls(m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data.astype(np.float64))

    def apply(self, X: np.ndarray) -> np.ndarray:
        """[B, N, 2] -> [B, M, 2]."""
        out = np.empty((X.shape[0], len(self.indptr) - 1, 2))
        _sparse_rows(self.indptr, self.indices, self.data, np.ascontiguousarray(X, dtype=np.float64), out)
        return out


@njit(cache=True)
def _sparse_rows(indptr, indices, data, X, out) -> None:  # noqa: ANN001
    """out[p, i] = sum_e data[e] X[p, indices[e]] over row i's entries (`_Rows.apply`)."""
    for p in range(X.shape[0]):
        for i in range(indptr.shape[0] - 1):
            ax, ay = 0.0, 0.0
            for e in range(indptr[i], indptr[i + 1]):
                j, w = indices[e], data[e]
                ax += w * X[p, j, 0]
                ay += w * X[p, j, 1]
            out[p, i, 0], out[p, i, 1] = ax, ay


@njit(cache=True)
def _cost(points, target, heading, speed, lead, w_pos, progress, along, huber, w_acc, w_jerk, w_head, dt, common, band, q) -> None:  # noqa: ANN001
    """band [B, 2T, KD+1], q [B, 2T] <- each plan's cost Hessian band and gradient at its warm-start
    points [B, T+3, 2] (module docstring: the tracking cost in the frames heading [B, T] toward the
    targets [B, T, 2] and speeds [B, T], the along-track position weight reweighted by the lead
    [B, T]); common [2T, KD+1] is the acceleration and jerk part of the band.

    Knot k (1..T) reads c_{k-1}, c_k, c_{k+1} (array indices k .. k+2) for position, velocity and
    acceleration, and c_{k-2} too for jerk; array index i >= 3 is free point i - 3.
    """
    B, T, _ = target.shape
    sp_ = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)
    sv = (-0.5 / dt, 0.0, 0.5 / dt)
    sa = (1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2)
    sj = (-1.0 / dt**3, 3.0 / dt**3, -3.0 / dt**3, 1.0 / dt**3)
    for p in range(B):
        band[p] = common
        q[p] = 0.0
        for i in range(T):
            c, s = np.cos(heading[p, i]), np.sin(heading[p, i])
            along_p = progress * min(1.0, huber / max(abs(lead[p, i]), 1e-12))  # Huber, as a reweighted square
            # the knot's 2x2 weights a t t' + n n' (t = (c, s), n = (-s, c)) for position and velocity
            pxx, pxy, pyy = along_p * c * c + s * s, (along_p - 1.0) * c * s, along_p * s * s + c * c
            vxx, vxy, vyy = along * c * c + s * s, (along - 1.0) * c * s, along * s * s + c * c
            p0 = p1 = v0 = v1 = a0 = a1 = j0 = j1 = 0.0
            for a in range(3):
                x, y = points[p, i + 1 + a, 0], points[p, i + 1 + a, 1]
                p0, p1 = p0 + sp_[a] * x, p1 + sp_[a] * y
                v0, v1 = v0 + sv[a] * x, v1 + sv[a] * y
                a0, a1 = a0 + sa[a] * x, a1 + sa[a] * y
            for a in range(4):
                j0, j1 = j0 + sj[a] * points[p, i + a, 0], j1 + sj[a] * points[p, i + a, 1]
            rp0, rp1 = p0 - target[p, i, 0], p1 - target[p, i, 1]
            rv0, rv1 = v0 - speed[p, i] * c, v1 - speed[p, i] * s
            wp0, wp1 = w_pos[i] * (pxx * rp0 + pxy * rp1), w_pos[i] * (pxy * rp0 + pyy * rp1)
            wv0, wv1 = w_head * (vxx * rv0 + vxy * rv1), w_head * (vxy * rv0 + vyy * rv1)
            for a in range(3):
                v = i + 1 + a - 3
                if v < 0:
                    continue
                q[p, 2 * v] += 2.0 * (sp_[a] * wp0 + sv[a] * wv0 + w_acc * sa[a] * a0)
                q[p, 2 * v + 1] += 2.0 * (sp_[a] * wp1 + sv[a] * wv1 + w_acc * sa[a] * a1)
                for b in range(a + 1):  # the knot's blocks over points (v, u), lower triangle
                    u = i + 1 + b - 3
                    if u < 0:
                        continue
                    wp, wv = 2.0 * w_pos[i] * sp_[a] * sp_[b], 2.0 * w_head * sv[a] * sv[b]
                    # band[i, d] = P[i, i - d]: (x_v, x_u), (y_v, y_u), (y_v, x_u), and (x_v, y_u) below the diagonal
                    band[p, 2 * v, 2 * (v - u)] += wp * pxx + wv * vxx
                    band[p, 2 * v + 1, 2 * (v - u)] += wp * pyy + wv * vyy
                    band[p, 2 * v + 1, 2 * (v - u) + 1] += wp * pxy + wv * vxy
                    if v != u:
                        band[p, 2 * v, 2 * (v - u) - 1] += wp * pxy + wv * vxy
            for a in range(4):
                v = i + a - 3
                if v >= 0:
                    q[p, 2 * v] += 2.0 * w_jerk * sj[a] * j0
                    q[p, 2 * v + 1] += 2.0 * w_jerk * sj[a] * j1


class RefineProblem:
    """The refiner's QP for one horizon: pattern and the cost's fixed part built once; values per plan
    (batched).

    horizon: T knots after t0; dt: seconds per step; margin: the fraction every bound is pulled inside
    its limit (grown in from t0: `LimitValues.inside`).
    """

    def __init__(
        self,
        horizon: int,
        dt: float,
        params: VehicleParams = VehicleParams(),
        limits: Limits = Limits(),
        weights: RefineWeights = RefineWeights(),
        cost_scale: float = 1e-3,
        margin: float = 0.0,
    ) -> None:
        if horizon < 3:
            raise ValueError(f"horizon must be >= 3 steps, got {horizon}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0 seconds, got {dt}")
        if not (math.isfinite(cost_scale) and cost_scale > 0):
            raise ValueError(f"cost_scale must be finite and > 0, got {cost_scale}")
        if not 0.0 <= margin < 0.5:
            raise ValueError(f"margin must be in [0, 0.5), got {margin}")
        self.horizon, self.dt, self.weights = int(horizon), float(dt), weights
        self.cost_scale = float(cost_scale)
        self.limits = LimitValues.from_params(params, limits, margin)
        self.wheelbase = float(params.wheelbase)
        self.inside = self.limits.inside(self.horizon, self.dt)
        self.stencils = Stencils.of(self.dt)
        T = self.horizon
        F = len(FAMILIES)
        self.n_points = T + 3
        self.n_x = 2 * T
        self.n_slack = F * T
        self.n = self.n_x + self.n_slack
        self.m = 3 * F * T
        self.upper_rows = slice(0, F * T)
        self.lower_rows = slice(F * T, 2 * F * T)
        self.slack_rows = slice(2 * F * T, 3 * F * T)
        # knot k (1..T) uses points c_{k-2..k+1}, array indices k-1 .. k+2
        self.point_index = np.arange(1, T + 1)[:, None] + np.arange(4)[None, :] - 1  # [T, 4]
        self._build_cost()
        self._build_scaling()
        self._build_pattern()

    # ----------------------------------------------------------------- cost (once)
    def _knots(self, stencil: np.ndarray, knots: np.ndarray) -> np.ndarray:
        return knot_matrix(stencil, knots, self.n_points)

    def _build_cost(self) -> None:
        """The acceleration and jerk part of P (`_cost` adds each plan's tracking blocks) and the knot signals."""
        T, w, st = self.horizon, self.weights, self.stencils
        k1 = np.arange(1, T + 1)
        self.w_pos = w.position * (1.0 + (w.position_end - 1.0) * np.arange(T) / (T - 1))
        self.G_pos = self._knots(st.pos, k1)
        self.G_vel = self._knots(st.vel, k1)
        self.G_acc = self._knots(st.acc, k1)
        self.G_jerk = self._knots(st.jerk, k1)
        full = 2.0 * (w.accel * self.G_acc.T @ self.G_acc + w.jerk * self.G_jerk.T @ self.G_jerk)
        free = slice(3, self.n_points)
        self.common_band = interior.band_of(np.kron(full[free, free], np.eye(2)))
        # Banded (about 5 % non-zero): applied as sparse rows they stream 20x fewer bytes than dense.
        self._G_all = _Rows.of(np.concatenate((self.G_pos, self.G_vel, self.G_acc, self.G_jerk)))  # [4T, T+3]

    def cost(self, points: np.ndarray, tracking: Tracking) -> tuple[np.ndarray, np.ndarray]:
        """Per plan: the cost's Hessian band [B, 2T, KD+1] and its gradient at the warm-start points
        [B, T+3, 2] (delta = 0) [B, 2T], unscaled, for the tracking targets and frames."""
        B = points.shape[0]
        band, q = np.empty((B, self.n_x, interior.KD + 1)), np.empty((B, self.n_x))
        w = self.weights
        _cost(
            np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(tracking.target, dtype=np.float64),
            np.ascontiguousarray(tracking.heading, dtype=np.float64), np.ascontiguousarray(tracking.speed, dtype=np.float64),
            np.ascontiguousarray(tracking.lead, dtype=np.float64), self.w_pos, w.progress, w.along, w.along_huber, w.accel, w.jerk,
            w.heading, self.dt, self.common_band, band, q,
        )
        return band, q

    def straight_tracking(self, batch: int = 1) -> Tracking:
        """Targets of a straight path along x (all at the origin, speed 0): frames at heading 0."""
        T = self.horizon
        return Tracking(np.zeros((batch, T, 2)), np.zeros((batch, T)), np.zeros((batch, T)), np.zeros((batch, T)))

    def dense_p(self, band: np.ndarray) -> np.ndarray:
        """One plan's band [2T, KD+1] -> P [2T, 2T] (symmetric)."""
        n = band.shape[0]
        P = np.zeros((n, n))
        for d in range(band.shape[1]):
            idx = np.arange(d, n)
            P[idx, idx - d] = band[d:, d]
            P[idx - d, idx] = band[d:, d]
        return P

    def _build_scaling(self) -> None:
        """Row scales 1 / sqrt(g' P^-1 g) per family and knot: the cost of a straight path along x,
        longitudinal rows along x, lateral rows along y (beta = 0)."""
        T, st = self.horizon, self.stencils
        band, _ = self.cost(np.zeros((1, self.n_points, 2)), self.straight_tracking())
        Q = np.linalg.inv(self.dense_p(band[0]))
        stencil_of = [st.vel, st.acc, st.jerk, st.acc, st.acc, st.jerk]
        axis_of = [0, 0, 0, 1, 1, 1]
        self.scale = np.zeros((len(FAMILIES), T))
        for f, (s, d) in enumerate(zip(stencil_of, axis_of)):
            g = self._knots(s, np.arange(1, T + 1))[:, 3:]  # free points only
            Qd = Q[d::2, d::2]
            compliance = np.einsum("ij,jk,ik->i", g, Qd, g)
            self.scale[f] = 1.0 / np.sqrt(compliance)

    # ----------------------------------------------------------------- pattern (once)
    def _build_pattern(self) -> None:
        """A's CSC pattern and the index map from the per-plan coefficient arrays into its data; P's
        pattern (every entry the cost can fill: same axis within 3 points, across axes within 2) and
        the index map from the band into its data."""
        T, F, st = self.horizon, len(FAMILIES), self.stencils
        support = [
            st.vel != 0,
            st.acc != 0,
            (st.acc != 0) | (st.acc_prev != 0),
            (st.acc != 0) | (st.vel != 0),
            (st.acc != 0) | (st.vel != 0),
            (st.acc != 0) | (st.acc_prev != 0),
        ]
        rows, cols, src = [], [], []  # src >= 0: index into W.ravel(); < 0: constant -1 - src
        consts = [-1.0, 1.0]
        shape_w = (2, F, T, 4, 2)
        for side in (0, 1):
            for f in range(F):
                for k in range(1, T + 1):
                    row = side * F * T + f * T + (k - 1)
                    for j in range(4):
                        point = k - 2 + j  # c_point
                        if point < 2 or not support[f][j]:
                            continue
                        for d in (0, 1):
                            rows.append(row)
                            cols.append(2 * (point - 2) + d)
                            src.append(int(np.ravel_multi_index((side, f, k - 1, j, d), shape_w)))
                    rows.append(row)
                    cols.append(self.n_x + f * T + (k - 1))
                    src.append(-1 - side)  # -1 in the upper row, +1 in the lower row
        for i in range(F * T):
            rows.append(2 * F * T + i)
            cols.append(self.n_x + i)
            src.append(-2)  # +1
        rows, cols, src = np.asarray(rows), np.asarray(cols), np.asarray(src)
        order = np.lexsort((rows, cols))
        rows, cols, src = rows[order], cols[order], src[order]
        key = cols * self.m + rows
        if np.any(key[1:] == key[:-1]):
            raise AssertionError("duplicate (row, col) entries in A's pattern: the index map must be one-to-one")
        self.A_indices = rows.astype(np.int32)
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        np.add.at(indptr, cols + 1, 1)
        self.A_indptr = np.cumsum(indptr).astype(np.int32)
        self._a_from_w = np.nonzero(src >= 0)[0]
        self._a_w_src = src[src >= 0]
        self._a_const = np.nonzero(src < 0)[0]
        self._a_const_val = np.asarray(consts)[-1 - src[src < 0]]
        # The limit rows alone (no slack-bound rows), for solvers that take variable bounds (piqp).
        keep = rows < 2 * F * T
        self._g_from_a = np.flatnonzero(keep)
        self.G_indices = rows[keep].astype(np.int32)
        g_ptr = np.zeros(self.n + 1, dtype=np.int64)
        np.add.at(g_ptr, cols[keep] + 1, 1)
        self.G_indptr = np.cumsum(g_ptr).astype(np.int32)
        self._build_p_pattern()
        # One-sided forms for the warm start: 8 variable columns per row (fixed points -> weight 0).
        pts = self.point_index - 1  # c index per (knot, j): k-2+j
        var = np.where(pts >= 2, pts - 2, 0)
        self._form_free = np.broadcast_to((pts >= 2)[:, :, None], (T, 4, 2)).reshape(T, 8)
        self._form_free_f = np.ascontiguousarray(self._form_free, dtype=np.float64)
        self._vel_prev = np.array([-1.0, 0.0, 1.0, 0.0]) / (2.0 * self.dt)  # v_{k-1} over c_{k-2..k+1}
        cols8 = (2 * var[:, :, None] + np.arange(2)[None, None, :]).reshape(T, 8)
        self.form_cols = np.tile(cols8, (2 * F, 1))  # [2FT, 8]

    def _build_p_pattern(self) -> None:
        """P's upper triangle in CSC: offsets (same axis within 3 points, across within 2), then the
        slacks' diagonal; `_p_from_band` maps the offsets' entries to (column, column - row) of the band."""
        p_rows, p_cols = [], []
        for c in range(self.n_x):
            for r in range(max(0, c - interior.KD), c + 1):
                same = (r % 2) == (c % 2)
                if (same and c // 2 - r // 2 <= 3) or (not same and c // 2 - r // 2 <= 2):
                    p_rows.append(r)
                    p_cols.append(c)
        p_rows, p_cols = np.asarray(p_rows), np.asarray(p_cols)
        self._p_from_band = p_cols * (interior.KD + 1) + (p_cols - p_rows)
        slack = np.arange(self.n_x, self.n)
        self.P_indices = np.concatenate((p_rows, slack)).astype(np.int32)
        counts = np.bincount(np.concatenate((p_cols, slack)), minlength=self.n)
        self.P_indptr = np.concatenate(([0], np.cumsum(counts))).astype(np.int32)

    # ----------------------------------------------------------------- values (per call)
    def p_data(self, band: np.ndarray) -> np.ndarray:
        """Bands [B, 2T, KD+1] -> [B, nnz(P)] the CSC data of cost_scale * P's upper triangle (slacks too)."""
        B = band.shape[0]
        out = np.empty((B, len(self.P_indices)))
        n_off = len(self._p_from_band)
        out[:, :n_off] = band.reshape(B, -1)[:, self._p_from_band] * self.cost_scale
        out[:, n_off:] = self.cost_scale * self.weights.slack_quadratic
        return out

    def P_csc(self, Px: np.ndarray) -> sp.csc_matrix:
        """cost_scale * P's upper triangle with the fixed pattern and data `Px` [nnz(P)] (explicit zeros kept)."""
        Px = np.asarray(Px, dtype=np.float64)
        if Px.shape != (len(self.P_indices),):
            raise ValueError(f"Px must have shape ({len(self.P_indices)},) for this pattern, got {Px.shape}")
        return sp.csc_matrix((Px.copy(), self.P_indices.copy(), self.P_indptr.copy()), shape=(self.n, self.n))

    def A_csc(self, Ax: np.ndarray) -> sp.csc_matrix:
        """A with the fixed pattern and data `Ax` [nnz] (explicit zeros kept)."""
        Ax = np.asarray(Ax, dtype=np.float64)
        if Ax.shape != (len(self.A_indices),):
            raise ValueError(f"Ax must have shape ({len(self.A_indices)},) for this pattern, got {Ax.shape}")
        return sp.csc_matrix((Ax.copy(), self.A_indices.copy(), self.A_indptr.copy()), shape=(self.m, self.n))

    @property
    def A_nnz(self) -> int:
        return len(self.A_indices)

    def G_csc(self, Ax: np.ndarray) -> sp.csc_matrix:
        """The limit rows of A (upper and lower rows, no slack-bound rows) from A's data `Ax` [nnz]."""
        data = np.asarray(Ax, dtype=np.float64)[self._g_from_a]
        return sp.csc_matrix((data, self.G_indices.copy(), self.G_indptr.copy()), shape=(2 * self.n_slack, self.n))

    def unconstrained(self, q: np.ndarray, band: np.ndarray) -> np.ndarray:
        """The minimiser of the tracking cost alone, delta [B, 2T], for q [B, n] and the cost's bands
        [B, 2T, KD+1] (one banded Cholesky solve each)."""
        rhs = np.ascontiguousarray(q[:, : self.n_x], dtype=np.float64) * (-1.0 / self.cost_scale)
        return interior.solve_banded(np.ascontiguousarray(band), rhs)

    def base_points(self, raw_xy: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Warm-start control points [B, T+3, 2]: fixed c_{-1..1} from x0, c_j = raw_j, c_{T+1} extrapolated."""
        out = np.empty((raw_xy.shape[0], self.n_points, 2))
        _base_points(np.ascontiguousarray(raw_xy, dtype=np.float64), np.ascontiguousarray(x0, dtype=np.float64), self.dt, out)
        return out

    def knot_velocity(self, points: np.ndarray) -> np.ndarray:
        """Velocity [B, T, 2] at knots 1..T of control points [B, T+3, 2]."""
        return (points[:, 3:] - points[:, 1:-2]) / (2.0 * self.dt)

    def forms(self, theta: np.ndarray, beta: np.ndarray, coupling: np.ndarray | None = None) -> np.ndarray:
        """Unscaled limit-row coefficients W [B, 2, F, T, 4, 2] over (point j, xy) of each knot.

        theta [B, T+1] headings at knots 0..T; beta [B, F, T] speed coefficients of the lateral lines;
        coupling [B, COUPLING_ROWS, T+1] (see `coupling`) or None (the rows of a fixed heading).
        Side 0 holds r_up (r - beta t.v), side 1 r_lo (r + beta t.v). Compiled (`_forms`): numpy took
        about 50 us a plan in small broadcasts.
        """
        st = self.stencils
        B = theta.shape[0]
        if coupling is None:
            coupling = no_coupling(B, self.horizon)
        W = np.empty((B, 2, len(FAMILIES), self.horizon, 4, 2))
        _forms(
            np.ascontiguousarray(theta, dtype=np.float64), np.ascontiguousarray(beta, dtype=np.float64),
            np.ascontiguousarray(coupling, dtype=np.float64), st.vel, st.acc, st.acc_prev, self._vel_prev, self.dt,
            W,
        )
        return W

    def values(
        self,
        raw_xy: np.ndarray,
        x0: np.ndarray,
        tracking: Tracking,
        theta: np.ndarray,
        vref: np.ndarray,
        soft: bool = True,
        coupling: np.ndarray | None = None,
        base: np.ndarray | None = None,
    ) -> PlanValues:
        """QP data for a batch of plans.

        raw_xy: [B, T, 2] raw positions (the warm start); x0: [B, 6] (p0, v0, a0) at t0;
        tracking: the cost's targets and frames (`path.Tracking`, [B, T] each);
        theta: [B, T+1] the limits' reference headings at knots 0..T (knot 0: the ego's yaw);
        vref: [B, T] their reference speeds (m/s) at knots 1..T. soft=False pins every slack at 0.
        coupling: [B, COUPLING_ROWS, T+1] or None (see `coupling`): the heading's dependence on the velocity.
        base: `base_points(raw_xy, x0)` when the caller has them (they are not modified).
        """
        B, T, F = raw_xy.shape[0], self.horizon, len(FAMILIES)
        w = self.weights
        pts = self.base_points(raw_xy, x0) if base is None else base
        bnd = self.limits.bounds(vref, self.inside)
        if coupling is None:
            coupling = no_coupling(B, T)
        st = self.stencils
        H, b = np.empty((B, T, 2 * F, 8)), np.empty((B, T, 2 * F))
        _one_sided_rows(
            np.ascontiguousarray(theta, dtype=np.float64), bnd.beta, np.ascontiguousarray(coupling, dtype=np.float64),
            st.vel, st.acc, st.acc_prev, self._vel_prev, self.dt, self.scale, self._form_free_f,
            np.ascontiguousarray(pts, dtype=np.float64), bnd.lo, bnd.hi, H, b,
        )
        band, grad = self.cost(pts, tracking)
        q = np.empty((B, self.n))
        q[:, : self.n_x] = grad * self.cost_scale
        q[:, self.n_x :] = w.slack * self.cost_scale
        return PlanValues(q=q, band=band, points=pts, Hk=H, bk=b, bounds=bnd, soft=soft, problem=self)

    def sparse_form(self, H: np.ndarray, b: np.ndarray, soft: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ax [B, nnz], l [B, m], u [B, m]) of the sparse solvers' form l <= A (delta, s) <= u.

        H [B, 2FT, 8] the one-sided forms (`values`); b [B, 2FT] their bounds (hi, -lo). A holds the
        rows r_up and r_lo themselves: the lower forms negated back (A has no fixed-point columns).
        """
        B, FT = H.shape[0], self.n_slack
        W = H.reshape(B, 2, FT * 8).copy()
        W[:, 1] *= -1.0
        Ax = np.empty((B, self.A_nnz))
        Ax[:, self._a_from_w] = W.reshape(B, -1)[:, self._a_w_src]
        Ax[:, self._a_const] = self._a_const_val
        l = np.empty((B, self.m))  # noqa: E741
        u = np.empty((B, self.m))
        l[:, self.upper_rows] = -np.inf
        u[:, self.upper_rows] = b[:, :FT]
        l[:, self.lower_rows] = -b[:, FT:]
        u[:, self.lower_rows] = np.inf
        l[:, self.slack_rows] = 0.0
        u[:, self.slack_rows] = np.inf if soft else 0.0
        return Ax, l, u

    # ----------------------------------------------------------------- reading a solution
    def control_points(self, x: np.ndarray, base: np.ndarray) -> np.ndarray:
        """Solution vectors [B, n] and warm-start points [B, T+3, 2] -> control points [B, T+3, 2]."""
        out = base.copy()
        out[:, 3:] += x[:, : self.n_x].reshape(x.shape[0], self.horizon, 2)
        return out

    def knot_signals(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Control points [B, T+3, 2] -> positions, velocity, accel, jerk [B, T, 2] at knots 1..T."""
        T = self.horizon
        out = self._G_all.apply(points)
        return {"positions": out[:, :T], "velocity": out[:, T : 2 * T], "accel": out[:, 2 * T : 3 * T], "jerk": out[:, 3 * T :]}

    def slacks(self, x: np.ndarray) -> np.ndarray:
        """[B, n] -> slacks [B, F, T] (scaled row units)."""
        return x[:, self.n_x :].reshape(x.shape[0], len(FAMILIES), self.horizon)


    @staticmethod
    def coupling(velocity: np.ndarray, accel: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """How the along- and across-heading accelerations turn with the velocity, at a linearisation point.

        velocity, accel [B, T, 2] at knots 1..T of the point (a previous solution); moving [B, T]
        (False: no coupling there). -> [B, COUPLING_ROWS, T+1], rows 0 and 1 set (knot 0: 0, its
        velocity is fixed), the others 0: with u, n the
        point's unit heading and normal, a . u(v) ~ u . a + (n . a_ref / |v_ref|) n . v and
        a . n(v) ~ n . a - (u . a_ref / |v_ref|) n . v (first order in v; n . v_ref = 0). Without these
        terms the rows of a fixed heading let a solution that wants more than a_max put the rest of its
        acceleration sideways, which turns its velocity: measured, 0.3 rad and 1.3 m/s^2 over a_max.
        """
        out = no_coupling(velocity.shape[0], velocity.shape[1])
        _coupling(np.ascontiguousarray(velocity, dtype=np.float64), np.ascontiguousarray(accel, dtype=np.float64), moving, out)
        return out

    def jerk_terms(self, a_lon: np.ndarray, a_lat: np.ndarray, speed: np.ndarray, coupling: np.ndarray) -> np.ndarray:
        """coupling [B, COUPLING_ROWS, T+1] with rows 2..4 set from reference accelerations along and
        across the heading a_lon, a_lat [B, T] at speeds [B, T] (module docstring); a copy."""
        out = np.array(coupling, dtype=np.float64)
        _jerk_terms(
            np.ascontiguousarray(a_lon, dtype=np.float64), np.ascontiguousarray(a_lat, dtype=np.float64),
            np.ascontiguousarray(speed, dtype=np.float64), JERK_SPEED_FLOOR, self.wheelbase, self.limits.kappa_max, out,
        )
        return out

    def relinearise(
        self, velocity: np.ndarray, accel: np.ndarray, x0: np.ndarray, theta: np.ndarray, vref: np.ndarray,
        ok: np.ndarray, tolerance: np.ndarray, moving_speed: float = 0.5,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A solution's own linearisation and how far it breaks the limits there, in one compiled pass.

        velocity, accel [B, T, 2] at knots 1..T; x0 [B, 6]; theta [B, T+1], vref [B, T] the previous
        linearisation; ok [B] (False: keep it); tolerance [F] per family. Where the solution moves
        (faster than moving_speed, and ok) the heading is its velocity's and the coupling
        (`coupling`) is its own; the speed is its own wherever ok. -> (excess [B, F]: each family's
        largest excess of the limits linearised at the new headings and speeds (no coupling: n . v = 0
        there, its jerk terms kept), as a multiple of `tolerance`; theta [B, T+1]; vref [B, T];
        coupling [B, COUPLING_ROWS, T+1]).
        """
        B, T = vref.shape
        new_theta, new_vref = np.empty((B, T + 1)), np.empty((B, T))
        coupling, excess = np.empty((B, COUPLING_ROWS, T + 1)), np.empty((B, len(FAMILIES)))
        lim = self.limits
        _relinearise(
            np.ascontiguousarray(velocity, dtype=np.float64), np.ascontiguousarray(accel, dtype=np.float64),
            np.ascontiguousarray(x0, dtype=np.float64), np.ascontiguousarray(theta, dtype=np.float64),
            np.ascontiguousarray(vref, dtype=np.float64), ok, moving_speed, np.asarray(tolerance, dtype=np.float64),
            lim.v_max, lim.a_min, lim.a_max, lim.j_lon, lim.a_lat, lim.kappa_max, lim.yaw_rate_max,
            lim.kappa_rate_max, lim.speed_floor, lim.v_cross, self.inside, JERK_SPEED_FLOOR, self.wheelbase, self.dt,
            excess, new_theta, new_vref, coupling,
        )
        return excess, new_theta, new_vref, coupling

    def limit_values(
        self,
        velocity: np.ndarray,
        accel: np.ndarray,
        x0: np.ndarray,
        theta: np.ndarray,
        beta: np.ndarray,
        coupling: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The linearised limits' row values (r_up, r_lo) per family at knots 1..T, physical units.

        velocity, accel [B, T, 2]; x0 [B, 6]; theta [B, T+1] (knot 0 first); beta [B, F, T];
        coupling [B, COUPLING_ROWS, T+1] or None, as the rows were built with (`values`).
        """
        B, F, T = len(x0), len(FAMILIES), self.horizon
        r_up, r_lo = np.empty((B, F, T)), np.empty((B, F, T))
        _limit_rows(
            np.ascontiguousarray(velocity, dtype=np.float64), np.ascontiguousarray(accel, dtype=np.float64),
            np.ascontiguousarray(x0, dtype=np.float64), np.ascontiguousarray(theta, dtype=np.float64),
            np.ascontiguousarray(beta, dtype=np.float64),
            no_coupling(B, T) if coupling is None else np.ascontiguousarray(coupling, dtype=np.float64),
            self.dt, r_up, r_lo,
        )
        return r_up, r_lo

    def model_violations(
        self,
        velocity: np.ndarray,
        accel: np.ndarray,
        x0: np.ndarray,
        theta: np.ndarray,
        bounds: Bounds,
        coupling: np.ndarray | None = None,
    ) -> np.ndarray:
        """How far each linearised limit is broken (0 when held), physical units.  -> [B, F, T]."""
        r_up, r_lo = self.limit_values(velocity, accel, x0, theta, bounds.beta, coupling)
        out = np.empty_like(r_up)
        _excess_rows(r_up, r_lo, bounds.lo, bounds.hi, out)
        return out

    def worst_violations(self, excess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`model_violations` excess [B, F, T] reduced in one compiled pass: (the largest per family
        [B, F], physical units; the largest over families and knots in compliance-scaled row units [B])."""
        worst, worst_scaled = np.empty(excess.shape[:2]), np.empty(len(excess))
        _worst_excess(excess, self.scale, worst, worst_scaled)
        return worst, worst_scaled


@njit(cache=True)
def _knot_forms(cos_t, sin_t, beta, coupling, k, vel, acc, accp, velp, dt, out) -> None:  # noqa: ANN001
    """out [2, F, 4, 2] <- one plan's limit rows at knot k + 1 (cos_t, sin_t [T+1]: its headings' cosines
    and sines; beta [F, T], coupling [COUPLING_ROWS, T+1]).

    With unit heading t_k, normal n_k and coupling (w_lon, w_lat) at k:
      speed     vel . t_k
      accel_lon acc . t_k + w_lon_k vel . n_k                 (a . u(v) to first order in v)
      jerk_lon  (accel_lon_k - accel_lon_{k-1}) / dt,  accel_lon_{k-1} = accp . t_{k-1} + w_lon_{k-1} velp . n_{k-1}
      lateral   acc . n_k + w_lat_k vel . n_k  -+ beta vel . t_k  (side 0 / side 1)
      jerk_lat  (acc - accp) . n_k / dt + c_n acc . n_k + c_t acc . t_k  -+ beta vel . t_k
    Families other than the lateral lines have the same row on both sides; the constant c_0 of the
    lateral-jerk row is added where the rows are evaluated (`_one_sided_rows`, `_limit_rows`).
    """
    ck, sk = cos_t[k + 1], sin_t[k + 1]
    cq, sq = cos_t[k], sin_t[k]
    wl_k, wl_q, wt_k = coupling[0, k + 1], coupling[0, k], coupling[1, k + 1]
    jn, jt, jg = coupling[2, k + 1], coupling[3, k + 1], coupling[5, k + 1]
    for d in range(2):
        t_k = ck if d == 0 else sk
        n_k = -sk if d == 0 else ck
        t_q = cq if d == 0 else sq
        n_q = -sq if d == 0 else cq
        for j in range(4):
            along_v = vel[j] * t_k
            a_lon = acc[j] * t_k + wl_k * (vel[j] * n_k)
            a_lon_prev = accp[j] * t_q + wl_q * (velp[j] * n_q)
            across = acc[j] * n_k + wt_k * (vel[j] * n_k)
            jerk_lat = jg * ((acc[j] * n_k - accp[j] * n_k) / dt + jn * (acc[j] * n_k) + jt * (acc[j] * t_k))
            for side in range(2):
                out[side, 0, j, d] = along_v
                out[side, 1, j, d] = a_lon
                out[side, 2, j, d] = (a_lon - a_lon_prev) / dt
            for f in LATERAL:  # a constant tuple: unrolled (iterating an array argument cost 2.5x the function)
                shift = beta[f, k] * along_v
                row = jerk_lat if f == 5 else across
                out[0, f, j, d] = row - shift
                out[1, f, j, d] = row + shift


@njit(cache=True)
def _forms(theta, beta, coupling, vel, acc, accp, velp, dt, W) -> None:  # noqa: ANN001
    """W [B, 2, F, T, 4, 2] <- the limit rows of `RefineProblem.forms`, per plan and knot (`_knot_forms`)."""
    B, T1 = theta.shape
    out = np.empty((2, W.shape[2], 4, 2))
    for p in range(B):
        cos_t, sin_t = np.cos(theta[p]), np.sin(theta[p])
        for k in range(T1 - 1):
            _knot_forms(cos_t, sin_t, beta[p], coupling[p], k, vel, acc, accp, velp, dt, out)
            W[p, :, :, k] = out


@njit(cache=True)
def _one_sided_rows(theta, beta, coupling, vel, acc, accp, velp, dt, scale, free, points, lo, hi, H, b) -> None:  # noqa: ANN001
    """The rows of `RefineProblem.values` in one pass, knot-major: H [B, T, 2F, 8], b [B, T, 2F].

    Per knot, the rows of `_knot_forms` times their compliance scale [F, T], evaluated at the warm-start
    points [B, T+3, 2] (r0); h . delta <= b with the fixed points' weights dropped (free [T, 8]) and the
    lower rows negated: b = hi scale - r0 (upper), -(lo scale - r0) (lower); lo, hi [B, F, T].
    """
    B, T1 = theta.shape
    F = scale.shape[0]
    out = np.empty((2, F, 4, 2))
    one_row = np.ones(F, dtype=np.bool_)  # the same row on both sides: all but the lateral lines
    for f in LATERAL:
        one_row[f] = False
    for p in range(B):
        cos_t, sin_t = np.cos(theta[p]), np.sin(theta[p])
        for k in range(T1 - 1):
            _knot_forms(cos_t, sin_t, beta[p], coupling[p], k, vel, acc, accp, velp, dt, out)
            for f in range(F):
                sc = scale[f, k]
                for side in range(2):
                    if side == 1 and one_row[f]:  # the upper row negated; r0 is the upper row's
                        for c in range(8):
                            H[p, k, F + f, c] = -H[p, k, f, c]
                    else:
                        sign = 1.0 if side == 0 else -1.0
                        r0 = coupling[p, 5, k + 1] * coupling[p, 4, k + 1] * sc if f == 5 else 0.0  # the lateral-jerk row's constant
                        for j in range(4):
                            for d in range(2):
                                h = out[side, f, j, d] * sc
                                r0 += h * points[p, k + j, d]  # knot k + 1 uses c_{k-1 .. k+2}: index k .. k+3
                                H[p, k, side * F + f, 2 * j + d] = sign * h * free[k, 2 * j + d]
                    if side == 0:
                        b[p, k, f] = hi[p, f, k] * sc - r0
                    else:
                        b[p, k, F + f] = r0 - lo[p, f, k] * sc


@njit(cache=True)
def _limit_rows(velocity, accel, x0, theta, beta, coupling, dt, r_up, r_lo) -> None:  # noqa: ANN001
    """r_up, r_lo [B, F, T] <- `RefineProblem.limit_values`: the rows of `_forms` evaluated at a
    trajectory's knot velocity and acceleration (knot 0: x0's), in physical units.

    With t_k, n_k the heading and normal at knot k and v_across_k = v_k . n_k (0 at knot 0 but for x0's):
      speed v_k . t_k; accel_lon a_k . t_k + w_lon_k v_across_k; jerk_lon its difference over dt;
      lateral a_k . n_k + w_lat_k v_across_k -+ beta v_k . t_k; jerk_lat (a_k - a_{k-1}) . n_k / dt
      + c_n a_k . n_k + c_t a_k . t_k + c_0, times g (coupling rows 2 .. 5).
    """
    B, T, _ = velocity.shape
    for p in range(B):
        c0, s0 = np.cos(theta[p, 0]), np.sin(theta[p, 0])
        ax, ay = x0[p, 4], x0[p, 5]
        across0 = -x0[p, 2] * s0 + x0[p, 3] * c0
        lon_prev = ax * c0 + ay * s0 + coupling[p, 0, 0] * across0
        for k in range(T):
            c, s = np.cos(theta[p, k + 1]), np.sin(theta[p, k + 1])
            vx, vy, bx, by = velocity[p, k, 0], velocity[p, k, 1], accel[p, k, 0], accel[p, k, 1]
            v_lon = vx * c + vy * s
            across = -vx * s + vy * c
            a_lon = bx * c + by * s + coupling[p, 0, k + 1] * across
            a_lat = -bx * s + by * c + coupling[p, 1, k + 1] * across
            jerk_lat = (-(bx - ax) * s + (by - ay) * c) / dt
            jerk_lat += coupling[p, 2, k + 1] * (-bx * s + by * c) + coupling[p, 3, k + 1] * (bx * c + by * s) + coupling[p, 4, k + 1]
            jerk_lat *= coupling[p, 5, k + 1]
            rows = (v_lon, a_lon, (a_lon - lon_prev) / dt, a_lat, a_lat, jerk_lat)
            for f in range(6):
                shift = beta[p, f, k] * v_lon
                r_up[p, f, k] = rows[f] - shift
                r_lo[p, f, k] = rows[f] + shift
            lon_prev, ax, ay = a_lon, bx, by


@njit(cache=True)
def _over(r_up: float, r_lo: float, lo: float, hi: float) -> float:
    """How far a limit's row pair is outside [lo, hi] (0 when held): max(r_up - hi, lo - r_lo, 0)."""
    return max(r_up - hi, lo - r_lo, 0.0)


@njit(cache=True)
def _excess_rows(r_up, r_lo, lo, hi, out) -> None:  # noqa: ANN001
    """out [B, F, T] <- `_over` of the rows and bounds [B, F, T]."""
    B, F, T = r_up.shape
    for p in range(B):
        for f in range(F):
            for k in range(T):
                out[p, f, k] = _over(r_up[p, f, k], r_lo[p, f, k], lo[p, f, k], hi[p, f, k])


@njit(cache=True)
def _worst_excess(excess, scale, worst, worst_scaled) -> None:  # noqa: ANN001
    """worst [B, F], worst_scaled [B] <- `RefineProblem.worst_violations` of excess [B, F, T]."""
    B, F, T = excess.shape
    for p in range(B):
        top = 0.0
        for f in range(F):
            w = 0.0
            for k in range(T):
                w = max(w, excess[p, f, k])
                top = max(top, excess[p, f, k] * scale[f, k])
            worst[p, f] = w
        worst_scaled[p] = top


@njit(cache=True)
def _bounds(vref, v_max, a_min, a_max, j_lon, a_lat, kappa_max, yaw_rate_max, kappa_rate_max, floor, v_cross, inside, lo, hi, beta) -> None:  # noqa: ANN001
    """lo, hi, beta [B, F, T] <- `LimitValues.bounds` at reference speeds vref [B, T] (zeros in),
    knot k's scaled by inside[k]."""
    B, T = vref.shape
    for p in range(B):
        for k in range(T):
            vr = max(vref[p, k], 0.0)
            slow = vr < floor
            hi[p, 0, k], hi[p, 1, k], hi[p, 2, k] = v_max, a_max, j_lon
            lo[p, 1, k], lo[p, 2, k] = a_min, -j_lon
            if yaw_rate_max * vr < a_lat:  # the yaw-rate line, exact at every speed
                hi[p, 3, k], beta[p, 3, k] = 0.0, yaw_rate_max
            else:
                hi[p, 3, k] = a_lat
            if slow:  # kappa_max v^2 and kappa_rate_max v^2 by their secants from 0 to vref
                vs = max(vr, SECANT_MIN)
                beta[p, 4, k], beta[p, 5, k] = kappa_max * vs, kappa_rate_max * vs
            else:
                vh = min(vr, v_cross)
                hi[p, 4, k], beta[p, 4, k] = -kappa_max * vh * vh, 2.0 * kappa_max * vh
                hi[p, 5, k] = kappa_rate_max * vr * vr
            for f in (3, 4, 5):
                lo[p, f, k] = -hi[p, f, k]
            f = inside[k]
            for j in range(lo.shape[1]):
                lo[p, j, k] *= f
                hi[p, j, k] *= f
                beta[p, j, k] *= f


@njit(cache=True)
def _jerk_terms(a_lon, a_lat, speed, floor, wheelbase, kappa_max, out) -> None:  # noqa: ANN001
    """out [B, COUPLING_ROWS, T+1] rows 2..5 <- the lateral-jerk row's terms and gain (module
    docstring) at the reference accelerations along and across a_lon, a_lat [B, T] and speeds [B, T]
    (knot 0: none)."""
    B, T = speed.shape
    for p in range(B):
        out[p, 2:5, 0] = 0.0
        out[p, 5, 0] = 1.0
        for k in range(T):
            v = max(speed[p, k], floor)
            inv = 3.0 / v
            out[p, 2, k + 1] = -a_lon[p, k] * inv
            out[p, 3, k + 1] = -a_lat[p, k] * inv
            out[p, 4, k + 1] = a_lat[p, k] * a_lon[p, k] * inv
            kappa = min(abs(a_lat[p, k]) / (v * v), kappa_max)
            out[p, 5, k + 1] = 1.0 / (1.0 + (wheelbase * kappa) ** 2)


@njit(cache=True)
def _coupling(velocity, accel, moving, out) -> None:  # noqa: ANN001
    """out [B, COUPLING_ROWS, T+1] rows 0, 1 <- `RefineProblem.coupling` (knot 0 and knots not moving: 0)."""
    B, T, _ = velocity.shape
    for p in range(B):
        out[p, 0:2, 0] = 0.0
        for k in range(T):
            vx, vy, ax, ay = velocity[p, k, 0], velocity[p, k, 1], accel[p, k, 0], accel[p, k, 1]
            if not moving[p, k]:
                out[p, 0, k + 1], out[p, 1, k + 1] = 0.0, 0.0
                continue
            inv = 1.0 / max(np.sqrt(vx * vx + vy * vy), 1e-9)
            ux, uy = vx * inv, vy * inv  # unit heading; normal (-uy, ux)
            out[p, 0, k + 1] = (-ax * uy + ay * ux) * inv
            out[p, 1, k + 1] = -(ax * ux + ay * uy) * inv


@njit(cache=True)
def _relinearise(velocity, accel, x0, theta, vref, ok, moving_speed, tolerance, v_max, a_min, a_max, j_lon, a_lat, kappa_max, yaw_rate_max, kappa_rate_max, floor, v_cross, inside, jerk_floor, wheelbase, dt, excess, new_theta, new_vref, coupling) -> None:  # noqa: ANN001
    """`RefineProblem.relinearise`: the new linearisation, then the rows of `_limit_rows` at it against
    the bounds of `_bounds` at its speeds."""
    B, T, _ = velocity.shape
    F = tolerance.shape[0]
    moving = np.empty((B, T), dtype=np.bool_)
    for p in range(B):
        new_theta[p, 0] = theta[p, 0]
        for k in range(T):
            vx, vy = velocity[p, k, 0], velocity[p, k, 1]
            speed = np.sqrt(vx * vx + vy * vy)
            moving[p, k] = ok[p] and speed > moving_speed
            new_theta[p, k + 1] = np.arctan2(vy, vx) if moving[p, k] else theta[p, k + 1]
            new_vref[p, k] = speed if ok[p] else vref[p, k]
    _coupling(velocity, accel, moving, coupling)
    a_lon, a_lat_ = np.empty((B, T)), np.empty((B, T))
    for p in range(B):
        for k in range(T):
            c, s = np.cos(new_theta[p, k + 1]), np.sin(new_theta[p, k + 1])
            a_lon[p, k] = accel[p, k, 0] * c + accel[p, k, 1] * s
            a_lat_[p, k] = -accel[p, k, 0] * s + accel[p, k, 1] * c
    _jerk_terms(a_lon, a_lat_, new_vref, jerk_floor, wheelbase, kappa_max, coupling)
    lo, hi, beta = np.zeros((B, F, T)), np.zeros((B, F, T)), np.zeros((B, F, T))
    _bounds(new_vref, v_max, a_min, a_max, j_lon, a_lat, kappa_max, yaw_rate_max, kappa_rate_max, floor, v_cross, inside, lo, hi, beta)
    r_up, r_lo = np.empty((B, F, T)), np.empty((B, F, T))
    own = coupling.copy()  # at its own heading: no turn with the velocity (n . v = 0), the jerk terms kept
    own[:, 0:2] = 0.0
    _limit_rows(velocity, accel, x0, new_theta, beta, own, dt, r_up, r_lo)
    for p in range(B):
        for f in range(F):
            inv_tol = 1.0 / tolerance[f]
            worst = 0.0
            for k in range(T):
                over = _over(r_up[p, f, k], r_lo[p, f, k], lo[p, f, k], hi[p, f, k]) * inv_tol
                worst = max(worst, over)
            excess[p, f] = worst
