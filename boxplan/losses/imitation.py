"""Imitation: L1 between the plan and the expert's future on x, y and the wrapped yaw difference."""

from __future__ import annotations

import torch
from torch import Tensor

from boxplan.kinematics.geometry import wrap_angle


def _check(plan: Tensor, target: Tensor, target_mask: Tensor) -> None:
    if plan.ndim != 3 or plan.shape[-1] != 3:
        raise ValueError(f"plan must have shape [B, T, 3] (x, y, yaw), got {tuple(plan.shape)}")
    if tuple(target.shape) != tuple(plan.shape):
        raise ValueError(f"target must have shape [B, T, 3] = {list(plan.shape)}, got {tuple(target.shape)}")
    if tuple(target_mask.shape) != tuple(plan.shape[:2]):
        raise ValueError(
            f"target_mask must have shape [B, T] = {list(plan.shape[:2])}, got {tuple(target_mask.shape)}"
        )


def step_weights(steps: int, dt: float, time_decay: float, like: Tensor) -> Tensor:
    """Per-step weights exp(-time_decay * t_k) at t_k = (k + 1) * dt, k = 0 .. T-1.  -> [T].

    time_decay in 1/s; 0 gives equal weights (no decay).
    """
    if time_decay < 0:
        raise ValueError(f"time_decay must be >= 0 (1/s), got {time_decay}")
    t = torch.arange(1, steps + 1, dtype=like.dtype, device=like.device) * dt
    return torch.exp(-time_decay * t)


def imitation_loss(
    plan: Tensor,
    target: Tensor,
    target_mask: Tensor,
    xy_weight: float = 1.0,
    yaw_weight: float = 1.0,
    time_decay: float = 0.0,
    dt: float = 0.1,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Weighted L1 between plan and target over the steps where the target is available.

    plan, target: [B, T, 3] (x, y, yaw); target_mask: [B, T] bool.
    Per step: xy_weight * (|dx| + |dy|) + yaw_weight * |wrap(yaw_plan - yaw_target)|, the yaw
    difference wrapped to (-pi, pi] so that headings either side of the +-pi cut are close.
    The value is the mean over available steps, each weighted by exp(-time_decay * t_k)
    (a weighted mean: the decay shifts emphasis to early steps without changing the scale).
    Returns (value scalar, parts) with parts (detached, unweighted by xy/yaw weights)
      xy: weighted mean of |dx| + |dy| (m), yaw: weighted mean of |wrapped dyaw| (rad),
      ade: plain mean displacement ||(dx, dy)|| over available steps (m),
      fde: mean over samples of the displacement at each sample's last available step (m).
    Samples with no available step contribute nothing; with none at all the value is 0.
    """
    _check(plan, target, target_mask)
    diff = plan - target.to(plan.dtype)
    abs_xy = diff[..., 0].abs() + diff[..., 1].abs()  # [B, T]
    abs_yaw = wrap_angle(diff[..., 2]).abs()
    w = step_weights(plan.shape[1], dt, time_decay, plan) * target_mask.to(plan.dtype)  # [B, T]
    norm = w.sum().clamp(min=torch.finfo(plan.dtype).tiny)
    xy = (abs_xy * w).sum() / norm
    yaw = (abs_yaw * w).sum() / norm
    value = xy_weight * xy + yaw_weight * yaw
    return value, {"xy": xy.detach(), "yaw": yaw.detach(), **_displacement_errors(diff.detach(), target_mask)}


@torch.no_grad()
def _displacement_errors(diff: Tensor, mask: Tensor) -> dict[str, Tensor]:
    """ADE and FDE (m) from plan - target [B, T, 3] over the available steps [B, T]."""
    dist = torch.hypot(diff[..., 0], diff[..., 1])  # [B, T]
    m = mask.to(dist.dtype)
    ade = (dist * m).sum() / m.sum().clamp(min=1.0)
    steps = torch.arange(mask.shape[1], device=mask.device)
    last = torch.where(mask, steps, -1).amax(dim=1)  # [B], -1 when no step is available
    has = last >= 0
    final = dist.gather(1, last.clamp(min=0)[:, None])[:, 0]
    fde = (final * has).sum() / has.sum().clamp(min=1)
    return {"ade": ade, "fde": fde}

