"""SE(2) frames as 3x3 homogeneous transforms, named `a_from_b` (takes points in b to a)."""

from __future__ import annotations

import numpy as np

from boxplan.kinematics.geometry import wrap_angle

__all__ = [
    "ego_from_world", "transform_points", "transform_poses", "transform_states", "transform_vectors",
    "transform_yaw", "world_from_pose", "wrap_angle",
]  # fmt: skip


def world_from_pose(x: float, y: float, yaw: float) -> np.ndarray:
    """[3, 3] transform taking points in the frame of a pose (x, y, yaw) to the world."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def ego_from_world(x: float, y: float, yaw: float) -> np.ndarray:
    """[3, 3] transform taking world points into the frame of the ego at pose (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, -(c * x + s * y)], [-s, c, s * x - c * y], [0.0, 0.0, 1.0]])


def transform_points(a_from_b: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [..., 2] in b -> [..., 2] in a."""
    return points @ a_from_b[:2, :2].T + a_from_b[:2, 2]


def transform_vectors(a_from_b: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Free vectors [..., 2] (velocities, tangents) in b -> [..., 2] in a (rotation only)."""
    return vectors @ a_from_b[:2, :2].T


def transform_yaw(a_from_b: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Headings [...] in b -> [...] in a, wrapped to (-pi, pi]."""
    return wrap_angle(yaw + np.arctan2(a_from_b[1, 0], a_from_b[0, 0]))


def transform_poses(a_from_b: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses [..., 3] (x, y, yaw) in b -> [..., 3] in a."""
    out = np.empty_like(poses, dtype=np.float64)
    out[..., :2] = transform_points(a_from_b, poses[..., :2])
    out[..., 2] = transform_yaw(a_from_b, poses[..., 2])
    return out


def transform_states(a_from_b: np.ndarray, states: np.ndarray) -> np.ndarray:
    """States [..., 5] (x, y, yaw, vx, vy) in b -> [..., 5] in a."""
    out = np.empty_like(states, dtype=np.float64)
    out[..., :3] = transform_poses(a_from_b, states[..., :3])
    out[..., 3:5] = transform_vectors(a_from_b, states[..., 3:5])
    return out
