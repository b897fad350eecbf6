"""The refiner's limit families: their bounds at a reference speed, their linearised rows over the
control points, the rows' values and excess at a solution, and the re-linearisation around one.
The QP they make is described in `problem.py`'s docstring; the measured (not linearised) limits of a
plan are `violations.py`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from boxplan.kinematics.limits import limit_bounds
from boxplan.kinematics.params import Limits, VehicleParams

FAMILIES: tuple[str, ...] = ("speed", "accel_lon", "jerk_lon", "accel_lat", "curvature", "jerk_lat")
"""Limit families, in the order of their rows and slacks."""

MEASURED: dict[str, str] = dict(zip(FAMILIES, ("speed", "accel_lon", "jerk_lon", "accel_lat", "curvature", "steering_rate")))
"""The measured limit family (`boxplan.kinematics.limits`) each QP family's rows hold; the accel_lat rows
also carry the yaw-rate line (yaw_rate_max v), so they hold the measured yaw_rate family too."""

RAMPED = (0, 1)
"""Families whose margin grows in from t0 (`LimitValues.inside`): speed and longitudinal acceleration,
which the initial state fixes."""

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


MEASURED_MARGIN: dict[str, float] = {"jerk_lon": 0.05, "jerk_lat": 0.10}
"""Extra fraction pulled inside the limits measured through more finite differences than the QP's
rows see: the metrics read a plan's jerk from its poses by three differences and its steering rate by
four (yaw, yaw rate, curvature, steering), which the rows linearised at a reference motion match to a
few percent (on plans re-refined from closed-loop states, a tenth of the relaxed-free plans broke the
measured steering rate by 0.003-0.04 rad/s with the common margin alone)."""

LATE_ACCEL_MARGIN = 0.08
"""Extra fraction pulled inside the longitudinal-acceleration limits, growing linearly from 0 at t0 to
this at the horizon's end: a raw plan that speeds up hard late in its horizon has the refined one ride
the limit there, where its heading has drifted furthest from the one its rows were linearised at, and
the measured acceleration came out up to 0.2 m/s^2 over (nuScenes logs). Near t0, which the car drives,
the limit stays whole."""

SECANT_MIN = 0.3
"""m/s. Below speed_floor the curvature and lateral-jerk bounds are secants of kappa v^2 through
standstill and max(vref, SECANT_MIN): exact at the reference speed, and never below zero."""

JERK_SPEED_FLOOR = 2.0
"""m/s. The lateral-jerk row's braking term divides by at least this speed: below it 3 a / v grows
without bound, and the row's coefficients with it."""


class LimitNumbers(NamedTuple):
    """The limits as the compiled kernels take them (`LimitValues.numbers`): m/s, m/s^2, m/s^3, 1/m,
    rad/s, 1/(m s); speed_floor and v_cross in m/s (`LimitValues`)."""

    v_max: float
    a_min: float
    a_max: float
    j_lon: float
    a_lat: float
    kappa_max: float
    yaw_rate_max: float
    kappa_rate_max: float
    speed_floor: float
    v_cross: float


class RowSettings(NamedTuple):
    """What the compiled re-linearisation needs beyond the solution: the limits (`LimitNumbers`), the
    margin factors inside [F, T] (`LimitValues.inside`), the lateral-jerk row's speed floor (m/s), the
    wheelbase (m) and dt (s)."""

    limits: LimitNumbers
    inside: np.ndarray
    jerk_floor: float
    wheelbase: float
    dt: float


class Linearisation(NamedTuple):
    """Where the limits are linearised: headings theta [B, T+1] (knot 0 first), speeds vref [B, T] and
    the coupling [B, COUPLING_ROWS, T+1]; and excess [B, F], how far a solution breaks them there."""

    theta: np.ndarray
    vref: np.ndarray
    coupling: np.ndarray
    excess: np.ndarray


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
        """The QP's limits, read from the one declaration of the measured ones (`boxplan.kinematics.limits`):
        each QP family bounds the measured family `MEASURED[family]` (the lateral-jerk row stands for
        the steering rate: kappa_rate_max = steering-rate limit / wheelbase)."""
        bounds = limit_bounds(params, limits)
        return cls(
            margin=margin,
            v_max=bounds["speed"][1],
            a_min=bounds["accel_lon"][0],
            a_max=bounds["accel_lon"][1],
            j_lon=bounds["jerk_lon"][1],
            a_lat=bounds["accel_lat"][1],
            kappa_max=bounds["curvature"][1],
            yaw_rate_max=bounds["yaw_rate"][1],
            kappa_rate_max=bounds["steering_rate"][1] / params.wheelbase,
        )

    def numbers(self) -> LimitNumbers:
        """The limits as the compiled kernels take them."""
        return LimitNumbers(
            self.v_max, self.a_min, self.a_max, self.j_lon, self.a_lat, self.kappa_max, self.yaw_rate_max,
            self.kappa_rate_max, self.speed_floor, self.v_cross,
        )

    @property
    def v_cross(self) -> float:
        """Speed below which the curvature bound kappa_max v^2 is tighter than the yaw-rate bound."""
        return self.yaw_rate_max / self.kappa_max

    def inside(self, horizon: int, dt: float) -> np.ndarray:
        """[F, T] the factor each family's bounds at each knot are multiplied by: 1 - margin, grown in as
        min(1, (k dt / margin_ramp)^2) for the families the initial state fixes (`RAMPED`: a car on
        its speed or acceleration limit must be able to stay there), in full from knot 1 for the others
        (nothing at t0 fixes a jerk or a lateral signal, and a jerk riding its limit in the first
        knots came out of the measurement's finite differences a few thousandths over it). With a
        margin, the jerks lose MEASURED_MARGIN more and the longitudinal acceleration LATE_ACCEL_MARGIN
        by the horizon's end."""
        t = np.arange(1, horizon + 1) * dt
        out = np.full((len(FAMILIES), horizon), 1.0 - self.margin)
        out[list(RAMPED)] = 1.0 - self.margin * np.minimum(1.0, (t / self.margin_ramp) ** 2)
        if self.margin > 0.0:  # margin 0: the bare limits, nothing pulled in
            for name, extra in MEASURED_MARGIN.items():  # neither is fixed by the initial state
                out[FAMILIES.index(name)] -= extra
            out[FAMILIES.index("accel_lon")] -= LATE_ACCEL_MARGIN * t / t[-1]
        return out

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
        of family f at knot k is then multiplied by inside [F, T] (the margin; default: `inside(T, 0.1)`).
        Compiled (`_bounds`).
        """
        B, T = vref.shape
        if inside is None:
            inside = self.inside(T, 0.1)
        lo, hi, beta = (np.zeros((B, len(FAMILIES), T)) for _ in range(3))
        _bounds(np.ascontiguousarray(vref, dtype=np.float64), self.numbers(), np.ascontiguousarray(inside, dtype=np.float64), lo, hi, beta)
        return Bounds(lo=lo, hi=hi, beta=beta)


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
def _bounds(vref, lim, inside, lo, hi, beta) -> None:  # noqa: ANN001
    """lo, hi, beta [B, F, T] <- `LimitValues.bounds` at reference speeds vref [B, T] (zeros in) for
    the limits lim (`LimitNumbers`), family j's at knot k scaled by inside[j, k]."""
    v_max, a_min, a_max, j_lon, a_lat = lim.v_max, lim.a_min, lim.a_max, lim.j_lon, lim.a_lat
    kappa_max, yaw_rate_max, kappa_rate_max = lim.kappa_max, lim.yaw_rate_max, lim.kappa_rate_max
    floor, v_cross = lim.speed_floor, lim.v_cross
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
            for j in range(lo.shape[1]):
                f = inside[j, k]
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
def _relinearise(velocity, accel, x0, theta, vref, ok, moving_speed, tolerance, rows, out) -> None:  # noqa: ANN001
    """`RefineProblem.relinearise`: out (`Linearisation`) <- the new linearisation of the solution
    (velocity, accel [B, T, 2], x0 [B, 6]) around the previous one (theta, vref), then the rows of
    `_limit_rows` at it against the bounds of `_bounds` at its speeds (`RowSettings` rows)."""
    lim, inside, jerk_floor, wheelbase, dt = rows
    new_theta, new_vref, coupling, excess = out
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
    _jerk_terms(a_lon, a_lat_, new_vref, jerk_floor, wheelbase, lim.kappa_max, coupling)
    lo, hi, beta = np.zeros((B, F, T)), np.zeros((B, F, T)), np.zeros((B, F, T))
    _bounds(new_vref, lim, inside, lo, hi, beta)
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
