"""The refiner's QP written plainly in cvxpy: the readable specification of `problem.RefineProblem`.

Position, velocity and acceleration per step as variables, jerk the input, exact constant-jerk
integration as equality rows, the initial state pinned to the measured ego state; the tracking cost
as the errors along and across each knot's path frame, written out from those variables. The fast
path solves the same QP over B-spline control points with a per-plan banded Hessian (problem.py
explains why the two are the same problem); here nothing is eliminated, so the two paths check each
other. Same limits (rows scaled by the same compliance factors, so that the slacks and their weights
mean the same), same cost up to constant terms and the solver-side `cost_scale`.

Two ways to use it:
    CvxpyRefineQP(problem).solve(...)   Parameters (DPP): compiled once, re-solved with new values
    solve_rebuilt(problem, ...)         a fresh Problem from constants on every call
Both return positions, velocities, accelerations and slacks, which the tests compare with the fast path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from boxplan.extras import require
from boxplan.refine.path import Tracking
from boxplan.refine.problem import FAMILIES, LATERAL, RefineProblem, no_coupling

require("reference", "cvxpy")  # the reference formulation serves checks and benchmarks, not the control path
import cvxpy as cp  # noqa: E402


@dataclass
class ReferenceSolution:
    """A cvxpy solve: positions, velocity, accel [T, 2] and slack [F, T] (None if it failed)."""

    positions: np.ndarray | None
    velocity: np.ndarray | None
    accel: np.ndarray | None
    slack: np.ndarray | None
    status: str
    objective: float


class _Model:
    """The QP's expressions over cvxpy variables; `data` holds Parameters or constants."""

    def __init__(self, problem: RefineProblem, data: dict[str, Any], hard: bool = False) -> None:
        T, dt, w = problem.horizon, problem.dt, problem.weights
        self.p = cp.Variable((T, 2))
        self.v = cp.Variable((T, 2))
        self.a = cp.Variable((T, 2))
        self.s = cp.Variable((len(FAMILIES), T), nonneg=True)
        x0 = data["x0"]
        p_prev = cp.vstack([cp.reshape(x0[0:2], (1, 2), order="C"), self.p[:-1]])
        v_prev = cp.vstack([cp.reshape(x0[2:4], (1, 2), order="C"), self.v[:-1]])
        # The initial acceleration as a variable pinned to x0, so that the heading Parameters only ever
        # multiply variables (products of two Parameters are not DPP).
        self.a0 = cp.Variable((1, 2))
        a_prev = cp.vstack([self.a0, self.a[:-1]])
        jerk = (self.a - a_prev) / dt
        cos, sin = data["cos"], data["sin"]  # knots 0..T

        def along(u: cp.Expression, c: Any = cos, s: Any = sin, knots: slice = slice(1, None)) -> cp.Expression:
            return cp.multiply(c[knots], u[:, 0]) + cp.multiply(s[knots], u[:, 1])

        def across(u: cp.Expression, c: Any = cos, s: Any = sin, knots: slice = slice(1, None)) -> cp.Expression:
            return -cp.multiply(s[knots], u[:, 0]) + cp.multiply(c[knots], u[:, 1])

        everything = slice(None)
        v_lon = along(self.v)
        # beta * (t . v) with beta * cos and beta * sin given as Parameters (DPP).
        beta_v = {f: cp.multiply(data["beta_cos"][f], self.v[:, 0]) + cp.multiply(data["beta_sin"][f], self.v[:, 1]) for f in LATERAL}
        # How the heading turns with the velocity (coupling w n . v), with w cos and w sin as Parameters.
        a_lon = along(self.a) + across(self.v, data["lon_cos"], data["lon_sin"], everything)
        a_lat = across(self.a) + across(self.v, data["lat_cos"], data["lat_sin"], everything)
        a_lon_prev = cp.hstack([cp.reshape(along(a_prev[:1], knots=slice(0, 1)), (1,), order="C"), a_lon[:-1]])
        rows = [
            v_lon,  # speed
            a_lon,  # accel_lon
            (a_lon - a_lon_prev) / dt,  # jerk_lon: derivative of the projected signal
            a_lat,  # accel_lat:  |n.a| <= alpha + beta t.v
            a_lat,  # curvature: the same form, the tangent line's alpha and beta
            # jerk_lat: the jerk vector's normal component and the linearised braking term of the curvature's rate
            # (times its gain g: jg, and g folded into the other Parameters)
            across(jerk, data["jg_cos"], data["jg_sin"], everything) + across(self.a, data["jn_cos"], data["jn_sin"], everything)
            + along(self.a, data["jt_cos"], data["jt_sin"], everything) + data["j0"],
        ]
        lo, hi, scale = data["lo"], data["hi"], problem.scale
        constraints = [
            self.a0 == cp.reshape(x0[4:6], (1, 2), order="C"),
            # exact constant-jerk integration
            self.v == v_prev + dt / 2 * (a_prev + self.a),
            self.p == p_prev + dt * v_prev + dt**2 / 3 * a_prev + dt**2 / 6 * self.a,
        ]
        for f, r in enumerate(rows):
            r_up = r - beta_v[f] if f in LATERAL else r
            r_lo = r + beta_v[f] if f in LATERAL else r
            # rows scaled like the fast path's, so a slack is in the same (compliance) units
            constraints += [cp.multiply(scale[f], r_up - hi[f]) <= self.s[f], cp.multiply(scale[f], lo[f] - r_lo) <= self.s[f]]
        if hard:  # every limit hard: can be infeasible (used to ask whether the hard problem is)
            constraints.append(self.s == 0)
        ramp = 1.0 + (w.position_end - 1.0) * np.arange(T) / (T - 1)
        # The tracking errors in each knot's path frame (t, n): along and across, of position and velocity.
        fc, fs, every = data["frame_cos"], data["frame_sin"], slice(None)
        # the progress error times the square root of its weight (the weight folded into the Parameters: DPP)
        p_along = along(self.p, data["along_cos"], data["along_sin"], every) - data["target_along"]
        p_across = across(self.p, fc, fs, every) - data["target_across"]
        v_along = along(self.v, fc, fs, every) - data["speed"]
        v_across = across(self.v, fc, fs, every)
        cost = (
            w.position * (cp.sum_squares(p_along) + ramp @ cp.square(p_across))
            + w.heading * (w.along * cp.sum_squares(v_along) + cp.sum_squares(v_across))
            + w.accel * cp.sum_squares(self.a)
            + w.jerk * cp.sum_squares(jerk)
            + w.slack * cp.sum(self.s)
            + 0.5 * w.slack_quadratic * cp.sum_squares(self.s)
        )
        self.problem = cp.Problem(cp.Minimize(cost), constraints)

    def solution(self) -> tuple[np.ndarray | None, ...]:
        if self.p.value is None:
            return None, None, None, None
        return self.p.value.copy(), self.v.value.copy(), self.a.value.copy(), self.s.value.copy()


def _inputs(
    problem: RefineProblem, x0: np.ndarray, tracking: Tracking, theta: np.ndarray, vref: np.ndarray, coupling: np.ndarray | None
) -> dict:
    """One plan's Parameter values: tracking with [T] fields, theta [T+1], vref [T], coupling
    [COUPLING_ROWS, T+1]."""
    bnd = problem.limits.bounds(np.asarray(vref, float)[None], problem.inside)
    c, s = np.cos(theta), np.sin(theta)
    fc, fs = np.cos(tracking.heading), np.sin(tracking.heading)
    g = np.asarray(tracking.target, float)
    w = no_coupling(1, len(theta) - 1)[0] if coupling is None else np.asarray(coupling, float)
    weights, T = problem.weights, len(vref)
    ramp = 1.0 + (weights.position_end - 1.0) * np.arange(T) / (T - 1)
    # Huber on the progress error: its square, weighted down by huber / |lead| past the Huber width
    huber = np.minimum(1.0, weights.along_huber / np.maximum(np.abs(np.asarray(tracking.lead, float)), 1e-12))
    root = np.sqrt(ramp * weights.progress * huber)
    return {
        "along_cos": root * fc,
        "along_sin": root * fs,
        "x0": np.asarray(x0, float),
        "cos": c,
        "sin": s,
        "lo": bnd.lo[0],
        "hi": bnd.hi[0],
        "beta_cos": {f: bnd.beta[0, f] * c[1:] for f in LATERAL},
        "beta_sin": {f: bnd.beta[0, f] * s[1:] for f in LATERAL},
        "lon_cos": w[0, 1:] * c[1:],
        "lon_sin": w[0, 1:] * s[1:],
        "lat_cos": w[1, 1:] * c[1:],
        "lat_sin": w[1, 1:] * s[1:],
        "jg_cos": w[5, 1:] * c[1:],
        "jg_sin": w[5, 1:] * s[1:],
        "jn_cos": w[5, 1:] * w[2, 1:] * c[1:],
        "jn_sin": w[5, 1:] * w[2, 1:] * s[1:],
        "jt_cos": w[5, 1:] * w[3, 1:] * c[1:],
        "jt_sin": w[5, 1:] * w[3, 1:] * s[1:],
        "j0": w[5, 1:] * w[4, 1:],
        "frame_cos": fc,
        "frame_sin": fs,
        "target_along": root * (fc * g[:, 0] + fs * g[:, 1]),
        "target_across": -fs * g[:, 0] + fc * g[:, 1],
        "speed": np.asarray(tracking.speed, float),
    }


def one_plan(tracking: Tracking, b: int) -> Tracking:
    """Plan b of a batched Tracking, as [T] fields."""
    return Tracking(tracking.target[b], tracking.heading[b], tracking.speed[b], tracking.lead[b])


class CvxpyRefineQP:
    """The QP with cvxpy Parameters (DPP): compiled once, each solve only changes parameter values.

    hard=True pins every slack at 0 (the hard-limit problem, which may be infeasible).
    """

    def __init__(self, problem: RefineProblem, hard: bool = False) -> None:
        T, F = problem.horizon, len(FAMILIES)
        self.problem = problem
        self.params: dict[str, Any] = {
            "x0": cp.Parameter(6),
            "cos": cp.Parameter(T + 1),
            "sin": cp.Parameter(T + 1),
            "lo": cp.Parameter((F, T)),
            "hi": cp.Parameter((F, T)),
            "beta_cos": {f: cp.Parameter(T) for f in LATERAL},
            "beta_sin": {f: cp.Parameter(T) for f in LATERAL},
            **{name: cp.Parameter(T) for name in ("lon_cos", "lon_sin", "lat_cos", "lat_sin", "frame_cos", "frame_sin")},
            **{name: cp.Parameter(T) for name in ("jg_cos", "jg_sin", "jn_cos", "jn_sin", "jt_cos", "jt_sin", "j0")},
            **{name: cp.Parameter(T) for name in ("target_along", "target_across", "speed")},
            "along_cos": cp.Parameter(T),
            "along_sin": cp.Parameter(T),
        }
        self.model = _Model(problem, self.params, hard)
        if not self.model.problem.is_dpp():
            raise AssertionError("the reference QP must be DPP so that re-solves skip recompilation")

    def solve(
        self,
        x0: np.ndarray,
        tracking: Tracking,
        theta: np.ndarray,
        vref: np.ndarray,
        coupling: np.ndarray | None = None,
        solver: str = "CLARABEL",
        **options: Any,
    ) -> ReferenceSolution:
        """One plan: x0 [6] (p0, v0, a0), tracking (`one_plan`: [T] fields), theta [T+1] (knot 0
        first), vref [T], coupling [COUPLING_ROWS, T+1] or None."""
        for key, value in _inputs(self.problem, x0, tracking, theta, vref, coupling).items():
            if isinstance(value, dict):
                for f, v in value.items():
                    self.params[key][f].value = v
            else:
                self.params[key].value = value
        return _solve(self.model, solver, options)


def solve_rebuilt(
    problem: RefineProblem,
    x0: np.ndarray,
    tracking: Tracking,
    theta: np.ndarray,
    vref: np.ndarray,
    coupling: np.ndarray | None = None,
    solver: str = "CLARABEL",
    **options: Any,
) -> ReferenceSolution:
    """The same QP built from constants for this one plan (what a naive caller does on every call)."""
    data = _inputs(problem, x0, tracking, theta, vref, coupling)
    return _solve(_Model(problem, data), solver, options)


def _solve(model: _Model, solver: str, options: dict[str, Any]) -> ReferenceSolution:
    try:
        model.problem.solve(solver=solver, **options)
    except cp.error.SolverError as err:
        return ReferenceSolution(None, None, None, None, f"solver_error: {err}", float("nan"))
    value = model.problem.value
    return ReferenceSolution(*model.solution(), str(model.problem.status), float(value) if value is not None else float("nan"))
