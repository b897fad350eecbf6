"""The banded interior-point solver: its linear algebra against dense numpy, known answers, and the
optimality conditions of its solutions checked independently of it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.refine import interior
from boxplan.refine.path import Tracking
from boxplan.refine.problem import FAMILIES, RefineProblem
from boxplan.refine.qp import QPRefiner, initial_state
from boxplan.refine.samples import random_plans

from .conftest import DT

TOL = dict(tol_p=1e-9, tol_d=1e-8, tol_gap=1e-8)
"""Tighter than the refiner's (INTERIOR_TOLERANCES); the dual residual cannot go much below 1e-8 |q| in
double precision (P reaches 4e5)."""


def curved_cost_band(pb: RefineProblem, rng: np.random.Generator) -> np.ndarray:
    """One plan's cost band [2T, KD+1] with frames turning along the path (x-y terms non-zero)."""
    T = pb.horizon
    tracking = Tracking(np.zeros((1, T, 2)), np.cumsum(rng.normal(0.0, 0.3, (1, T)), axis=1), np.zeros((1, T)), np.zeros((1, T)))
    return pb.cost(np.zeros((1, pb.n_points, 2)), tracking)[0][0]


def dense(band: np.ndarray) -> np.ndarray:
    """Lower band [n, kd+1] -> the symmetric dense matrix."""
    n, kd1 = band.shape
    out = np.zeros((n, n))
    for d in range(kd1):
        idx = np.arange(d, n)
        out[idx, idx - d] = band[d:, d]
        out[idx - d, idx] = band[d:, d]
    return out


def random_band(rng: np.random.Generator, n: int, kd: int = interior.KD) -> np.ndarray:
    """A random SPD matrix of half-bandwidth kd (diagonally dominant), as its lower band."""
    A = np.tril(rng.normal(size=(n, n)), -1)
    A = np.triu(A, -kd)
    S = A + A.T
    S += np.diag(np.abs(S).sum(axis=1) + rng.uniform(0.1, 2.0, size=n))
    return interior.band_of(S)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40))
def test_banded_cholesky_solves_like_dense_numpy(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    band = random_band(rng, n)
    M = dense(band)
    L, inv_diag = band.copy(), np.empty(n)
    assert interior._cholesky(L, inv_diag)
    r = rng.normal(size=n)
    x = r.copy()
    interior._cho_solve(L, inv_diag, x)
    np.testing.assert_allclose(M @ x, r, atol=1e-9 * max(1.0, np.abs(r).max()) * n)
    out = np.empty(n)
    interior._band_matvec(band, r, out)
    np.testing.assert_allclose(out, M @ r, atol=1e-12 * np.abs(M).max() * n)


def test_cholesky_reports_an_indefinite_matrix() -> None:
    band = interior.band_of(np.diag([1.0, -1.0, 2.0]))
    assert not interior._cholesky(band, np.empty(3))


def test_band_of_refuses_a_wider_matrix() -> None:
    with pytest.raises(ValueError, match="half-bandwidth 9"):
        interior.band_of(np.eye(12) + np.eye(12, k=9) + np.eye(12, k=-9))


def test_newton_matrix_is_the_dense_elimination_of_rows_and_slacks() -> None:
    """M = P + G' diag(d) G - sum_j u_j u_j' / D_j, D_j = c_j + d1 + d2, u_j = d1 g1 + d2 g2."""
    rng = np.random.default_rng(0)
    pb = RefineProblem(12, DT)
    T, F, n = pb.horizon, len(FAMILIES), pb.n_x
    band = curved_cost_band(pb, rng)
    cols = np.ascontiguousarray(pb.form_cols[:T], dtype=np.int64)
    free = pb._form_free[:, None, :]  # [T, 1, 8]: fixed points carry no weight
    H = rng.normal(size=(T, 2 * F, 8)) * free
    H[:, F + 1] = -H[:, 1]  # a paired family: lower row = upper row negated (the rank-1 branch)
    d = rng.uniform(0.1, 5.0, size=(T, 2 * F))
    c = rng.uniform(0.1, 5.0, size=(T, F))
    inv_D = 1.0 / (c + d[:, :F] + d[:, F:])
    M = np.empty_like(band)
    interior._newton_matrix(band, H, cols, interior._kinds(H), d, c, inv_D, M)
    G = np.zeros((T, 2 * F, n))
    for k in range(T):
        np.add.at(G[k], (slice(None), cols[k]), H[k])
    expected = dense(band)
    assert np.abs(expected[0::2, 1::2]).max() > 1e-3  # the x-y terms of turning frames are exercised
    for k in range(T):
        for f in range(F):
            g1, g2 = G[k, f], G[k, f + F]
            d1, d2 = d[k, f], d[k, f + F]
            u = d1 * g1 + d2 * g2
            expected += d1 * np.outer(g1, g1) + d2 * np.outer(g2, g2) - np.outer(u, u) * inv_D[k, f]
    np.testing.assert_allclose(dense(M), expected, atol=1e-9 * np.abs(expected).max())


def test_rows_and_their_transpose_are_the_dense_products_paired_or_not() -> None:
    """G x and G' v from the knot-major rows, with two-sided rows (lower = -upper) computed once."""
    rng = np.random.default_rng(1)
    pb = RefineProblem(12, DT)
    T, F, n = pb.horizon, len(FAMILIES), pb.n_x
    cols = np.ascontiguousarray(pb.form_cols[:T], dtype=np.int64)
    H = rng.normal(size=(T, 2 * F, 8)) * pb._form_free[:, None, :]
    for f in (0, 2, 5):
        H[:, F + f] = -H[:, f]
    H[3, F + 2, 4] += 1e-3  # one knot of a paired family that is not
    kind = interior._kinds(H)
    two = kind == interior.TWO_SIDED
    assert two[:, [0, 5]].all() and not two[3, 2] and two[np.arange(T) != 3, 2].all()
    assert (kind[:, [1, 3, 4]] == interior.ONE_SIDED).all() and kind[3, 2] == interior.ONE_SIDED
    G = np.zeros((T, 2 * F, n))
    for k in range(T):
        np.add.at(G[k], (slice(None), cols[k]), H[k])
    x, v = rng.normal(size=n), rng.normal(size=(T, 2 * F))
    gx, out = np.empty((T, 2 * F)), np.zeros(n)
    interior._rows(H, cols, kind, x, gx)
    interior._rows_t(H, cols, kind, v, out)
    np.testing.assert_allclose(gx, G @ x, atol=1e-12)
    np.testing.assert_allclose(out, np.einsum("krn,kr->n", G, v), atol=1e-12)
    # A family left out: its rows are neither computed nor summed.
    kind[:, 1] = interior.LEFT_OUT
    gx[:] = 7.0
    out[:] = 0.0
    interior._rows(H, cols, kind, x, gx)
    interior._rows_t(H, cols, kind, v, out)
    assert (gx[:, [1, F + 1]] == 7.0).all()
    np.testing.assert_allclose(gx[:, [0, 2, F]], (G @ x)[:, [0, 2, F]], atol=1e-12)
    v[:, [1, F + 1]] = 0.0
    np.testing.assert_allclose(out, np.einsum("krn,kr->n", G, v), atol=1e-12)


def one_row(w: float, rho: float) -> tuple:
    """min 1/2 |x|^2 + w s + rho/2 s^2  s.t.  x_0 - s <= -1 (and -x_0 - s <= 10), s >= 0 over one knot."""
    band = interior.band_of(np.eye(8))
    H = np.zeros((1, 2, 8))
    H[0, 0, 0], H[0, 1, 0] = 1.0, -1.0
    b = np.array([[-1.0, 10.0]])
    cols = np.arange(8, dtype=np.int64)[None]
    x, s = np.zeros(8), np.empty((1, 1))
    status, iters = interior.solve_one(band, np.zeros(8), H, cols, b, w, rho, x, s, 60, **TOL, margin=np.inf)
    return status, x, s


def test_known_answer_exact_penalty_holds_the_row() -> None:
    """The row's multiplier is 1: a slack weight above it keeps x_0 = -1 exactly with s = 0."""
    status, x, s = one_row(w=10.0, rho=1.0)
    assert status == interior.SOLVED
    np.testing.assert_allclose(x, [-1.0] + [0.0] * 7, atol=1e-7)
    assert abs(s[0, 0]) < 1e-7


def test_known_answer_a_cheap_slack_gives_way() -> None:
    """Below the multiplier the slack is used: x_0 = -1 + s minimises 1/2 (s - 1)^2 + w s + rho/2 s^2,
    so s = (1 - w) / (1 + rho)."""
    w, rho = 0.4, 0.5
    status, x, s = one_row(w, rho)
    expected = (1.0 - w) / (1.0 + rho)
    assert status == interior.SOLVED
    assert s[0, 0] == pytest.approx(expected, abs=1e-7)
    assert x[0] == pytest.approx(-1.0 + expected, abs=1e-7)


def kkt_residuals(pb: RefineProblem, vals, b: int, x: np.ndarray, s: np.ndarray) -> dict[str, float]:  # noqa: ANN001
    """Optimality of (x, s) for plan b recomputed densely: the best multipliers by nonnegative least
    squares on the rows and slack bounds that are active."""
    from scipy.optimize import nnls

    F, T = len(FAMILIES), pb.horizon
    n = pb.n_x
    G = np.zeros((2 * F * T, n))
    np.add.at(G, (np.arange(2 * F * T)[:, None], pb.form_cols), vals.H[b])
    slack = np.tile(s, 2)  # row i uses slack i mod FT
    excess = G @ x - slack - vals.b[b]
    active_rows = excess > -1e-2  # generous: a row left out must have a negligible multiplier
    active_bounds = s < 1e-2
    q = vals.q[b, :n] / pb.cost_scale
    w, rho = pb.weights.slack, pb.weights.slack_quadratic
    grad = np.concatenate((dense(vals.band[b]) @ x + q, w + rho * s))
    E = np.vstack((np.eye(F * T), np.eye(F * T)))
    J_rows = np.hstack((G, -E))[active_rows]  # d(row)/d(x, s)
    J_bounds = -np.eye(n + F * T)[n:][active_bounds]  # -s <= 0
    J = np.vstack((J_rows, J_bounds))
    # stationarity: grad + J' y = 0 with y >= 0
    y, resid = nnls(J.T, -grad) if len(J) else (np.zeros(0), np.linalg.norm(grad))
    return {"primal": float(max(excess.max(), (-s).max(), 0.0)), "stationarity": float(resid / max(1.0, np.abs(q).max()))}


@pytest.mark.parametrize("margin", [np.inf, 4.0, 0.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_solutions_meet_the_optimality_conditions(seed: int, margin: float) -> None:
    """The whole QP's conditions, whatever the screening margin (0: every family with room to spare at
    the start is left out, and the ones the answer breaks are put back)."""
    refiner = QPRefiner(horizon=30, dt=DT, sqp_passes=1)
    pb = refiner.problem
    raw, ego = random_plans(np.random.default_rng(seed), 4, 30, DT, harsh=True)
    tracking, theta, vref, coupling = refiner.reference(raw, ego)
    vals = pb.values(raw[..., :2], initial_state(ego), tracking, theta, vref, coupling=coupling)
    F = len(FAMILIES)
    for b in range(len(raw)):
        H, bounds = vals.Hk[b], vals.bk[b]
        x = pb.unconstrained(vals.q[b : b + 1], vals.band[b : b + 1])[0]
        s = np.empty((pb.horizon, F))
        status, _ = interior.solve_one(
            vals.band[b], vals.q[b, : pb.n_x] / pb.cost_scale, H, refiner._cols, bounds,
            pb.weights.slack, pb.weights.slack_quadratic, x, s, 200, **TOL, margin=margin,
        )  # margin 0 takes up to 64 iterations here, in several rounds
        assert status == interior.SOLVED
        res = kkt_residuals(pb, vals, b, x, s.T.ravel())
        assert res["primal"] < 1e-6 and res["stationarity"] < 1e-5, res


def test_problem_order_rows_are_the_knot_major_rows() -> None:
    """PlanValues.H / b (side, family, knot: what OSQP and piqp read) hold the interior point's
    knot-major rows Hk / bk, row for row."""
    F, T = len(FAMILIES), 12
    pb = RefineProblem(T, DT)
    raw, ego = random_plans(np.random.default_rng(2), 3, T, DT, harsh=True)
    tracking, theta, vref, coupling = QPRefiner(horizon=T, dt=DT).reference(raw, ego)
    vals = pb.values(raw[..., :2], initial_state(ego), tracking, theta, vref, coupling=coupling)
    H, b = vals.H, vals.b
    for side in range(2):
        for f in range(F):
            for k in range(T):
                row = side * F * T + f * T + k
                assert np.array_equal(H[:, row], vals.Hk[:, k, side * F + f])
                assert np.array_equal(b[:, row], vals.bk[:, k, side * F + f])
