"""The OSQP and piqp back ends of the refiner's QP, each set up once per horizon with the fixed
sparsity patterns (`RefineProblem`): every plan writes new values into the same solver.

Both take the QP's sparse form (`PlanValues.Px`, `Ax`, `l`, `u`):
- `OsqpBackend`: OSQP 1.x. Every call writes new values through the precomputed index maps
  (`update(q, l, u, Px, Ax)`), resets rho when the last solve adapted it, and warm-starts from the
  raw plan (x = 0) with the slack-bound duals at their value for inactive limits; no polishing, no
  Ruiz scaling, an iteration cap and a time limit. Its absolute tolerance is tight because the cost
  is soft along the raw path: a dual residual moves the progress along it far more than the
  position across it. ADMM needs hundreds of iterations on this QP.
- `PiqpBackend`: piqp's sparse interior point; the limit rows go in as two-sided inequalities
  h_l <= G x <= h_u, the slacks' s >= 0 as variable bounds (no rows).

Guards against OSQP 1.x traps:
- status codes: 1 solved, 2 solved inaccurate, 3 primal infeasible, ... (0.6's "negative is failure"
  is wrong on 1.x): only `OSQP_SOLVED` with a finite x counts as success (`osqp_succeeded`).
- values written in another pattern are accepted silently by OSQP: `write` checks lengths, and
  `check_pattern` checks a matrix against the pattern the solver was set up with (`PatternMismatch`).
- P must be upper-triangular (a lower-only P silently loses terms): built upper and checked at setup.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import piqp
import scipy.sparse as sp

from boxplan.refine.problem import PlanValues, RefineProblem

OSQP_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)  # 1
OSQP_SOLVED_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)  # 2
OSQP_PRIMAL_INFEASIBLE = int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE)  # 3 on 1.x (negative on 0.6)
OSQP_TIME_LIMIT = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)  # 8
PIQP_SOLVED = 1
"""solver_status of a plan that piqp (as the primary back end) solved."""
PIQP_FAILED = 11
"""solver_status of a plan that piqp (as the primary back end) did not solve (OSQP's "unsolved")."""


def osqp_succeeded(status_val: int, x: np.ndarray | None, accept_inaccurate: bool = False) -> bool:
    """True for OSQP 1.x's SOLVED (1) with a finite solution (and SOLVED_INACCURATE (2) if asked).

    3 (primal infeasible; its x is junk of order 1e9), 4-6 (infeasible, inaccurate), 7 (max
    iterations), 8 (time limit), 9 (non-convex), 10, 11 all count as failures.
    """
    ok = {OSQP_SOLVED, OSQP_SOLVED_INACCURATE} if accept_inaccurate else {OSQP_SOLVED}
    return int(status_val) in ok and x is not None and bool(np.all(np.isfinite(x)))


class PatternMismatch(AssertionError):
    """Matrix values in another sparsity pattern than the solver was set up with."""


class OsqpBackend:
    """OSQP set up once for a RefineProblem with `settings` (OSQP's, as `QPRefiner` chooses them);
    `write` one plan's values, then `solve`."""

    def __init__(self, problem: RefineProblem, vals: PlanValues, settings: dict[str, Any]) -> None:
        self.problem, self.rho = problem, float(settings["rho"])
        P = problem.P_csc(vals.Px[0])
        if sp.tril(P, -1).nnz:
            raise PatternMismatch("P must be passed upper-triangular")
        self._solver = osqp.OSQP()
        self._solver.setup(P, vals.q[0], problem.A_csc(vals.Ax[0]), vals.l[0], vals.u[0], **settings)
        self._rho_dirty = False

    def check_pattern(self, P: sp.spmatrix | None = None, A: sp.spmatrix | None = None) -> None:
        """Raise PatternMismatch unless P / A have exactly the set-up pattern (OSQP would not notice)."""
        pb = self.problem
        for name, m, ptr, idx in (("P", P, pb.P_indptr, pb.P_indices), ("A", A, pb.A_indptr, pb.A_indices)):
            if m is None:
                continue
            c = sp.csc_matrix(m)
            if not c.has_sorted_indices:
                c.sort_indices()
            if not (np.array_equal(c.indptr, ptr) and np.array_equal(c.indices, idx)):
                raise PatternMismatch(
                    f"{name} has another sparsity pattern ({c.nnz} entries) than the solver was set up with "
                    f"({len(idx)}); write values through the problem's index map instead"
                )

    def write(self, q: np.ndarray, Px: np.ndarray, Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:  # noqa: E741
        """Write one plan's values into the solver (Px and Ax in their fixed CSC orders)."""
        pb = self.problem
        nP = len(pb.P_indices)
        if Px.shape != (nP,) or Ax.shape != (pb.A_nnz,) or q.shape != (pb.n,) or l.shape != (pb.m,) or u.shape != (pb.m,):
            raise PatternMismatch(
                f"q, Px, Ax, l, u must have {pb.n}, {nP}, {pb.A_nnz}, {pb.m}, {pb.m} entries, "
                f"got {q.shape}, {Px.shape}, {Ax.shape}, {l.shape}, {u.shape}"
            )
        self._solver.update(q=q, l=l, u=u, Px=Px, Ax=Ax)

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of a solve from the raw plan: x = 0, and the duals of inactive soft limits."""
        pb = self.problem
        y = np.zeros(pb.m)
        y[pb.slack_rows] = -pb.weights.slack * pb.cost_scale  # s = 0 held by s >= 0 alone
        return np.zeros(pb.n), y

    def solve(self, cold: bool, x_start: np.ndarray | None = None) -> tuple[np.ndarray | None, int, int]:
        """One OSQP solve of the written values (warm: from x_start [n] if given, else the raw plan).
        -> (x or None, iterations, status)."""
        solver = self._solver
        if self._rho_dirty:
            solver.update_settings(rho=self.rho)  # the last solve adapted rho to another plan
            self._rho_dirty = False
        if cold:
            solver.warm_start(x=np.zeros(self.problem.n), y=np.zeros(self.problem.m))
        else:
            x, y = self.start()
            solver.warm_start(x=x if x_start is None else x_start, y=y)
        res = solver.solve(raise_error=False)
        self._rho_dirty = int(res.info.rho_updates) > 0
        status = int(res.info.status_val)
        ok = osqp_succeeded(status, res.x, accept_inaccurate=cold)
        return (res.x.copy() if ok else None), int(res.info.iter), status



@dataclass
class PiqpResult:
    """x [n] (None unless solved), iterations, piqp's status name."""

    x: np.ndarray | None
    iterations: int
    status: str


class PiqpBackend:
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
        # A fresh preconditioner per plan: reusing the last plan's is faster but made the restart fail
        # on a harsh plan it solves from scratch, and the restart is where piqp runs when the interior
        # point is the primary back end. As the primary back end no setting was measurably faster
        # (bench/refine.py's piqp row: preconditioner reuse, fewer preconditioner iterations, eps).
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
