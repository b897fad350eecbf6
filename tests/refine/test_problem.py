"""The QP's formulation: control points are the exact constant-jerk integration, P is fixed, rows scale."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.kinematics import Limits, VehicleParams
from boxplan.refine.path import Tracking
from boxplan.refine.problem import FAMILIES, SECANT_MIN, LimitValues, RefineProblem, initial_points

from .conftest import DT

PB = RefineProblem(20, DT)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_control_points_satisfy_the_exact_constant_jerk_integration(seed: int) -> None:
    """Any control points give knot (p, v, a) that obey the issue's integration rows exactly."""
    rng = np.random.default_rng(seed)
    x0 = rng.normal(size=(1, 6)) * [5, 5, 10, 10, 3, 3]
    points = np.concatenate((initial_points(x0, DT), rng.normal(size=(1, PB.horizon, 2)) * 3.0), axis=1)
    sig = PB.knot_signals(points)
    p = np.concatenate((x0[:, None, 0:2], sig["positions"]), axis=1)
    v = np.concatenate((x0[:, None, 2:4], sig["velocity"]), axis=1)
    a = np.concatenate((x0[:, None, 4:6], sig["accel"]), axis=1)
    np.testing.assert_allclose(v[:, 1:], v[:, :-1] + DT / 2 * (a[:, :-1] + a[:, 1:]), atol=1e-9)
    np.testing.assert_allclose(p[:, 1:], p[:, :-1] + DT * v[:, :-1] + DT**2 / 3 * a[:, :-1] + DT**2 / 6 * a[:, 1:], atol=1e-9)
    np.testing.assert_allclose(sig["jerk"], np.diff(a, axis=1) / DT, atol=1e-6)


def test_initial_points_reproduce_the_initial_state() -> None:
    x0 = np.array([[1.0, -2.0, 3.0, 0.5, -1.0, 0.25]])
    c = initial_points(x0, DT)[0]  # c_-1, c_0, c_1
    np.testing.assert_allclose((c[0] + 4 * c[1] + c[2]) / 6, x0[0, 0:2], atol=1e-12)
    np.testing.assert_allclose((c[2] - c[0]) / (2 * DT), x0[0, 2:4], atol=1e-12)
    np.testing.assert_allclose((c[2] - 2 * c[1] + c[0]) / DT**2, x0[0, 4:6], atol=1e-9)


def test_cost_at_zero_offset_is_the_gradient_of_the_path_frame_cost() -> None:
    """q is the gradient at x = 0 and P the Hessian of the cost written out by hand: errors along and
    across each knot's frame (finite differences); the band, the sparse P and q agree."""
    rng = np.random.default_rng(3)
    T = PB.horizon
    raw = np.cumsum(rng.normal(1.0, 0.1, size=(1, T, 2)), axis=1)
    x0 = np.array([[0.0, 0.0, 8.0, 1.0, 0.5, 0.0]])
    theta = rng.normal(0, 0.2, size=(1, T + 1))
    vref = rng.uniform(2, 10, size=(1, T))
    frame = rng.normal(0.5, 0.6, size=(1, T))  # any frames: the cost must be the same function of them
    lead = rng.normal(0, 4.0, size=(1, T))  # inside and beyond the Huber width
    tracking = Tracking(raw + rng.normal(0, 0.5, raw.shape), frame, rng.uniform(0, 12, size=(1, T)), lead)
    vals = PB.values(raw, x0, tracking, theta, vref)
    w = PB.weights
    t = np.stack((np.cos(frame[0]), np.sin(frame[0])), -1)
    n = np.stack((-t[:, 1], t[:, 0]), -1)

    def cost(delta: np.ndarray) -> float:
        x = np.concatenate((delta, np.zeros(PB.n_slack)))[None]
        sig = PB.knot_signals(PB.control_points(x, vals.points))
        ramp = 1.0 + (w.position_end - 1.0) * np.arange(T) / (T - 1)
        e = sig["positions"][0] - tracking.target[0]
        v = sig["velocity"][0]
        along = w.progress * np.minimum(1.0, w.along_huber / np.abs(lead[0]))
        return float(
            w.position * (ramp * (along * (e * t).sum(-1) ** 2 + (e * n).sum(-1) ** 2)).sum()
            + w.heading * (w.along * ((v * t).sum(-1) - tracking.speed[0]) ** 2 + (v * n).sum(-1) ** 2).sum()
            + w.accel * (sig["accel"][0] ** 2).sum()
            + w.jerk * (sig["jerk"][0] ** 2).sum()
        )

    grad = np.array([(cost(h * e) - cost(-h * e)) / (2 * h) for h in [1e-5] for e in np.eye(PB.n_x)])
    np.testing.assert_allclose(vals.q[0, : PB.n_x] / PB.cost_scale, grad, rtol=1e-5, atol=1e-4)
    d = rng.normal(size=PB.n_x) * 0.01
    quad = cost(d) - cost(np.zeros(PB.n_x))
    upper = PB.P_csc(vals.Px[0]).toarray()[: PB.n_x, : PB.n_x] / PB.cost_scale
    P = upper + np.triu(upper, 1).T
    np.testing.assert_allclose(quad, 0.5 * d @ P @ d + grad @ d, rtol=1e-6)
    np.testing.assert_allclose(PB.dense_p(vals.band[0]), P, rtol=1e-12, atol=1e-9)
    # the unconstrained minimiser solves P x = -q
    x = PB.unconstrained(vals.q, vals.band)[0]
    np.testing.assert_allclose(P @ x, -vals.q[0, : PB.n_x] / PB.cost_scale, atol=1e-6)


def test_rows_have_unit_compliance_on_straight_headings() -> None:
    """Each scaled limit row g has g' P^-1 g = 1 (what makes one slack weight and one rho fit all)."""
    T = PB.horizon
    # 10 m/s: accel_lat is the constant a_lat_max (beta = 0); the curvature line keeps its speed term.
    vals = PB.values(np.zeros((1, T, 2)), np.zeros((1, 6)), PB.straight_tracking(), np.zeros((1, T + 1)), np.full((1, T), 10.0))
    A = PB.A_csc(vals.Ax[0]).toarray()[PB.upper_rows, : PB.n_x]  # compliance under the unscaled cost
    compliance = np.einsum("ij,jk,ik->i", A, np.linalg.inv(PB.dense_p(vals.band[0])), A).reshape(len(FAMILIES), T)
    curvature = FAMILIES.index("curvature")
    others = [f for f in range(len(FAMILIES)) if f != curvature]
    np.testing.assert_allclose(compliance[others], 1.0, rtol=1e-6)
    # + beta t.v, a term along the path, where the cost is soft (RefineWeights.along): more compliant
    assert np.all((compliance[curvature] >= 1.0) & (compliance[curvature] < 6.0))


def test_curvature_row_is_the_tangent_of_kappa_v_squared() -> None:
    """|a_lat| <= alpha + beta v implies a_lat <= kappa_max v^2 at every speed (tangent below the parabola)."""
    lim = LimitValues.from_params(VehicleParams(), Limits())
    vref = np.array([[0.8, 1.2, 3.0, 15.0]])
    bnd = lim.bounds(vref)
    f = FAMILIES.index("curvature")
    v = np.linspace(0.0, 40.0, 401)[:, None]
    line = bnd.hi[0, f][None] + bnd.beta[0, f][None] * v
    assert np.all(line <= lim.kappa_max * v**2 + 1e-12)
    vh = np.minimum(vref[0], lim.v_cross)
    np.testing.assert_allclose(bnd.hi[0, f] + bnd.beta[0, f] * vh, lim.kappa_max * vh**2)  # touches at vh
    # Below the floor: the secant through standstill and the reference speed (at least SECANT_MIN), a
    # line through v = 0 that meets the parabola there (a car at rest cannot turn); likewise lateral jerk.
    jerk = FAMILIES.index("jerk_lat")
    for v_slow in (0.8 * lim.speed_floor, 0.01):
        vs = max(v_slow, SECANT_MIN)
        slow = lim.bounds(np.array([[v_slow]]))
        assert slow.hi[0, f, 0] == 0.0 and slow.beta[0, f, 0] == pytest.approx(lim.kappa_max * vs)
        assert slow.hi[0, jerk, 0] == 0.0 and slow.beta[0, jerk, 0] == pytest.approx(lim.kappa_rate_max * vs)


def test_yaw_rate_line_goes_through_standstill() -> None:
    """accel_lat is the tighter of a_lat_max and yaw_rate_max * v, exact at every speed, rest included."""
    lim = LimitValues.from_params(VehicleParams(), Limits())
    vref = np.array([[0.0, 0.1, 2.0, 5.0, 6.0, 20.0]])
    bnd = lim.bounds(vref)
    f = FAMILIES.index("accel_lat")
    bound_at_vref = bnd.hi[0, f] + bnd.beta[0, f] * vref[0]
    np.testing.assert_allclose(bound_at_vref, np.minimum(lim.a_lat, lim.yaw_rate_max * vref[0]))
    assert bnd.hi[0, f, 0] == 0.0 and bnd.beta[0, f, 0] == lim.yaw_rate_max


def test_coupled_rows_are_the_first_order_expansion_of_the_true_accelerations() -> None:
    """With `coupling`, the accel_lon / accel_lat rows follow a . v/|v| and a . n(v) to second order in a
    step away from the linearisation point; the rows of a fixed heading only to first order."""
    rng = np.random.default_rng(4)
    T = PB.horizon
    x0 = np.array([[0.0, 0.0, 8.0, 0.0, 0.0, 0.0]])
    base = np.concatenate((initial_points(x0, DT), np.cumsum(np.full((1, T, 2), (0.8, 0.0)) + rng.normal(0, 0.05, (1, T, 2)), axis=1)), axis=1)
    sig = PB.knot_signals(base)
    theta = np.concatenate(([[0.0]], np.arctan2(sig["velocity"][..., 1], sig["velocity"][..., 0])), axis=1)
    coupling = PB.coupling(sig["velocity"], sig["accel"], np.ones((1, T), dtype=bool))
    step = np.concatenate((np.zeros((1, 3, 2)), rng.normal(0, 1.0, (1, T, 2))), axis=1)

    def errors(h: float, with_coupling: bool) -> float:
        pts = base + h * step
        s = PB.knot_signals(pts)
        u = s["velocity"] / np.linalg.norm(s["velocity"], axis=-1, keepdims=True)
        n = np.stack((-u[..., 1], u[..., 0]), axis=-1)
        exact = np.stack(((s["accel"] * u).sum(-1), (s["accel"] * n).sum(-1)), axis=1)  # [1, 2, T]
        W = PB.forms(theta, np.zeros((1, len(FAMILIES), T)), coupling if with_coupling else None)
        rows = np.einsum("bsftjd,btjd->bsft", W, pts[:, PB.point_index])[:, 0, [1, 3]]
        return float(np.abs(rows - exact).max())

    h = 1e-3
    assert errors(h, True) < 0.05 * errors(h, False)  # second order against first order
    assert errors(h / 10, True) < errors(h, True) / 30  # quadratic in the step
