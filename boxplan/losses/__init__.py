"""Differentiable planning losses (torch, batched): imitation L1, jerk, curvature, collision proximity.

Each term is a function on tensors returning (value, parts); PlanningLoss sums them with LossWeights.
"""

from boxplan.losses.collision import (
    circle_clearance,
    collision_loss,
    ego_circles,
    local_box_signed_distance,
    point_box_signed_distance,
)
from boxplan.losses.curvature import curvature_loss
from boxplan.losses.imitation import imitation_loss
from boxplan.losses.jerk import jerk_loss
from boxplan.losses.total import LossOutput, LossWeights, PlanningLoss

__all__ = [
    "LossOutput",
    "LossWeights",
    "PlanningLoss",
    "circle_clearance",
    "collision_loss",
    "curvature_loss",
    "ego_circles",
    "imitation_loss",
    "jerk_loss",
    "local_box_signed_distance",
    "point_box_signed_distance",
]
