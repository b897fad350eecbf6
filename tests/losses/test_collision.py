"""Collision proximity: point-to-box signed distance, circle cover, penalty, masks, gradients."""

from __future__ import annotations

import math

import pytest
import shapely
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import boxplan.losses.collision as collision_module
from boxplan.kinematics.params import VehicleParams
from boxplan.losses.collision import (
    circle_clearance,
    collision_loss,
    ego_circles,
    local_box_signed_distance,
    point_box_signed_distance,
)

# A 2 m x 2 m ego covered by one circle of radius sqrt(2) centred on the pose: easy hand arithmetic.
SQUARE_EGO = VehicleParams(width=2.0, front_length=1.5, rear_length=0.5, rear_axle_to_center=0.5)
BOX_4X2 = (0.0, 0.0, 0.0, 4.0, 2.0)


def sd(point: tuple[float, float], box: tuple[float, ...]) -> float:
    p = torch.tensor(point, dtype=torch.float64)
    b = torch.tensor(box, dtype=torch.float64)
    return float(point_box_signed_distance(p, b))


@pytest.mark.parametrize(
    ("point", "box", "expected"),
    [
        ((3.0, 0.0), BOX_4X2, 1.0),  # 3 m ahead of a box whose front edge is at x = 2
        ((0.0, 0.0), BOX_4X2, -1.0),  # the centre: half the width to the long edges
        ((5.0, 5.0), BOX_4X2, 5.0),  # off the corner (2, 1): hypot(3, 4)
        ((-5.0, -5.0), BOX_4X2, 5.0),  # off the opposite corner
        ((2.0, 0.5), BOX_4X2, 0.0),  # on the front edge
        ((1.5, 0.2), BOX_4X2, -0.5),  # inside, nearer the front edge (0.5) than the side (0.8)
        ((0.0, -4.0), BOX_4X2, 3.0),  # beside the box
        ((1.0, 7.0), (1.0, 2.0, math.pi / 2, 4.0, 2.0), 3.0),  # rotated: long axis along y, top at y = 4
        ((4.0, 2.0), (1.0, 2.0, math.pi / 2, 4.0, 2.0), 2.0),  # rotated: side at x = 2
        ((1.0, 2.0), (1.0, 2.0, math.pi / 2, 4.0, 2.0), -1.0),
        ((5 / math.sqrt(2), 5 / math.sqrt(2)), (0.0, 0.0, math.pi / 4, 4.0, 2.0), 3.0),  # 45 deg, on its axis
        ((-3.0, 0.0), (0.0, 0.0, math.pi, 4.0, 2.0), 1.0),  # facing -x is the same box
    ],
)
def test_signed_distance_known_values(point, box, expected):
    assert sd(point, box) == pytest.approx(expected, abs=1e-12)


def test_signed_distance_broadcasts_points_against_boxes():
    points = torch.tensor([[3.0, 0.0], [0.0, 0.0], [5.0, 5.0]], dtype=torch.float64)[:, None, :]  # [3, 1, 2]
    boxes = torch.tensor([BOX_4X2, (0.0, 0.0, math.pi / 2, 4.0, 2.0)], dtype=torch.float64)  # [2, 5]
    got = point_box_signed_distance(points, boxes)
    expected = torch.tensor([[1.0, 2.0], [-1.0, -1.0], [5.0, math.hypot(4, 3)]], dtype=torch.float64)
    torch.testing.assert_close(got, expected)


def test_local_signed_distance_broadcasts_and_reduces_gradients():
    lx = torch.tensor([[0.0], [3.0], [-5.0]], dtype=torch.float64, requires_grad=True)  # [3, 1]
    ly = torch.tensor([[0.0, 4.0]], dtype=torch.float64, requires_grad=True)  # [1, 2]
    half = torch.tensor([2.0, 1.0], dtype=torch.float64, requires_grad=True)
    got = local_box_signed_distance(lx, ly, half[0], half[1])  # [3, 2]
    expected = torch.tensor([[-1.0, 3.0], [1.0, math.hypot(1, 3)], [3.0, math.hypot(3, 3)]], dtype=torch.float64)
    torch.testing.assert_close(got, expected)
    assert torch.autograd.gradcheck(
        local_box_signed_distance, (lx + 0.1, ly + 0.2, half[0], half[1]), eps=1e-6, atol=1e-7
    )


@settings(max_examples=60, deadline=None)
@given(
    px=st.floats(-8, 8),
    py=st.floats(-8, 8),
    cx=st.floats(-3, 3),
    cy=st.floats(-3, 3),
    yaw=st.floats(-math.pi, math.pi),
    length=st.floats(0.5, 6),
    width=st.floats(0.5, 3),
)
def test_signed_distance_matches_shapely(px, py, cx, cy, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(cx + c * u - s * v, cy + s * u + c * v) for u, v in
               [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2)]]
    poly = shapely.Polygon(corners)
    point = shapely.Point(px, py)
    to_boundary = poly.exterior.distance(point)
    expected = -to_boundary if poly.contains(point) else to_boundary
    assert sd((px, py), (cx, cy, yaw, length, width)) == pytest.approx(expected, abs=1e-9)


def test_gradient_inside_box_is_unit_and_points_to_nearest_edge():
    box = torch.tensor(BOX_4X2, dtype=torch.float64)
    for point, direction in [((0.0, 0.0), (0.0, 1.0)), ((1.5, 0.2), (1.0, 0.0)), ((0.3, -0.4), (0.0, -1.0))]:
        p = torch.tensor(point, dtype=torch.float64, requires_grad=True)
        point_box_signed_distance(p, box).backward()
        # sd grows fastest toward the nearest edge; at the centre the +1 sign convention picks +y.
        torch.testing.assert_close(p.grad, torch.tensor(direction, dtype=torch.float64))


def test_gradcheck_signed_distance_points_and_boxes():
    torch.manual_seed(0)
    # Points clear of the kinks (the edges' extensions and the inside diagonals): outside ahead,
    # beside, off a corner, and inside near a long edge and near a short edge.
    points = torch.tensor(
        [[3.0, 0.3], [0.4, -2.5], [3.1, 2.2], [0.3, 0.6], [1.7, -0.1], [-1.8, 0.2]], dtype=torch.float64
    )
    boxes = torch.tensor([[0.05, -0.02, 0.03, 4.0, 2.0]], dtype=torch.float64).expand(6, 5).clone()
    points.requires_grad_(True)
    boxes.requires_grad_(True)
    assert torch.autograd.gradcheck(point_box_signed_distance, (points, boxes), eps=1e-6, atol=1e-7)
    assert (point_box_signed_distance(points, boxes)[3:] < 0).all()  # the inside cases really are inside


@pytest.mark.parametrize("circles", [1, 2, 3, 5])
def test_circles_cover_the_footprint(circles):
    params = VehicleParams()
    offsets, radius = ego_circles(params, circles)
    assert radius == pytest.approx(math.hypot(params.length / (2 * circles), params.width / 2))
    u = torch.linspace(-params.length / 2, params.length / 2, 101, dtype=torch.float64)
    v = torch.linspace(-params.width / 2, params.width / 2, 41, dtype=torch.float64)
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    off = torch.tensor(offsets, dtype=torch.float64)
    dist = torch.hypot(uu[..., None] - off, vv[..., None]).amin(dim=-1)
    assert float(dist.max()) <= radius + 1e-12
    # And the radius is tight: the slice corners sit exactly on their circle.
    assert float(dist.max()) == pytest.approx(radius, abs=1e-9)


def one_pair(agent_box, pose=(0.0, 0.0, 0.0), dtype=torch.float64):
    plan = torch.tensor([[pose]], dtype=dtype)  # [1, 1, 3]
    agents = torch.tensor(agent_box, dtype=dtype).reshape(1, 1, 1, 5)
    return plan, agents, torch.ones(1, 1, 1, dtype=torch.bool)


def test_collision_known_penalty_for_one_pair():
    # Agent 4x2 at x = 5: its rear edge is 3 m from the ego centre; clearance 3 - sqrt(2); margin 2.
    plan, agents, mask = one_pair((5.0, 0.0, 0.0, 4.0, 2.0))
    gap = 2.0 - (3.0 - math.sqrt(2.0))
    value, parts = collision_loss(plan, agents, mask, SQUARE_EGO, circles=1, margin=2.0)
    assert float(value) == pytest.approx(gap**2)
    assert float(parts["min_clearance"]) == pytest.approx(3.0 - math.sqrt(2.0))
    assert float(parts["active_fraction"]) == 1.0 and float(parts["overlap_fraction"]) == 0.0
    linear, _ = collision_loss(plan, agents, mask, SQUARE_EGO, circles=1, margin=2.0, penalty="linear")
    assert float(linear) == pytest.approx(gap)


def test_collision_three_circles_known_penalty():
    # Default ego, agent dead ahead: only the front circle (offset L/3) is within a 1 m margin.
    params = VehicleParams()
    offsets, radius = ego_circles(params, 3)
    rear_edge = 4.0
    plan, agents, mask = one_pair((rear_edge + 2.25, 0.0, 0.0, 4.5, 2.0))
    clearance = rear_edge - offsets[2] - radius
    assert 0 < clearance < 1.0 and rear_edge - offsets[1] - radius > 1.0
    value, parts = collision_loss(plan, agents, mask, params, circles=3, margin=1.0)
    assert float(value) == pytest.approx((1.0 - clearance) ** 2)
    assert float(parts["min_clearance"]) == pytest.approx(clearance)


def test_overlap_gives_positive_penalty_and_far_agents_give_zero():
    plan = torch.zeros(1, 2, 3, dtype=torch.float64)
    agents = torch.tensor([[[[0.5, 0.3, 0.4, 4.5, 2.0]] * 2, [[80.0, 40.0, 0.0, 4.5, 2.0]] * 2]], dtype=torch.float64)
    mask = torch.ones(1, 2, 2, dtype=torch.bool)
    plan.requires_grad_(True)
    value, parts = collision_loss(plan, agents, mask, margin=1.0)
    assert float(value.detach()) > 0
    assert float(parts["overlap_fraction"]) == 0.5 and float(parts["min_clearance"]) < 0
    far_only, far_parts = collision_loss(plan, agents[:, 1:], mask[:, 1:], margin=1.0)
    assert float(far_only.detach()) == 0.0 and float(far_parts["min_clearance"]) == 1.0  # saturates at the margin
    far_only.backward()
    assert torch.equal(plan.grad, torch.zeros_like(plan))


def test_masked_agents_are_ignored_even_when_nan():
    plan = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    near = [[3.0, 1.0, 0.0, 4.0, 2.0]] * 2
    agents = torch.tensor([[near, [[0.0, 0.0, 0.0, 4.0, 2.0]] * 2]], dtype=torch.float64)
    agents[0, 1] = math.nan  # a padded slot holding garbage
    mask = torch.tensor([[[True, True], [False, False]]])
    value, parts = collision_loss(plan, agents, mask)
    (grad,) = torch.autograd.grad(value, plan)
    alone, _ = collision_loss(plan, agents[:, :1], mask[:, :1])
    (grad_alone,) = torch.autograd.grad(alone, plan)
    assert float(value.detach()) > 0 and torch.isfinite(grad).all()
    torch.testing.assert_close(value, alone)
    torch.testing.assert_close(grad, grad_alone)
    # One masked step of the near agent is ignored too: it only counts the remaining valid pair.
    mask[0, 0, 1] = False
    one, _ = collision_loss(plan, agents, mask)
    first, _ = collision_loss(plan[:, :1], agents[:, :, :1], mask[:, :, :1])
    torch.testing.assert_close(one, first)


def random_scene(seed: int, b: int = 3, t: int = 6, n: int = 5, spread: float = 8.0):
    g = torch.Generator().manual_seed(seed)
    plan = torch.randn(b, t, 3, generator=g, dtype=torch.float64) * torch.tensor([spread / 2, 2.0, 0.5])
    agents = torch.empty(b, n, t, 5, dtype=torch.float64)
    agents[..., :2] = (torch.rand(b, n, t, 2, generator=g, dtype=torch.float64) - 0.5) * 2 * spread
    agents[..., 2] = (torch.rand(b, n, t, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    agents[..., 3] = 3.0 + 2.0 * torch.rand(b, n, t, generator=g, dtype=torch.float64)
    agents[..., 4] = 1.6 + 0.6 * torch.rand(b, n, t, generator=g, dtype=torch.float64)
    mask = torch.rand(b, n, t, generator=g) > 0.25
    return plan, agents, mask


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("penalty", "reduction"), [("squared", "mean"), ("linear", "sum")])
def test_strategies_give_the_same_value_gradient_and_parts(seed, penalty, reduction):
    plan, agents, mask = random_scene(seed, spread=25.0)
    agents[~mask] = math.nan  # padded slots hold garbage
    results = {}
    for strategy in ("pairs", "dense", "auto"):
        p = plan.clone().requires_grad_(True)
        value, parts = collision_loss(
            p, agents, mask, margin=1.5, penalty=penalty, reduction=reduction, strategy=strategy
        )
        (grad,) = torch.autograd.grad(value, p)
        results[strategy] = (value.detach(), grad, parts)
    v, g, parts = results["dense"]
    assert float(v) > 0 and torch.isfinite(g).all()  # the scene has close pairs
    for strategy in ("pairs", "auto"):
        v2, g2, parts2 = results[strategy]
        torch.testing.assert_close(v2, v)
        torch.testing.assert_close(g2, g)
        for key in parts:
            torch.testing.assert_close(parts2[key], parts[key])


@pytest.mark.parametrize("strategy", ["pairs", "dense"])
def test_chunking_does_not_change_the_result(strategy, monkeypatch):
    plan, agents, mask = random_scene(5, spread=6.0)
    outputs = []
    for chunk in (collision_module.CHUNK_ELEMENTS, 7):  # 7 elements: many ragged chunks
        monkeypatch.setattr(collision_module, "CHUNK_ELEMENTS", chunk)
        p = plan.clone().requires_grad_(True)
        value, parts = collision_loss(p, agents, mask, margin=1.0, strategy=strategy)
        outputs.append((value.detach(), torch.autograd.grad(value, p)[0], parts["min_clearance"]))
    for a, b in zip(*outputs):
        torch.testing.assert_close(a, b)


def test_reductions_known_normalisers():
    plan, agents, mask = random_scene(3)
    total_sum, _ = collision_loss(plan, agents, mask, margin=2.0, reduction="sum")
    mean, _ = collision_loss(plan, agents, mask, margin=2.0, reduction="mean")
    b = plan.shape[0]
    torch.testing.assert_close(total_sum * b, mean * mask.sum())


def test_gradcheck_collision_loss_with_circles_inside_boxes():
    plan, agents, mask = random_scene(4, b=2, t=4, n=3, spread=3.0)
    clearance = circle_clearance(plan, agents, mask)
    _, radius = ego_circles(VehicleParams(), 3)
    assert (clearance[mask] < -radius).any()  # sd < 0: some circle centres are inside boxes
    plan.requires_grad_(True)
    for strategy in ("pairs", "dense"):
        for penalty in ("squared", "linear"):

            def loss(p: torch.Tensor, strategy=strategy, penalty=penalty) -> torch.Tensor:
                return collision_loss(p, agents, mask, margin=1.0, penalty=penalty, strategy=strategy)[0]

            assert torch.autograd.gradcheck(loss, (plan,), eps=1e-6, atol=1e-6)


def test_gradient_steps_raise_clearance():
    # The ego drives along y = 0 past a parked car whose box reaches y = -0.2: the circles overlap it.
    steps = 30
    t = torch.arange(1, steps + 1, dtype=torch.float64) * 0.1
    plan = torch.stack((8.0 * t, torch.zeros_like(t), torch.zeros_like(t)), dim=-1)[None].requires_grad_(True)
    agents = torch.tensor([12.0, 0.8, 0.0, 4.5, 2.0], dtype=torch.float64).expand(1, 1, steps, 5).clone()
    mask = torch.ones(1, 1, steps, dtype=torch.bool)
    before = float(circle_clearance(plan.detach(), agents, mask).min())
    assert before < 0
    optimizer = torch.optim.SGD([plan], lr=0.5)
    for _ in range(15):
        optimizer.zero_grad()
        value, _ = collision_loss(plan, agents, mask, margin=1.0, reduction="sum")
        value.backward()
        optimizer.step()
    after = float(circle_clearance(plan.detach(), agents, mask).min())
    assert after > before + 0.5
    assert float(plan[0, :, 1].detach().min()) < -0.3  # it moved away from the car, to the right


def test_circle_clearance_known_value_and_inf_where_masked():
    plan, agents, mask = one_pair((5.0, 0.0, 0.0, 4.0, 2.0))
    agents = torch.cat((agents, agents), dim=1)
    mask = torch.tensor([[[True], [False]]])
    got = circle_clearance(plan, agents, mask, SQUARE_EGO, circles=1)
    assert float(got[0, 0, 0]) == pytest.approx(3.0 - math.sqrt(2.0))
    assert math.isinf(float(got[0, 1, 0]))


def test_bad_shapes_name_the_field():
    plan = torch.zeros(2, 4, 3)
    with pytest.raises(ValueError, match="agents_future must"):
        collision_loss(plan, torch.zeros(2, 3, 5, 5), torch.ones(2, 3, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="agents_future_mask"):
        collision_loss(plan, torch.zeros(2, 3, 4, 5), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="plan must"):
        collision_loss(torch.zeros(2, 4, 2), torch.zeros(2, 3, 4, 5), torch.ones(2, 3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="penalty"):
        collision_loss(plan, torch.zeros(2, 3, 4, 5), torch.ones(2, 3, 4, dtype=torch.bool), penalty="cubic")
