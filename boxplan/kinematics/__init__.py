"""boxplan.kinematics: vehicle parameters and limits, trajectory derivatives, bicycle model, trackers.

Depends on nothing else in boxplan. Every formula is written once in torch; numpy callers get numpy back.
Plans are at the ego's geometric centre; the bicycle model and the trackers work at the rear axle
(convert with rear_axle_from_center / center_from_rear_axle).
"""

from boxplan.kinematics.bicycle import rollout, step
from boxplan.kinematics.control import LQRTracker, PurePursuit, fit_speed_curvature_profiles, track
from boxplan.kinematics.derivatives import (
    Derivatives,
    curvature_of_steering,
    steering_from_yaw_rate,
    steering_of,
    trajectory_derivatives,
)
from boxplan.kinematics.geometry import center_from_rear_axle, rear_axle_from_center, wrap_angle
from boxplan.kinematics.params import Limits, VehicleParams, load_toml

__all__ = [
    "Derivatives",
    "LQRTracker",
    "Limits",
    "PurePursuit",
    "VehicleParams",
    "center_from_rear_axle",
    "curvature_of_steering",
    "fit_speed_curvature_profiles",
    "load_toml",
    "rear_axle_from_center",
    "rollout",
    "step",
    "steering_from_yaw_rate",
    "steering_of",
    "track",
    "trajectory_derivatives",
    "wrap_angle",
]
