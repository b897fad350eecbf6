"""Small pose helpers shared by the kinematics modules: angle wrapping and the centre/rear-axle shift.

Every formula is written once. `wrap_angle` and the centre/rear-axle shift run over an array
namespace `xp`, torch or numpy (torch takes numpy's names such as `axis=`): numpy in, numpy out.
"""

from __future__ import annotations

import math
from typing import TypeVar, cast, overload

import numpy as np
import torch

from boxplan.kinematics.params import VehicleParams

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def as_tensor(x: np.ndarray | torch.Tensor, name: str) -> tuple[torch.Tensor, bool]:
    """Return (`x` as a floating torch tensor, whether it came in as numpy).

    Integer numpy input is promoted to float64; float numpy arrays are shared, not copied.
    """
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            x = x.to(torch.get_default_dtype())
        return x, False
    if isinstance(x, np.ndarray):
        if not np.issubdtype(x.dtype, np.floating):
            x = x.astype(np.float64)
        if not x.flags.c_contiguous:  # e.g. negative strides, which torch.from_numpy refuses
            x = np.ascontiguousarray(x)
        return torch.from_numpy(x), True
    raise TypeError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")


def as_float_array(x: np.ndarray) -> np.ndarray:
    """A numpy array as floating point (integers promoted to float64; float arrays shared, not copied)."""
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def to_numpy(x: torch.Tensor) -> np.ndarray:
    """Detach a torch result and hand it back as numpy (the inverse of `as_tensor` for numpy callers)."""
    return x.detach().cpu().numpy()


def _wrap(angle, xp):  # noqa: ANN001, ANN202 - xp: torch or numpy, which share remainder and where
    wrapped = xp.remainder(angle + math.pi, 2.0 * math.pi) - math.pi  # [-pi, pi)
    return xp.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)


@overload
def wrap_angle(angle: torch.Tensor) -> torch.Tensor: ...
@overload
def wrap_angle(angle: np.ndarray | float) -> np.ndarray: ...
def wrap_angle(angle: np.ndarray | torch.Tensor | float) -> np.ndarray | torch.Tensor:
    """Wrap angles to (-pi, pi]; gradient 1 everywhere except on the cut itself.

    angle: any shape, torch or numpy (a Python float comes back as a 0-d numpy array).
    """
    if isinstance(angle, torch.Tensor):
        return _wrap(angle, torch)
    return np.asarray(_wrap(np.asarray(angle, dtype=np.float64), np))  # one definition, no torch round trip


def _check_poses(poses: np.ndarray | torch.Tensor, name: str) -> None:
    if poses.ndim < 1 or poses.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [..., 3] (x, y, yaw), got {tuple(poses.shape)}")


def _shift_along_heading(poses: ArrayT, distance: float, name: str) -> ArrayT:
    """Move (x, y) by `distance` along each pose's heading; yaw unchanged.  [..., 3] -> [..., 3]."""
    if isinstance(poses, np.ndarray):
        t, xp = as_float_array(poses), np
    else:
        t, xp = as_tensor(poses, name)[0], torch
    _check_poses(t, name)
    yaw = t[..., 2]
    out = xp.stack((t[..., 0] + distance * xp.cos(yaw), t[..., 1] + distance * xp.sin(yaw), yaw), axis=-1)
    return cast(ArrayT, out)


def rear_axle_from_center(poses: ArrayT, params: VehicleParams | None = None) -> ArrayT:
    """Rear-axle poses from geometric-centre poses: shift back by `params.rear_axle_to_center`.

    poses: [..., 3] (x, y, yaw), torch or numpy (numpy in -> numpy out).
    """
    params = params or VehicleParams()
    return _shift_along_heading(poses, -params.rear_axle_to_center, "poses")


def center_from_rear_axle(poses: ArrayT, params: VehicleParams | None = None) -> ArrayT:
    """Geometric-centre poses from rear-axle poses: shift forward by `params.rear_axle_to_center`.

    poses: [..., 3] (x, y, yaw), torch or numpy (numpy in -> numpy out).
    """
    params = params or VehicleParams()
    return _shift_along_heading(poses, params.rear_axle_to_center, "poses")
