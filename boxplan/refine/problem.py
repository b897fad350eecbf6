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
bound passes strict comparisons after rounding. On speed and longitudinal acceleration, which the
initial state fixes, the margin grows in as (t / margin_ramp)^2 from t0: a car at exactly the speed
limit (or braking at exactly the limit) can reach the inner bound with a small jerk, where a margin
from the first knot on asked for more jerk than the limit allows. The other families (jerk, lateral)
have it in full from knot 1.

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

from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.refine import interior
from boxplan.refine.cost import CostNumbers, RefineWeights, TrackingArrays, _cost
from boxplan.refine.limits import (  # noqa: F401  (SECANT_MIN, LATERAL, LimitNumbers: part of the problem's names)
    COUPLING_ROWS,
    FAMILIES,
    JERK_SPEED_FLOOR,
    LATERAL,
    SECANT_MIN,
    Bounds,
    LimitNumbers,
    LimitValues,
    Linearisation,
    RowSettings,
    _coupling,
    _excess_rows,
    _forms,
    _jerk_terms,
    _limit_rows,
    _one_sided_rows,
    _relinearise,
    _worst_excess,
    no_coupling,
)
from boxplan.refine.path import Tracking
from boxplan.refine.spline import SparseRows, Stencils, _base_points, initial_points, knot_matrix  # noqa: F401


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
        self._limit_numbers = self.limits.numbers()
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
        self._G_all = SparseRows.of(np.concatenate((self.G_pos, self.G_vel, self.G_acc, self.G_jerk)))  # [4T, T+3]

    def cost(self, points: np.ndarray, tracking: Tracking) -> tuple[np.ndarray, np.ndarray]:
        """Per plan: the cost's Hessian band [B, 2T, KD+1] and its gradient at the warm-start points
        [B, T+3, 2] (delta = 0) [B, 2T], unscaled, for the tracking targets and frames."""
        B = points.shape[0]
        band, q = np.empty((B, self.n_x, interior.KD + 1)), np.empty((B, self.n_x))
        w = self.weights
        arrays = TrackingArrays(*(np.ascontiguousarray(a, dtype=np.float64) for a in (tracking.target, tracking.heading, tracking.speed, tracking.lead)))
        numbers = CostNumbers(self.w_pos, w.progress, w.along, w.along_huber, w.accel, w.jerk, w.heading, self.dt)
        _cost(np.ascontiguousarray(points, dtype=np.float64), arrays, numbers, self.common_band, band, q)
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
        several times longer in small broadcasts.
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
        out = Linearisation(new_theta, new_vref, coupling, excess)
        rows = RowSettings(self._limit_numbers, self.inside, JERK_SPEED_FLOOR, self.wheelbase, self.dt)
        _relinearise(
            np.ascontiguousarray(velocity, dtype=np.float64), np.ascontiguousarray(accel, dtype=np.float64),
            np.ascontiguousarray(x0, dtype=np.float64), np.ascontiguousarray(theta, dtype=np.float64),
            np.ascontiguousarray(vref, dtype=np.float64), ok, moving_speed, np.asarray(tolerance, dtype=np.float64),
            rows, out,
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
