"""Box-projected collision proximity: the ego's footprint as circles against every agent's oriented box.

Geometry
--------
The ego footprint at a planned CENTRE pose (x, y, yaw) is the rectangle `params.length` x `params.width`
centred on the pose. It is covered by K circles whose centres sit on the longitudinal axis at

    offset_i = -L/2 + (i + 1/2) * L/K,   i = 0 .. K-1   (m, along the heading)

Circle i must cover the slice of the footprint |s - offset_i| <= L/(2K), |lateral| <= W/2, a rectangle
whose farthest point from the centre is its corner, so the radius is

    r = sqrt((L / (2K))^2 + (W / 2)^2).

Because every footprint point p lies in some circle i, dist(p, box) >= sd(c_i, box) - |p - c_i|
>= sd(c_i, box) - r, so the circle clearance min_i(sd(c_i) - r) is a lower bound on the true
footprint-to-box distance (conservative: it reports contact slightly early).

Signed distance from a point to an oriented box with half sizes (a, b), in the box frame (lx, ly):
q = (|lx| - a, |ly| - b); outside (max(q) > 0) it is |relu(q)| (Euclidean distance to the box, the
corner distance off a corner); inside it is max(q) = -(distance to the nearest edge), so it is negative
inside and its gradient there is a unit vector pointing to the nearest edge, never zero. The gradient
of |lx| uses sign +1 at lx = 0, so a point on a box's axis still gets a gradient.

Penalty, per circle and (plan step, agent) pair, with clearance d = sd - r and margin m:
  'squared' : relu(m - d)^2        (smooth at the margin; the default)
  'linear'  : relu(m - d)          (constant push, also inside a box)
summed over the K circles, then reduced over the valid (plan step, agent) pairs:
  'mean' : sum / number of valid pairs in the batch (the default)
  'sum'  : sum / B (the per-sample sum, batch mean)

Evaluation (`strategy`): a circle clearance is at least (centre distance) - max|offset| - r - (box half
diagonal), so pairs farther apart than margin + max|offset| + r + half diagonal carry exactly zero
penalty and zero gradient. 'pairs' gathers only the pairs within that reach and evaluates them, which
makes the usual scene (most agents far away most of the time) cheap; 'dense' evaluates every
(circle, agent, step); 'auto' picks between them by the share of pairs within reach. Both run the
elementwise work in cache-sized chunks inside one autograd Function whose gradient in the circle
centres is computed during the forward pass; all strategies give the same value and gradient.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from boxplan.kinematics.params import VehicleParams

Penalty = Literal["squared", "linear"]
Reduction = Literal["mean", "sum"]
PENALTIES = ("squared", "linear")
REDUCTIONS = ("mean", "sum")


def ego_circles(params: VehicleParams, circles: int) -> tuple[list[float], float]:
    """Centre offsets along the heading (m, from the footprint centre) and the common radius (m).

    The K circles cover the `params.length` x `params.width` footprint (see the module docstring).
    """
    if circles < 1:
        raise ValueError(f"circles must be >= 1, got {circles}")
    length, width = params.length, params.width
    offsets = [-length / 2 + (i + 0.5) * length / circles for i in range(circles)]
    radius = math.hypot(length / (2 * circles), width / 2)
    return offsets, radius


def _signed_distance_and_slopes(
    lx: Tensor, ly: Tensor, hx: Tensor, hy: Tensor, slopes: bool
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """The signed distance and its partial derivatives in the point (lx, ly), in the box frame.

    All inputs broadcast to one shape S. Returns sd [S] and, when `slopes`, d sd/d lx and d sd/d ly
    [S]: outside the unit vector from the nearest box point, inside the unit axis toward the nearest
    edge (half of each of two axes on a tie); the sign of |lx| at lx = +0 is +1, so a point on a box
    axis keeps its gradient. Only arithmetic ops (boolean masks are slow on CPU): this runs on up to
    B*T*N*K points.
    """
    qx = lx.abs() - hx
    qy = ly.abs() - hy
    px, py = qx.clamp(min=0.0), qy.clamp(min=0.0)
    norm = torch.hypot(px, py)  # distance to the box outside, else 0
    # inside: max(qx, qy) = -(distance to the nearest edge); outside it is clamped away.
    sd = torch.maximum(qx, qy).clamp_(max=0.0).add_(norm)
    if not slopes:
        return sd, None, None
    inv = norm.clamp(min=torch.finfo(norm.dtype).tiny).reciprocal_()  # px * inv is 0 inside
    inside = norm.sign_().neg_().add_(1.0)  # 1 inside and on the boundary, 0 outside
    x_share = qx.sub_(qy).sign_().mul_(0.5).add_(0.5).mul_(inside)  # d max(qx, qy)/d qx inside
    gqx = px.mul_(inv).add_(x_share)  # d sd / d qx >= 0
    gqy = py.mul_(inv).add_(inside).sub_(x_share)
    return sd, torch.copysign(gqx, lx), torch.copysign(gqy, ly)


class _LocalBoxSignedDistance(torch.autograd.Function):
    """Signed distance of points given in a box's own frame, with an analytic backward.

    Inputs (broadcastable to one shape S): lx, ly the point in the box frame; hx, hy the half length
    and half width. Output [S]. Once differentiable (no double backward).
    """

    @staticmethod
    def forward(ctx, lx: Tensor, ly: Tensor, hx: Tensor, hy: Tensor) -> Tensor:  # type: ignore[override]
        shape = torch.broadcast_shapes(lx.shape, ly.shape, hx.shape, hy.shape)
        ctx.shapes = (lx.shape, ly.shape, hx.shape, hy.shape)
        sd, glx, gly = _signed_distance_and_slopes(
            lx.expand(shape), ly.expand(shape), hx, hy, slopes=any(ctx.needs_input_grad)
        )
        ctx.save_for_backward(glx, gly)
        return sd

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        glx, gly = ctx.saved_tensors
        needs, shapes = ctx.needs_input_grad, ctx.shapes
        # d sd / d hx = -d sd / d qx = -|d sd / d lx|.
        return (
            _sum_to(glx * grad, shapes[0]) if needs[0] else None,
            _sum_to(gly * grad, shapes[1]) if needs[1] else None,
            _sum_to(-glx.abs() * grad, shapes[2]) if needs[2] else None,
            _sum_to(-gly.abs() * grad, shapes[3]) if needs[3] else None,
        )


def _sum_to(x: Tensor, shape: torch.Size) -> Tensor:
    """Reduce a broadcast gradient back to an input's shape."""
    return x if x.shape == shape else x.sum_to_size(shape)


def local_box_signed_distance(lx: Tensor, ly: Tensor, half_length: Tensor, half_width: Tensor) -> Tensor:
    """Signed distance (m) of points (lx, ly) given in a box's frame to the box [-a, a] x [-b, b].

    All inputs broadcast to one shape S; returns [S]. Negative inside (minus the distance to the
    nearest edge), Euclidean distance outside.
    """
    return _LocalBoxSignedDistance.apply(lx, ly, half_length, half_width)


def point_box_signed_distance(points: Tensor, boxes: Tensor) -> Tensor:
    """Exact signed distance (m) from points to oriented boxes.

    points: [..., 2] (x, y); boxes: [..., 5] (centre x, centre y, yaw, length, width); the leading
    dims broadcast. Returns [...]: negative inside (minus the distance to the nearest edge), zero on
    the boundary, Euclidean distance outside. Differentiable in the points and the boxes.
    """
    if points.shape[-1] != 2:
        raise ValueError(f"points must have shape [..., 2] (x, y), got {tuple(points.shape)}")
    if boxes.shape[-1] != 5:
        raise ValueError(f"boxes must have shape [..., 5] (x, y, yaw, length, width), got {tuple(boxes.shape)}")
    dx = points[..., 0] - boxes[..., 0]
    dy = points[..., 1] - boxes[..., 1]
    cos, sin = torch.cos(boxes[..., 2]), torch.sin(boxes[..., 2])
    lx = cos * dx + sin * dy
    ly = cos * dy - sin * dx
    return local_box_signed_distance(lx, ly, 0.5 * boxes[..., 3], 0.5 * boxes[..., 4])


def _check_inputs(plan: Tensor, agents_future: Tensor, agents_future_mask: Tensor) -> None:
    if plan.ndim != 3 or plan.shape[-1] != 3:
        raise ValueError(f"plan must have shape [B, T, 3] (x, y, yaw), got {tuple(plan.shape)}")
    b, t, _ = plan.shape
    if agents_future.ndim != 4 or agents_future.shape[0] != b or agents_future.shape[2] != t \
            or agents_future.shape[3] != 5:
        raise ValueError(
            f"agents_future must have shape [B, N, T, 5] = [{b}, N, {t}, 5] to match plan, "
            f"got {tuple(agents_future.shape)}"
        )
    if tuple(agents_future_mask.shape) != tuple(agents_future.shape[:3]):
        raise ValueError(
            f"agents_future_mask must have shape [B, N, T] = {list(agents_future.shape[:3])}, "
            f"got {tuple(agents_future_mask.shape)}"
        )


CHUNK_ELEMENTS = 1 << 17
"""Elements per chunk in the collision penalty: small enough that a chunk's few dozen temporaries stay
in cache (about 3x faster than whole-batch ops on CPU), large enough to amortise the per-op overhead."""


class _CirclePenalty(torch.autograd.Function):
    """Sum of hinge penalties of circle centres against boxes, gradient in the centres computed eagerly.

    Inputs broadcast to one shape S: cx, cy circle centres (the only differentiable inputs); cos, sin
    the boxes' heading; ox, oy the box centres in their own frames (cos x + sin y, cos y - sin x);
    hx, hy the half sizes; weight 0/1 (or None) per element. reach = margin + radius, so
    hinge = relu(reach - sd). Work runs in chunks along `chunk_dim` of S.
    Returns (sum of weight * hinge^2 or weight * hinge, min over `circle_dim` of sd, which is
    non-differentiable). Memory: the chunk temporaries plus the gradient in cx, cy.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, cx: Tensor, cy: Tensor, cos: Tensor, sin: Tensor, ox: Tensor, oy: Tensor, hx: Tensor, hy: Tensor,
        weight: Tensor | None, reach: float, squared: bool, chunk_dim: int, circle_dim: int,
    ) -> tuple[Tensor, Tensor]:
        need = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        inputs = [cx, cy, cos, sin, ox, oy, hx, hy] + ([] if weight is None else [weight])
        shape = torch.broadcast_shapes(*(x.shape for x in inputs))
        size = shape[chunk_dim]
        step = max(1, CHUNK_ELEMENTS * size // max(1, math.prod(shape)))
        sd_min = cx.new_empty(shape[:circle_dim] + shape[circle_dim + 1:])
        min_chunk_dim = chunk_dim - int(circle_dim < chunk_dim)
        total = cx.new_zeros(())
        gcx = torch.zeros_like(cx) if need else None
        gcy = torch.zeros_like(cy) if need else None
        for start in range(0, size, step):
            n = min(step, size - start)

            def take(x: Tensor, start: int = start, n: int = n) -> Tensor:
                return x.narrow(chunk_dim, start, n) if x.shape[chunk_dim] == size else x

            c_x, c_y, c, s, o_x, o_y, h_x, h_y = (take(x) for x in inputs[:8])
            lx = (c_x * c).addcmul_(c_y, s).sub_(o_x)  # the centre in the box frame
            ly = (c_y * c).addcmul_(c_x, s, value=-1.0).sub_(o_y)
            sd, glx, gly = _signed_distance_and_slopes(lx, ly, h_x, h_y, slopes=need)
            sd_min.narrow(min_chunk_dim, start, n).copy_(sd.amin(dim=circle_dim))
            hinge = sd.neg_().add_(reach).clamp_(min=0.0)
            if weight is not None:
                hinge.mul_(take(weight))  # weights are 0/1, so weight * hinge^2 == (weight * hinge)^2
            total += (hinge * hinge).sum() if squared else hinge.sum()
            if not need:
                continue
            # d penalty / d sd, then the chain through (lx, ly) to the centre (cx, cy).
            slope = hinge.mul_(-2.0) if squared else hinge.sign_().neg_()
            glx.mul_(slope)
            gly.mul_(slope)
            take(gcx).add_(_sum_to((glx * c).addcmul_(gly, s, value=-1.0), c_x.shape))
            take(gcy).add_(_sum_to((glx * s).addcmul_(gly, c), c_y.shape))
        ctx.mark_non_differentiable(sd_min)
        ctx.save_for_backward(gcx, gcy)
        return total, sd_min

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_total: Tensor, grad_sd: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        gcx, gcy = ctx.saved_tensors
        nones = (None,) * 11
        if gcx is None:
            return (None, None) + nones
        return (gcx * grad_total, gcy * grad_total) + nones


def _circle_centres(plan: Tensor, offsets: list[float]) -> tuple[Tensor, Tensor]:
    """Ego circle centres at every planned pose.  [B, T, 3] -> cx, cy [B, T, K]."""
    off = plan.new_tensor(offsets)
    yaw = plan[..., 2:3]
    return plan[..., 0:1] + off * torch.cos(yaw), plan[..., 1:2] + off * torch.sin(yaw)


def _box_terms(boxes: Tensor) -> list[Tensor]:
    """cos, sin, centre in its own frame (ox, oy), half length, half width of boxes [..., 5]."""
    x, y, yaw = boxes[..., 0], boxes[..., 1], boxes[..., 2]
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    return [cos, sin, cos * x + sin * y, cos * y - sin * x, 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]]


def _near_pairs(plan: Tensor, agents_future: Tensor, valid: Tensor, reach_extra: float) -> Tensor:
    """Flat indices into [B, N, T] of the valid pairs that can carry a penalty.  -> [C] int64.

    A circle clearance is at least |ego centre - box centre| - max|offset| - r - half diagonal (the
    circle centre is within max|offset| of the ego centre and a box lies within its half diagonal of
    its centre), so pairs farther apart than margin + max|offset| + r + half diagonal have zero
    penalty and zero gradient.
    """
    with torch.no_grad():
        # Squared centre distance and squared reach, [B, N, T], in place (this runs on every pair).
        dx = agents_future[..., 0] - plan[:, None, :, 0]
        dy = agents_future[..., 1] - plan[:, None, :, 1]
        dist2 = dx.mul_(dx).addcmul_(dy, dy)
        length, width = agents_future[..., 3], agents_future[..., 4]
        reach = (length * length).addcmul_(width, width).sqrt_().mul_(0.5)
        reach.add_(reach_extra + 1e-3)  # 1 mm of slack so rounding never drops a pair on the bound
        near = dist2 <= reach.mul_(reach)
        return torch.nonzero((near & valid).reshape(-1)).squeeze(1)


def _penalty_on_pairs(
    cx: Tensor, cy: Tensor, agents_future: Tensor, pairs: Tensor, reach: float, squared: bool
) -> tuple[Tensor, Tensor]:
    """Penalty over the selected pairs only.  cx, cy [B, T, K]; pairs [C] flat into [B, N, T].

    Returns (sum, min over circles of sd [C]). Pairs are the last (contiguous) axis so elementwise
    ops vectorise.
    """
    b, n, t, _ = agents_future.shape
    k = cx.shape[-1]
    step = (pairs // (n * t)) * t + pairs % t  # flat index into [B, T]
    cx_p = cx.reshape(b * t, k).t().index_select(1, step)  # [K, C]; backward scatters into [K, B*T]
    cy_p = cy.reshape(b * t, k).t().index_select(1, step)
    boxes = agents_future.reshape(b * n * t, 5).index_select(0, pairs).to(cx.dtype)  # [C, 5]
    terms = [v.contiguous()[None] for v in _box_terms(boxes)]  # each [1, C]
    return _CirclePenalty.apply(cx_p, cy_p, *terms, None, reach, squared, 1, 0)


def _penalty_dense(
    cx: Tensor, cy: Tensor, agents_future: Tensor, valid: Tensor, reach: float, squared: bool
) -> tuple[Tensor, Tensor]:
    """Penalty over every (circle, agent, step) at once.  cx, cy [B, T, K]; agents [B, N, T, 5].

    Returns (sum, min over circles of sd [B, N, T]; meaningless where padded). Steps are the last
    axis of both operands (circles [B, K, 1, T], boxes [B, 1, N, T]) so elementwise ops vectorise.
    """
    weight = valid.to(cx.dtype)  # [B, N, T]
    # Padded slots may hold anything: zero them by the 0/1 weight (no boolean indexing, slow on CPU);
    # NaN or inf there leave NaN behind, which one sum detects and the rare slow path removes.
    boxes = agents_future.to(cx.dtype) * weight[..., None]
    if not torch.isfinite(boxes.sum()):
        boxes = torch.nan_to_num(boxes, nan=0.0, posinf=0.0, neginf=0.0)
    terms = [v.contiguous()[:, None] for v in _box_terms(boxes)]  # each [B, 1, N, T]
    cx_k = cx.transpose(1, 2).contiguous()[:, :, None]  # [B, K, 1, T]
    cy_k = cy.transpose(1, 2).contiguous()[:, :, None]
    return _CirclePenalty.apply(cx_k, cy_k, *terms, weight[:, None], reach, squared, 0, 1)


Strategy = Literal["auto", "pairs", "dense"]
STRATEGIES = ("auto", "pairs", "dense")
DENSE_SHARE = 0.6
"""'auto' evaluates densely when more than this share of all (agent, step) slots is near the ego
(measured on CPU: gathering pairs costs about 1.3x the dense work per pair, plus the screen)."""


def collision_loss(
    plan: Tensor,
    agents_future: Tensor,
    agents_future_mask: Tensor,
    params: VehicleParams | None = None,
    circles: int = 3,
    margin: float = 1.0,
    penalty: Penalty = "squared",
    reduction: Reduction = "mean",
    strategy: Strategy = "auto",
) -> tuple[Tensor, dict[str, Tensor]]:
    """Hinge penalty on the clearance between the ego's footprint circles and every agent's box.

    plan: [B, T, 3] ego CENTRE poses (x, y, yaw) in the ego frame at t0, steps dt..T*dt.
    agents_future: [B, N, T, 5] (x, y, yaw, length, width) of each agent at the same steps.
    agents_future_mask: [B, N, T] bool, True where the agent's box is known (padded slots may hold
    anything, NaN included: they never reach the value or the gradient).
    params: ego length and width; circles: K; margin (m): clearance below which the penalty starts;
    penalty / reduction: see the module docstring.
    strategy: 'pairs' screens out the pairs that provably carry no penalty and evaluates the rest,
    'dense' evaluates every (agent, step, circle), 'auto' picks 'dense' when more than DENSE_SHARE of
    the slots survive the screen. All three give the same value and gradient.
    Returns (value scalar, parts) with parts (detached)
      min_clearance: min(smallest circle clearance sd - r over valid pairs, margin) in m (equal to
        the margin when nothing is within it, or when there is no valid pair),
      active_fraction: share of valid pairs with some circle clearance below the margin,
      overlap_fraction: share of valid pairs with some circle clearance below zero.
    Memory: [B, N, T]-sized screen and masks, chunk temporaries of CHUNK_ELEMENTS, the gradient in
    the circle centres; no Python loop over T or N (only over cache-sized chunks).
    """
    params = params or VehicleParams()
    _check_inputs(plan, agents_future, agents_future_mask)
    for name, value, allowed in (("penalty", penalty, PENALTIES), ("reduction", reduction, REDUCTIONS),
                                 ("strategy", strategy, STRATEGIES)):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0 m, got {margin}")
    offsets, radius = ego_circles(params, circles)
    valid = agents_future_mask.bool()
    cx, cy = _circle_centres(plan, offsets)
    reach, squared = margin + radius, penalty == "squared"
    pairs = None
    if strategy != "dense":
        pairs = _near_pairs(plan.detach(), agents_future.detach(), valid, reach + max(abs(o) for o in offsets))
        if strategy == "auto" and pairs.numel() > DENSE_SHARE * valid.numel():
            pairs = None
    if pairs is None:
        total, sd_min = _penalty_dense(cx, cy, agents_future, valid, reach, squared)
        clearance = sd_min - radius  # [B, N, T]
        clearance = torch.where(valid, clearance, clearance.new_tensor(math.inf))
    else:
        total, sd_min = _penalty_on_pairs(cx, cy, agents_future, pairs, reach, squared)
        clearance = sd_min - radius  # [C]; every screened-out pair has clearance >= margin
    count = valid.sum()
    value = total / count.clamp(min=1) if reduction == "mean" else total / plan.shape[0]
    return value, _collision_parts(clearance.detach(), count, margin)


@torch.no_grad()
def _collision_parts(clearance: Tensor, count: Tensor, margin: float) -> dict[str, Tensor]:
    """Logging numbers from circle clearances (+inf where not a valid pair) and the valid count."""
    n = count.clamp(min=1).to(clearance.dtype)
    capped = clearance.clamp(max=margin)
    return {
        "min_clearance": capped.min() if capped.numel() else clearance.new_tensor(margin),
        "active_fraction": (clearance < margin).sum().to(clearance.dtype) / n,
        "overlap_fraction": (clearance < 0).sum().to(clearance.dtype) / n,
    }


def circle_clearance(
    plan: Tensor,
    agents_future: Tensor,
    agents_future_mask: Tensor,
    params: VehicleParams | None = None,
    circles: int = 3,
) -> Tensor:
    """Exact circle clearance min_k(sd(c_k, box) - r) for every (agent, plan step), +inf where masked.

    plan [B, T, 3], agents_future [B, N, T, 5], agents_future_mask [B, N, T] -> [B, N, T] (m), a lower
    bound on the footprint-to-box distance (negative: overlap). Differentiable in the plan.
    """
    params = params or VehicleParams()
    _check_inputs(plan, agents_future, agents_future_mask)
    offsets, radius = ego_circles(params, circles)
    valid = agents_future_mask.bool()
    cx, cy = _circle_centres(plan, offsets)  # [B, T, K]
    centres = torch.stack((cx, cy), dim=-1)[:, None]  # [B, 1, T, K, 2]
    boxes = torch.where(valid[..., None], agents_future.to(plan.dtype), plan.new_tensor([0, 0, 0, 1.0, 1.0]))
    sd = point_box_signed_distance(centres, boxes[..., None, :])  # [B, N, T, K]
    return torch.where(valid, sd.amin(dim=-1) - radius, plan.new_tensor(math.inf))
