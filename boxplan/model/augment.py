"""Training-time batch augmentation against the copycat shortcut and for more of little data.

Each returns a new Batch and leaves its input as it was:

- `mirror`: y -> -y of every input and of the target (headings, lateral velocities, yaw rate and
  curvature change sign), for the chosen samples. Left- and right-hand traffic both occur in the
  logs, so the mirrored drive is a plausible one. Image boxes mirror too: the default rig and mosaic
  are left-right symmetric (each left camera is the mirror image of its right twin and sits in the
  mirrored cell), so the mirrored world's mosaic is the horizontal flip of the mosaic, x_tl -> W - x_tl
  - w (tests/perception/test_mirror_symmetry.py projects a mirrored world to check it).
- `perturb_start` (ChauffeurNet): the ego, with its whole past, is put beside its logged pose at t0
  (a lateral offset and a heading error); the world and the logged future are re-expressed in the
  displaced ego's frame, and the target becomes a smooth recovery from the displaced start back onto
  the logged path. The logged future alone would teach the network to continue its own past motion.
  The route path moves with the world (it then starts where the logged ego stood).
- `drop_history` (ChauffeurNet, PlanTF): the ego's past steps are hidden, only its state at t0 is
  kept, so the plan cannot be an extrapolation of the past.

`perturb_start` needs `bev` agents (a displaced ego's cameras would see other boxes, not moved ones).
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from boxplan.scene.batch import Batch


def mirror(batch: Batch, chosen: Tensor, agent_repr: str) -> Batch:
    """Mirror the samples where chosen [B] bool is set (y -> -y); mirroring twice gives the batch back.
    agent_repr: how Batch.agents [B, N, H, Fa] reads: `bev` or `image_boxes` (flipped in the mosaic)."""
    sign = 1.0 - 2.0 * chosen.to(batch.ego_history.dtype)  # [B]: -1 mirrors

    def flip(x: Tensor, columns: tuple[int, ...]) -> Tensor:
        s = torch.ones(x.shape[-1], dtype=x.dtype, device=x.device)
        s[list(columns)] = -1.0
        shape = (len(sign),) + (1,) * (x.dim() - 1)
        factor = torch.where(sign.view(shape) < 0, s, torch.ones_like(s))
        return x * factor

    return replace(
        batch,
        ego_history=flip(batch.ego_history, (1, 3, 5)),  # y, sin yaw, vy
        ego_state=flip(batch.ego_state, (2, 3)),  # yaw rate, curvature
        agents=flip(batch.agents, (1, 3, 5)) if agent_repr == "bev" else flip_boxes(batch.agents, batch.agents_mask, chosen),
        agents_future=flip(batch.agents_future, (1, 2)),  # y, yaw
        map_points=flip(batch.map_points, (1, 3)),  # y, tangent dy
        target=flip(batch.target, (1, 2)),
        route_path=flip(batch.route_path, (1,)),
    )


def flip_boxes(boxes: Tensor, mask: Tensor, chosen: Tensor) -> Tensor:
    """Mosaic boxes [B, N, H, 5] (class, x_tl, y_tl, w, h) flipped left-right (x_tl -> W - x_tl - w, W the
    default mosaic's width) where mask [B, N, H] and chosen [B] are set; padding stays zero."""
    from boxplan.perception.mosaic import default_mosaic

    width = float(default_mosaic().size[0])
    on = mask & chosen.view(-1, 1, 1)
    x = torch.where(on, width - boxes[..., 1] - boxes[..., 3], boxes[..., 1])
    return torch.cat([boxes[..., :1], x.unsqueeze(-1), boxes[..., 2:]], dim=-1)


def _smoothstep(x: Tensor) -> Tensor:
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def perturb_start(batch: Batch, offset: Tensor, yaw: Tensor, recovery_s: float, dt: float) -> Batch:
    """Displace each sample's ego by `offset` [B] metres to its left and turn it by `yaw` [B] rad.

    Every world element (agents, their futures, the map) moves into the displaced ego's frame; the ego
    history keeps its own frame (the past moved with the ego). The target is the logged future in the
    new frame plus a correction that starts at the displacement and fades out by `recovery_s` seconds
    (a smoothstep): position and heading at the first step start from the displaced ego, and the plan
    rejoins the logged path. Zero offset and yaw give the batch back.
    """
    c, s = torch.cos(yaw), torch.sin(yaw)  # [B]

    def rotate(x: Tensor, y: Tensor, shape: tuple[int, ...]) -> tuple[Tensor, Tensor]:
        cc, ss = c.view(shape), s.view(shape)
        return cc * x + ss * y, -ss * x + cc * y  # R(-yaw) [x, y]

    def points(x: Tensor, y: Tensor, shape: tuple[int, ...]) -> tuple[Tensor, Tensor]:
        return rotate(x, y - offset.view(shape), shape)

    def bev(a: Tensor, mask: Tensor) -> Tensor:
        shape = (len(c),) + (1,) * (a.dim() - 2)
        x, y = points(a[..., 0], a[..., 1], shape)
        cy, sy = rotate(a[..., 2], a[..., 3], shape)
        vx, vy = rotate(a[..., 4], a[..., 5], shape)
        out = torch.cat([torch.stack([x, y, cy, sy, vx, vy], dim=-1), a[..., 6:]], dim=-1)
        return torch.where(mask.unsqueeze(-1), out, a)

    def poses(a: Tensor, mask: Tensor) -> Tensor:
        shape = (len(c),) + (1,) * (a.dim() - 2)
        x, y = points(a[..., 0], a[..., 1], shape)
        heading = a[..., 2] - yaw.view(shape)
        out = torch.cat([torch.stack([x, y, heading], dim=-1), a[..., 3:]], dim=-1)
        return torch.where(mask.unsqueeze(-1), out, a)

    m = batch.map_points
    shape = (len(c), 1, 1)
    mx, my = points(m[..., 0], m[..., 1], shape)
    tx, ty = rotate(m[..., 2], m[..., 3], shape)
    map_points = torch.where(batch.map_mask.unsqueeze(-1), torch.cat([torch.stack([mx, my, tx, ty], -1), m[..., 4:]], -1), m)

    rx, ry = points(batch.route_path[..., 0], batch.route_path[..., 1], (len(c), 1))
    target = poses(batch.target, batch.target_mask)
    # Where the logged ego stood at t0, seen from the displaced one: the correction starts there.
    start_x, start_y = points(torch.zeros_like(offset), torch.zeros_like(offset), (len(c),))
    t = torch.arange(1, target.shape[1] + 1, dtype=target.dtype, device=target.device) * dt
    fade = 1.0 - _smoothstep(t / recovery_s)  # [T]
    correction = torch.stack([-start_x[:, None] * fade, -start_y[:, None] * fade, yaw[:, None] * fade], dim=-1)
    target = torch.where(batch.target_mask.unsqueeze(-1), target + correction, target)
    return replace(
        batch,
        agents=bev(batch.agents, batch.agents_mask),
        agents_future=poses(batch.agents_future, batch.agents_future_mask),
        map_points=map_points,
        target=target,
        route_path=torch.stack([rx, ry], dim=-1),
    )


def drop_history(batch: Batch, chosen: Tensor) -> Batch:
    """Hide the ego's past steps (all but t0, the last) where chosen [B] bool is set."""
    keep = torch.ones_like(batch.ego_history_mask)
    keep[:, :-1] = ~chosen.unsqueeze(1)
    mask = batch.ego_history_mask & keep
    return replace(batch, ego_history=torch.where(mask.unsqueeze(-1), batch.ego_history, 0.0), ego_history_mask=mask)


def augment(
    batch: Batch,
    generator: torch.Generator,
    mirror_p: float = 0.0,
    perturb_p: float = 0.0,
    perturb_offset: float = 1.0,
    perturb_yaw: float = 0.1,
    recovery_s: float = 3.0,
    history_dropout: float = 0.0,
    dt: float = 0.1,
    agent_repr: str = "image_boxes",
) -> Batch:
    """All three, each drawn per sample from `generator`: mirrored with probability mirror_p, displaced
    with probability perturb_p (offset uniform in +-perturb_offset m, heading in +-perturb_yaw rad),
    history hidden with probability history_dropout. agent_repr: see `mirror`; `perturb_p` needs `bev`."""
    if perturb_p > 0 and agent_repr != "bev":
        raise ValueError("start perturbation moves ego-frame geometry: it needs `bev` agents")
    b = len(batch)

    def draw() -> Tensor:
        return torch.rand(b, generator=generator)

    if mirror_p > 0:
        batch = mirror(batch, draw() < mirror_p, agent_repr)
    if perturb_p > 0:
        on = (draw() < perturb_p).to(batch.target.dtype)
        offset = (2.0 * draw() - 1.0) * perturb_offset * on
        yaw = (2.0 * draw() - 1.0) * perturb_yaw * on
        batch = perturb_start(batch, offset.to(batch.target.dtype), yaw.to(batch.target.dtype), recovery_s, dt)
    if history_dropout > 0:
        batch = drop_history(batch, draw() < history_dropout)
    return batch
