"""boxplan.refine: the QP smoother that makes raw plans drivable (banded interior-point hot path,
compiled with numba; OSQP and piqp back ends; cvxpy reference; qpsolvers comparisons). Depends only on
boxplan.kinematics."""

from boxplan.refine.problem import FAMILIES, RefineProblem, RefineWeights
from boxplan.refine.qp import QPRefiner, RefinedTrajectory, RefineStatus, osqp_succeeded

__all__ = [
    "FAMILIES",
    "QPRefiner",
    "RefineProblem",
    "RefineStatus",
    "RefineWeights",
    "RefinedTrajectory",
    "osqp_succeeded",
]
