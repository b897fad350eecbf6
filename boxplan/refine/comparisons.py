"""The qpsolvers back ends (piqp, clarabel, proxqp, osqp, ...) on the refiner's QP, for comparison
(bench/refine.py, the tests): qpsolvers' form min 1/2 x'Px + q'x s.t. G x <= h, A x = b, converted
from the sparse form (`PlanValues.Px`, `Ax`, `l`, `u`) on every call (qpsolvers builds a new solver
each time). Not used on the control path.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from boxplan.refine.problem import PlanValues, RefineProblem

if TYPE_CHECKING:
    import qpsolvers

PREFERRED: tuple[str, ...] = ("piqp", "clarabel", "proxqp", "osqp")


def _qpsolvers():
    """qpsolvers, which only the comparisons use ([reference] extra): loaded on first use."""
    from boxplan.extras import require

    require("reference", "qpsolvers")
    import qpsolvers

    return qpsolvers


def available_backends() -> list[str]:
    """The preferred sparse back ends that qpsolvers finds installed here."""
    return [s for s in PREFERRED if s in _qpsolvers().available_solvers]


def full_p(problem: RefineProblem, vals: PlanValues, b: int) -> sp.csc_matrix:
    """Plan b's P as a full symmetric CSC matrix (the problem writes its upper triangle)."""
    upper = problem.P_csc(vals.Px[b])
    return (upper + sp.triu(upper, 1).T).tocsc()


def to_qpsolvers(problem: RefineProblem, vals: PlanValues, b: int) -> qpsolvers.Problem:
    """Plan b of `vals` as a qpsolvers.Problem (P full symmetric, equalities split from inequalities)."""
    A = problem.A_csc(vals.Ax[b]).tocsr()
    lo, hi = vals.l[b], vals.u[b]
    eq = np.isfinite(lo) & np.isfinite(hi) & (lo == hi)
    up = np.isfinite(hi) & ~eq
    down = np.isfinite(lo) & ~eq
    G = sp.vstack((A[up], -A[down])).tocsc()
    h = np.concatenate((hi[up], -lo[down]))
    return _qpsolvers().Problem(full_p(problem, vals, b), vals.q[b].copy(), G, h, A[eq].tocsc(), hi[eq].copy())


def solve_backend(problem: RefineProblem, vals: PlanValues, b: int, solver: str, **options: float) -> np.ndarray | None:
    """Solve plan b with a qpsolvers back end; the solution [n] in the QP's layout, or None."""
    solution = _qpsolvers().solve_problem(to_qpsolvers(problem, vals, b), solver=solver, **options)
    if not solution.found or solution.x is None or not np.all(np.isfinite(solution.x)):
        return None
    return np.asarray(solution.x)
