"""boxplan.refine: the QP smoother that makes raw plans drivable (OSQP hot path; cvxpy reference;
qpsolvers back ends). Depends only on boxplan.kinematics."""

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
