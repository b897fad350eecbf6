"""Kinematic priors: the rollout a plan is a residual to (ModelConfig.prior).

From the ego state at t0 (Batch.ego_state: speed, longitudinal acceleration, ...) a speed profile gives
the distance travelled s(t); the ego covers it straight on along its heading (x = s(t), y = 0, yaw = 0 in
the ego frame: `constant_velocity`, `constant_acceleration`), or along Batch.route_path, the centre line
of the route's lanes ahead (`route`, at constant velocity). The network then predicts only how the expert
departs from that rollout, which starts every plan at the ego's own speed (an untrained network with a
zero head drives on instead of stopping at the origin).

On the `route` prior the residual is in the path's own frame (`along_path`): the network's first output
moves the plan along the path (braking is a negative residual, and the plan stays on the path), the second
across it, the third turns the heading from the path's; on a straight path this is the x / y / yaw
residual of the straight priors.

`max_lateral_accel` > 0 makes the `route` prior slow for the path's bends: its speed is at most
sqrt(max_lateral_accel / |curvature|), reached by braking at BEND_DECEL ahead of the bend (never faster
than the ego's speed or the cruise speed).

`cruise_speed` > 0 lets the prior's speed ease up toward that speed at CRUISE_ACCEL (never down): from
standstill the straight constant-velocity rollout never moves, so the network had to learn all of a
start by itself.
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_PRIOR_ACCEL = 3.0
"""|m/s^2| the constant-acceleration prior uses at most: the history's fitted acceleration is noisy, and
8 s magnify it (64 m per m/s^2 of error)."""
CRUISE_ACCEL = 1.0
"""m/s^2 at which a prior below ModelConfig.cruise_speed speeds up toward it (a gentle start), and
back up to its speed after a bend it slowed for."""
BEND_DECEL = 1.5
"""m/s^2 at which the route prior slows down ahead of a bend (ModelConfig.max_lateral_accel)."""
CURVATURE_WINDOW = 5
"""Path points (1 m apart) the route prior's curvature is averaged over: lane joins leave small kinks."""


def distance_profile(ego_state: Tensor, horizon: int, dt: float, kind: str, cruise_speed: float = 0.0) -> Tensor:
    """ego_state [B, >= 2] (speed m/s, acceleration m/s^2, ...) -> distance travelled s [B, T] at steps
    dt..T*dt. kind: "constant_velocity" and "route" keep the speed; "constant_acceleration" changes it at
    the state's acceleration, clipped to MAX_PRIOR_ACCEL, and stops at 0 (no reversing). cruise_speed
    > 0: a speed below it rises toward it at CRUISE_ACCEL (constant velocity and route only)."""
    t = torch.arange(1, horizon + 1, dtype=ego_state.dtype, device=ego_state.device) * dt  # [T]
    speed = ego_state[:, :1].clamp(min=0.0)  # [B, 1]
    if kind == "constant_acceleration":
        accel = ego_state[:, 1:2].clamp(-MAX_PRIOR_ACCEL, MAX_PRIOR_ACCEL)
        braking = accel < 0
        t_stop = torch.where(braking, speed / (-accel).clamp(min=1e-9), torch.full_like(speed, float("inf")))
        te = torch.minimum(t[None, :], t_stop)  # time moved, [B, T]
        return speed * te + 0.5 * accel * te**2
    if kind not in ("constant_velocity", "route"):
        raise ValueError(f"unknown prior {kind!r}")
    if cruise_speed <= 0:
        return speed * t
    # Speed up at CRUISE_ACCEL until the cruise speed, then hold it; a faster ego keeps its speed.
    gap = (cruise_speed - speed).clamp(min=0.0)
    t_up = gap / CRUISE_ACCEL  # [B, 1]
    tu = torch.minimum(t[None, :], t_up)
    return speed * t + 0.5 * CRUISE_ACCEL * tu**2 + gap * (t[None, :] - tu)


def bend_limited_distance(
    ego_state: Tensor, path: Tensor, horizon: int, dt: float, max_lateral_accel: float, cruise_speed: float = 0.0
) -> Tensor:
    """Distance s [B, T] along path [B, R, 2] of a rollout that aims at the ego's speed (or cruise_speed
    where higher: reached at CRUISE_ACCEL) but keeps its lateral acceleration under max_lateral_accel
    in the path's bends, slowing down for them at BEND_DECEL. Past the path's end there are no bends."""
    seg = path[:, 1:] - path[:, :-1]  # [B, R-1, 2]
    length = seg.norm(dim=-1).clamp(min=1e-6)
    heading = torch.atan2(seg[..., 1], seg[..., 0])
    turn = torch.remainder(heading[:, 1:] - heading[:, :-1] + torch.pi, 2 * torch.pi) - torch.pi  # [B, R-2]
    kappa = turn / (0.5 * (length[:, 1:] + length[:, :-1]))  # at the interior points
    k = min(CURVATURE_WINDOW, kappa.shape[1])
    kappa = torch.nn.functional.avg_pool1d(kappa.abs().unsqueeze(1), k, stride=1, padding=k // 2,
                                           count_include_pad=False).squeeze(1)[:, : turn.shape[1]]
    cap2 = max_lateral_accel / kappa.clamp(min=1e-6)  # v^2 allowed at each interior point
    # Braking ahead of a bend: allowed v^2 at point i is min over points j >= i of cap_j + 2 b (s_j - s_i).
    arc = torch.cat([length.new_zeros(length.shape[0], 1), length.cumsum(dim=1)], dim=1)[:, 1:-1]  # [B, R-2]
    allowed = [cap2[:, -1]]
    for i in range(cap2.shape[1] - 2, -1, -1):
        allowed.append(torch.minimum(cap2[:, i], allowed[-1] + 2 * BEND_DECEL * (arc[:, i + 1] - arc[:, i])))
    allowed2 = torch.stack(allowed[::-1], dim=1)  # [B, R-2]
    speed = ego_state[:, 0].clamp(min=0.0)
    target = torch.maximum(speed, torch.full_like(speed, cruise_speed))
    s, v, out = torch.zeros_like(speed), speed, []
    for _ in range(horizon):
        ahead = torch.searchsorted(arc.contiguous(), s.unsqueeze(1).contiguous()).squeeze(1)  # next point
        inside = ahead < arc.shape[1]
        limit = torch.where(inside, allowed2.gather(1, ahead.clamp(max=arc.shape[1] - 1).unsqueeze(1)).squeeze(1).sqrt(),
                            torch.full_like(speed, float("inf")))
        v_next = torch.minimum(torch.minimum(v + CRUISE_ACCEL * dt, target.maximum(v)), limit)
        s = s + 0.5 * (v + v_next) * dt
        v = v_next
        out.append(s)
    return torch.stack(out, dim=1)


def path_at(path: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Points of polylines path [B, R >= 2, 2] at arc lengths s [B, T] (before the start and past the
    end: straight on along the first or last segment) -> (xy [B, T, 2], unit tangent [B, T, 2], yaw
    [B, T]). Piecewise linear in s, so differentiable in s (and in path)."""
    seg = path[:, 1:] - path[:, :-1]  # [B, R-1, 2]
    length = seg.norm(dim=-1).clamp(min=1e-6)
    tangent = seg / length.unsqueeze(-1)
    arc = torch.cat([length.new_zeros(length.shape[0], 1), length.cumsum(dim=1)], dim=1)  # [B, R]
    i = torch.searchsorted(arc[:, 1:-1].contiguous(), s.contiguous(), right=True)  # segment, [B, T]
    base = path.gather(1, i.unsqueeze(-1).expand(-1, -1, 2))
    direction = tangent.gather(1, i.unsqueeze(-1).expand(-1, -1, 2))
    xy = base + (s - arc.gather(1, i)).unsqueeze(-1) * direction
    return xy, direction, torch.atan2(direction[..., 1], direction[..., 0])


def along_path(path: Tensor, s: Tensor, residual: Tensor) -> Tensor:
    """The plan [B, T, 3] (x, y, yaw) of residual [B, T, 3] (along, across, heading) to the rollout at
    arc lengths s [B, T] along path [B, R, 2]: the point at s + along, moved `across` to the left of the
    path there, heading the path's plus `heading`."""
    xy, tangent, yaw = path_at(path, s + residual[..., 0])
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)
    return torch.cat([xy + residual[..., 1:2] * normal, (yaw + residual[..., 2]).unsqueeze(-1)], dim=-1)


def kinematic_prior(
    ego_state: Tensor, horizon: int, dt: float, kind: str, path: Tensor | None = None, cruise_speed: float = 0.0,
    max_lateral_accel: float = 0.0,
) -> Tensor:
    """ego_state [B, >= 2] (speed m/s, acceleration m/s^2, ...) -> rollout [B, T, 3] (x, y, yaw) at
    steps dt..T*dt. kind: "none" (zeros), "constant_velocity" / "constant_acceleration" (straight
    ahead, see `distance_profile`), or "route" (at constant velocity along path [B, R, 2], which it
    needs). The rollout is the plan of a zero residual (`apply_prior`)."""
    zero = ego_state.new_zeros(ego_state.shape[0], horizon, 3)
    return apply_prior(zero, ego_state, dt, kind, path, cruise_speed, max_lateral_accel)


def apply_prior(
    residual: Tensor, ego_state: Tensor, dt: float, kind: str, path: Tensor | None = None, cruise_speed: float = 0.0,
    max_lateral_accel: float = 0.0,
) -> Tensor:
    """The plan [B, T, 3] of the network's residual [B, T, 3] to the prior `kind` (see kinematic_prior):
    added in x / y / yaw to the straight priors, in the path's frame on `route` (`along_path`), whose
    speed slows for bends where max_lateral_accel > 0 (`bend_limited_distance`)."""
    if kind == "none":
        return residual
    if kind == "route":
        if path is None:
            raise ValueError("the route prior needs the route path [B, R, 2] (Batch.route_path)")
        path = path.to(residual.dtype)
        if max_lateral_accel > 0:
            s = bend_limited_distance(ego_state.to(residual.dtype), path, residual.shape[1], dt, max_lateral_accel,
                                      cruise_speed)
        else:
            s = distance_profile(ego_state, residual.shape[1], dt, kind, cruise_speed)
        return along_path(path, s, residual)
    s = distance_profile(ego_state, residual.shape[1], dt, kind, cruise_speed)
    straight = torch.stack([s, torch.zeros_like(s), torch.zeros_like(s)], dim=-1)
    return residual + straight
