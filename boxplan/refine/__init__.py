"""boxplan.refine: the QP smoother that makes raw plans drivable (banded interior-point hot path,
compiled with numba; OSQP and piqp back ends; cvxpy reference; qpsolvers comparisons). Depends only on
boxplan.kinematics.

It tracks the raw plan along and across its own path (`path.py`): cross-track error stiff, progress
and speed soft, so a plan the car cannot meet in time is followed later on its path, never beside it.
DESIGN.md beside this file says why this formulation and not a path/speed split."""

from boxplan.refine.backends import osqp_succeeded
from boxplan.refine.problem import FAMILIES, RefineProblem, RefineWeights
from boxplan.refine.qp import QPRefiner
from boxplan.refine.result import RefinedTrajectory, RefineStatus

__all__ = [
    "FAMILIES",
    "QPRefiner",
    "RefineProblem",
    "RefineStatus",
    "RefineWeights",
    "RefinedTrajectory",
    "osqp_succeeded",
]
