"""Other solvers for the refiner's QP: a persistent piqp solver (a back end, and the restart after a
failed solve) and the qpsolvers back ends (piqp, clarabel, proxqp, osqp, ...) for comparison.

Both take the sparse form of the QP that the OSQP back end solves (`PlanValues.Px`, `Ax`, `l`, `u`):
- `PiqpSolver`: piqp's sparse interior-point solver set up ONCE per horizon with the fixed patterns;
  each plan writes new values with piqp's own `update(P, c, G, h_l, h_u)`. The limit rows go in as
  two-sided inequalities h_l <= G x <= h_u, the slacks' s >= 0 as variable bounds (no rows).
- `solve_backend`: qpsolvers' form min 1/2 x'Px + q'x s.t. G x <= h, A x = b, converted on every call
  (qpsolvers builds a new solver each time). Not used on the control path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import piqp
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


@dataclass
class PiqpResult:
    """x [n] (None unless solved), iterations, piqp's status name."""

    x: np.ndarray | None
    iterations: int
    status: str


class PiqpSolver:
    """piqp set up once for a RefineProblem; `solve(vals, b)` writes plan b's values and solves.

    soft=False pins the slacks at 0 (hard limits). eps: piqp's absolute tolerance.
    """

    def __init__(self, problem: RefineProblem, vals: PlanValues, soft: bool = True, eps: float = 1e-5) -> None:
        self.problem = problem
        n_x, n = problem.n_x, problem.n
        self.x_lower = np.concatenate((np.full(n_x, -np.inf), np.zeros(problem.n_slack)))
        self.x_upper = np.concatenate((np.full(n_x, np.inf), np.full(problem.n_slack, np.inf if soft else 0.0)))
        self._rows = slice(0, 2 * problem.n_slack)
        self.solver = piqp.SparseSolver()
        self.solver.settings.eps_abs = eps
        self.solver.settings.eps_rel = 0.0
        # A fresh preconditioner per plan: reusing the last plan's (2.7 vs 4.5 ms at T = 80) made the
        # restart fail on a plan it solves from scratch (one of 100 harsh plans, measured), and the
        # restart is where piqp runs now that the interior point is the hot path.
        self.solver.settings.preconditioner_reuse_on_update = False
        # piqp usually needs 15-25 iterations; a plan that stops and backs up took 216 (its default cap is
        # 250), and as the restart it is the last solver before the clamp.
        self.solver.settings.max_iter = 1000
        self.solver.setup(
            problem.P_csc(vals.Px[0]), vals.q[0], None, None, problem.G_csc(vals.Ax[0]), vals.l[0, self._rows], vals.u[0, self._rows],
            self.x_lower, self.x_upper,
        )
        assert n == len(self.x_lower)

    def solve(self, vals: PlanValues, b: int) -> PiqpResult:
        pb = self.problem
        self.solver.update(
            P=pb.P_csc(vals.Px[b]), c=vals.q[b], G=pb.G_csc(vals.Ax[b]), h_l=vals.l[b, self._rows], h_u=vals.u[b, self._rows]
        )
        status = self.solver.solve()
        res = self.solver.result
        ok = status == piqp.PIQP_SOLVED and np.all(np.isfinite(res.x))
        return PiqpResult(np.array(res.x) if ok else None, int(res.info.iter), str(status))
