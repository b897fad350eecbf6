"""Guards against OSQP 1.x traps: status codes, silently wrong patterns, lower-triangular P."""

from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from boxplan.refine.backends import OSQP_PRIMAL_INFEASIBLE, PatternMismatch, osqp_succeeded
from boxplan.refine.comparisons import solve_backend
from boxplan.refine.qp import QPRefiner, initial_state
from boxplan.refine.result import RefineStatus
from boxplan.refine.samples import random_plans

from .conftest import DT, line


def test_status_codes_of_osqp_1x() -> None:
    assert OSQP_PRIMAL_INFEASIBLE == 3  # positive on 1.x: "status < 0 means failure" would miss it
    assert osqp_succeeded(1, np.zeros(3))
    for code in (2, 3, 4, 5, 6, 7, 8, 9, 10, 11):
        assert not osqp_succeeded(code, np.zeros(3))
    assert osqp_succeeded(2, np.zeros(3), accept_inaccurate=True)
    assert not osqp_succeeded(1, np.array([0.0, np.nan]))


def test_a_primal_infeasible_solve_reports_3_and_falls_back_without_raising() -> None:
    hard = QPRefiner(horizon=30, dt=DT, soft=False, max_iter=20000, backend="osqp")  # detection takes a few thousand
    raw, ego = line(30, 5.0)
    ego = ego.copy()
    ego[3] = 40.0  # past max_speed, which one step of braking cannot undo: the hard problem is infeasible
    out = hard.refine(raw, ego)
    assert out.solver_status[0] == OSQP_PRIMAL_INFEASIBLE
    assert out.status == [RefineStatus.FALLBACK_CLAMP] and out.solver == ["clamp"]
    assert np.all(np.isfinite(out.positions))
    # The soft problem stays feasible with the same initial state.
    soft = QPRefiner(horizon=30, dt=DT).refine(raw, ego)
    assert soft.status == [RefineStatus.SOLVED_RELAXED]


def _values(refiner: QPRefiner, seed: int = 0):
    raw, ego = random_plans(np.random.default_rng(seed), 1, refiner.horizon, DT, harsh=True)
    tracking, theta, vref, coupling = refiner.reference(raw, ego)
    return refiner.problem.values(raw[..., :2], initial_state(ego), tracking, theta, vref, coupling=coupling)


def test_a_matrix_in_another_pattern_is_detected(refiner30: QPRefiner) -> None:
    pb = refiner30.problem
    straight = pb.values(np.zeros((1, 30, 2)), np.zeros((1, 6)), pb.straight_tracking(), np.zeros((1, 31)), np.ones((1, 30)))
    A, P = pb.A_csc(straight.Ax[0]), pb.P_csc(straight.Px[0])
    assert np.sum(A.data == 0.0) > 0  # sin(0) entries: explicit zeros in the fixed pattern
    assert np.sum(P.data == 0.0) > 0  # x-y terms of a path along x: explicit zeros too
    refiner30.check_pattern(A=A, P=P)  # the right patterns pass
    dropped = sp.csc_matrix(A.toarray())  # scipy drops explicit zeros: another pattern
    with pytest.raises(PatternMismatch):
        refiner30.check_pattern(A=dropped)
    with pytest.raises(PatternMismatch):
        refiner30.check_pattern(P=sp.csc_matrix(P.toarray()))
    with pytest.raises(PatternMismatch):
        refiner30.check_pattern(P=(P + P.T).tocsc())  # full instead of the upper triangle
    with pytest.raises(PatternMismatch):
        refiner30.write(straight.q[0], straight.Px[0], dropped.data, straight.l[0], straight.u[0])


def test_osqp_itself_accepts_values_in_the_wrong_order_silently(refiner30: QPRefiner) -> None:
    """Why the pattern guard exists: same length, other order -> OSQP solves another problem."""
    pb = refiner30.problem
    vals = _values(refiner30)
    A = pb.A_csc(vals.Ax[0])
    settings = dict(verbose=False, eps_abs=1e-6, eps_rel=1e-6, polishing=False, max_iter=20000)
    P = pb.P_csc(vals.Px[0])
    good = osqp.OSQP()
    good.setup(P, vals.q[0], A, vals.l[0], vals.u[0], **settings)
    x_good = good.solve(raise_error=False).x
    wrong = osqp.OSQP()
    wrong.setup(P, vals.q[0], A, vals.l[0], vals.u[0], **settings)
    coo_order = A.tocoo().tocsr().data  # row-major order: the same numbers, another pattern
    assert len(coo_order) == len(A.data)
    wrong.update(Ax=coo_order)  # no error from OSQP
    x_wrong = wrong.solve(raise_error=False).x
    assert np.abs(x_wrong[: pb.n_x] - x_good[: pb.n_x]).max() > 1e-2


def test_p_is_upper_triangular_and_a_lower_only_p_would_be_wrong(refiner30: QPRefiner) -> None:
    pytest.importorskip("qpsolvers", reason="the full-P reference solve is the [reference] extra's")
    pb = refiner30.problem
    vals = _values(refiner30, seed=1)
    P = pb.P_csc(vals.Px[0])
    assert sp.tril(P, -1).nnz == 0 and sp.triu(P, 1).nnz > 0
    reference = solve_backend(pb, vals, 0, "clarabel")  # full symmetric P
    assert reference is not None
    settings = dict(verbose=False, eps_abs=1e-8, eps_rel=0.0, polishing=True, max_iter=100000, scaling=0)

    def solve(Pm: sp.spmatrix) -> np.ndarray:
        s = osqp.OSQP()
        s.setup(sp.csc_matrix(Pm), vals.q[0], pb.A_csc(vals.Ax[0]), vals.l[0], vals.u[0], **settings)
        return s.solve(raise_error=False).x

    def positions(x: np.ndarray) -> np.ndarray:
        return pb.knot_signals(pb.control_points(x[None], vals.points))["positions"][0]

    ours = solve(P)
    lower_only = solve(P.T)  # what a caller passing the lower triangle would get
    assert np.abs(positions(ours) - positions(reference)).max() < 1e-3
    assert np.abs(positions(lower_only) - positions(reference)).max() > 1e-2


def test_a_solve_out_of_time_goes_straight_to_the_clamp() -> None:
    """Status 8 (time limit): the budget is spent, so no restart; a plan needing no solver is still exact."""
    refiner = QPRefiner(horizon=30, dt=DT, time_limit=1e-7, backend="osqp")
    raw, ego = random_plans(np.random.default_rng(0), 1, 30, DT, harsh=True)  # limits active: needs a solver
    out = refiner.refine(raw, ego)
    assert out.solver_status[0] == 8 and out.solver == ["clamp"] and out.status == [RefineStatus.FALLBACK_CLAMP]
    assert np.all(np.isfinite(out.poses())) and np.isnan(out.model_violations["speed"][0])
    straight = refiner.refine(*line(30, 5.0))
    assert straight.solver == ["none"] and straight.status == [RefineStatus.SOLVED]
