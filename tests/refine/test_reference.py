"""Every solver path (control points, no dynamics rows) agrees with the cvxpy specification (p, v, a and
the exact integration rows) of the same QP."""

from __future__ import annotations

import numpy as np
import pytest

from boxplan.refine.problem import RefineProblem
from boxplan.refine.qp import QPRefiner, initial_state

pytest.importorskip("cvxpy", reason="the cvxpy reference needs the [reference] extra")

from boxplan.refine.reference import CvxpyRefineQP, one_plan, solve_rebuilt  # noqa: E402
from boxplan.refine.samples import random_plans

from .conftest import DT, TIGHT


def _agreement(refiner: QPRefiner, reference: CvxpyRefineQP, raw: np.ndarray, ego: np.ndarray) -> np.ndarray:
    out = refiner.refine(raw, ego)
    x0 = initial_state(ego)
    tracking, theta, vref, coupling = refiner.reference(raw, ego)
    errors = []
    for b in range(raw.shape[0]):
        sol = reference.solve(x0[b], one_plan(tracking, b), theta[b], vref[b], coupling[b], **TIGHT)
        # Clarabel at 1e-10 stalls just short of its tolerance on 1 of the 200 slow-test plans
        # ("optimal_inaccurate"); its answer is still good to well under the 1 cm compared here.
        assert sol.status in ("optimal", "optimal_inaccurate")
        errors.append(np.abs(out.positions[b] - sol.positions).max())
    return np.asarray(errors)


@pytest.mark.parametrize("backend", ["interior", "osqp"])
def test_solvers_and_cvxpy_agree_within_1cm(cvxpy30: CvxpyRefineQP, backend: str) -> None:
    refiner = QPRefiner(horizon=30, dt=DT, sqp_passes=1, backend=backend)
    raw, ego = random_plans(np.random.default_rng(21), 8, 30, DT, harsh=True)
    errors = _agreement(refiner, cvxpy30, raw, ego)
    assert errors.max() < (5e-3 if backend == "interior" else 0.01)  # interior: INTERIOR_TOLERANCES, about 2 mm


def test_fast_exit_is_the_qp_optimum(refiner30: QPRefiner, cvxpy30: CvxpyRefineQP) -> None:
    """A plan whose unconstrained optimum holds every limit skips the solver and is still exact."""
    raw, ego = random_plans(np.random.default_rng(4), 6, 30, DT, harsh=False)
    out = refiner30.refine(raw, ego)
    exits = [b for b in range(6) if out.solver[b] == "none"]
    assert exits
    errors = _agreement(refiner30, cvxpy30, raw[exits], ego[exits])
    assert errors.max() < 1e-6


def test_rebuilt_and_dpp_references_agree() -> None:
    pb = RefineProblem(12, DT)
    raw, ego = random_plans(np.random.default_rng(3), 1, 12, DT, harsh=True)
    x0 = initial_state(ego)
    tracking, theta, vref, coupling = QPRefiner(horizon=12, dt=DT).reference(raw, ego)
    a = CvxpyRefineQP(pb).solve(x0[0], one_plan(tracking, 0), theta[0], vref[0], coupling[0], **TIGHT)
    b = solve_rebuilt(pb, x0[0], one_plan(tracking, 0), theta[0], vref[0], coupling[0], **TIGHT)
    # Clarabel stops within 2e-6 of the optimum's value here, and the positions follow to about 1e-5 m (a
    # 1e-12 change of theta moved the two solves 3e-5 m apart, and OSQP, piqp and the interior point
    # land within that spread too).
    assert abs(a.objective - b.objective) <= 1e-5 * max(1.0, abs(a.objective))
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["interior", "osqp"])
def test_solvers_and_cvxpy_agree_within_1cm_over_many_plans(backend: str) -> None:
    # one QP, as the cvxpy reference; accuracy, not the control period's deadline: OSQP's per-solve time
    # limit (0.1 s by default) cut solves short by metres on a loaded machine
    refiner = QPRefiner(horizon=80, dt=DT, sqp_passes=1, backend=backend, time_limit=10.0, hard_braking=False)
    reference = CvxpyRefineQP(refiner.problem)
    rng = np.random.default_rng(22)
    errors = []
    for harsh in (True, False):
        raw, ego = random_plans(rng, 100, 80, DT, harsh=harsh)
        errors.append(_agreement(refiner, reference, raw, ego))
    assert np.concatenate(errors).max() < 0.01


def test_reference_is_dpp() -> None:
    assert CvxpyRefineQP(RefineProblem(10, DT)).model.problem.is_dpp()
