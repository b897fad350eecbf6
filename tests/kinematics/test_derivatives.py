"""Trajectory derivatives: hand-worked answers, invariances, gradients, numpy/torch agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from boxplan.kinematics import (
    Derivatives,
    VehicleParams,
    center_from_rear_axle,
    rear_axle_from_center,
    trajectory_derivatives,
    wrap_angle,
)

DT = 0.1
L = VehicleParams().wheelbase


def straight(v: float, heading: float, t: np.ndarray, a: float = 0.0, x0=(3.0, -2.0)) -> np.ndarray:
    s = v * t + 0.5 * a * t**2
    return np.stack(
        [x0[0] + s * math.cos(heading), x0[1] + s * math.sin(heading), np.full_like(t, heading)], axis=-1
    )


def circle(radius: float, v: float, t: np.ndarray, left: bool = True, yaw0: float = 0.0) -> np.ndarray:
    """Driving a circle of `radius` at speed `v`, starting at the origin heading `yaw0`."""
    sign = 1.0 if left else -1.0
    yaw = yaw0 + sign * v / radius * t
    # centre to the left (or right) of the start
    cx, cy = -sign * radius * math.sin(yaw0), sign * radius * math.cos(yaw0)
    x = cx + sign * radius * np.sin(yaw)
    y = cy - sign * radius * np.cos(yaw)
    return np.stack([x, y, np.angle(np.exp(1j * yaw))], axis=-1)


T = np.arange(40) * DT


def test_straight_line_constant_speed() -> None:
    d = trajectory_derivatives(straight(7.0, 0.7, T), DT)
    np.testing.assert_allclose(d.speed, 7.0, atol=1e-9)
    for name in ("accel_lon", "jerk_lon", "accel_lat", "yaw_rate", "yaw_accel", "curvature",
                 "steering_angle", "steering_rate"):
        np.testing.assert_allclose(getattr(d, name), 0.0, atol=1e-9, err_msg=name)


def test_reversing_gives_negative_speed() -> None:
    poses = straight(-2.0, 0.3, T)  # moving backwards along the heading
    d = trajectory_derivatives(poses, DT)
    np.testing.assert_allclose(d.speed, -2.0, atol=1e-9)


@pytest.mark.parametrize("left", [True, False])
def test_circle(left: bool) -> None:
    radius, v = 25.0, 8.0
    d = trajectory_derivatives(circle(radius, v, T, left=left, yaw0=2.5), DT)  # heading crosses pi
    sign = 1.0 if left else -1.0
    # the chord speed is v * sinc(w dt / 2): 1.7e-4 relative; regulariser: (0.1 / 8)^2 = 1.6e-4
    np.testing.assert_allclose(d.speed, v, rtol=5e-4)
    np.testing.assert_allclose(d.yaw_rate, sign * v / radius, atol=1e-9)
    np.testing.assert_allclose(d.curvature, sign / radius, rtol=5e-4)
    np.testing.assert_allclose(d.accel_lat, sign * v**2 / radius, rtol=1e-3)
    np.testing.assert_allclose(d.steering_angle, sign * math.atan(L / radius), rtol=5e-4)
    for name in ("accel_lon", "jerk_lon", "yaw_accel", "steering_rate"):
        np.testing.assert_allclose(getattr(d, name), 0.0, atol=1e-8, err_msg=name)


def test_constant_acceleration_exact_everywhere() -> None:
    a, v0 = 1.5, 2.0
    d = trajectory_derivatives(straight(v0, -1.2, T, a=a), DT)
    np.testing.assert_allclose(d.speed, v0 + a * T, atol=1e-9)
    np.testing.assert_allclose(d.accel_lon, a, atol=1e-9)
    np.testing.assert_allclose(d.jerk_lon, 0.0, atol=1e-8)


def test_start_state_feeds_the_first_differences() -> None:
    # plan accelerates at a from speed v0 one step after the ego state, which was not accelerating
    a, v0 = 2.0, 5.0
    full = straight(v0, 0.0, np.arange(21) * DT, a=a)
    start = np.array([*full[0], v0, 0.0])
    d = trajectory_derivatives(full[1:], DT, start=start)
    np.testing.assert_allclose(d.speed, v0 + a * np.arange(1, 21) * DT, atol=1e-9)
    np.testing.assert_allclose(d.accel_lon, a, atol=1e-9)
    # jerk at step 0 = (accel[1] - accel_start) / (2 dt) = a / (2 dt); zero afterwards but step 1
    assert d.jerk_lon[0] == pytest.approx(a / (2 * DT))
    np.testing.assert_allclose(d.jerk_lon[2:], 0.0, atol=1e-8)
    # with a consistent start (accel a) there is no jerk at all
    d2 = trajectory_derivatives(full[1:], DT, start=np.array([*full[0], v0, a]))
    np.testing.assert_allclose(d2.jerk_lon, 0.0, atol=1e-8)


def test_a_start_with_its_curvature_measures_the_steering_it_had() -> None:
    # On a 20 m circle at 5 m/s the steering is atan(L / 20) throughout. A start that says so (curvature
    # 1 / 20) shows no steering rate at step 0; one that says it was steering straight shows the jump
    # from 0 to atan(L / 20) as a central difference at step 0: atan(L / 20) / (2 dt).
    radius, v = 20.0, 5.0
    full = circle(radius, v, np.arange(21) * DT)
    turning = trajectory_derivatives(full[1:], DT, start=np.array([*full[0], v, 0.0, 1.0 / radius]))
    straight_start = trajectory_derivatives(full[1:], DT, start=np.array([*full[0], v, 0.0, 0.0]))
    np.testing.assert_allclose(turning.steering_rate, 0.0, atol=1e-4)  # the chord against the arc
    assert straight_start.steering_rate[0] == pytest.approx(math.atan(L / radius) / (2 * DT), rel=1e-3)
    np.testing.assert_allclose(straight_start.steering_rate[1:], 0.0, atol=1e-4)
    # without a curvature the start's yaw rate is extrapolated from the poses: the circle's own
    np.testing.assert_allclose(trajectory_derivatives(full[1:], DT, start=np.array([*full[0], v, 0.0])).steering_rate, 0.0, atol=1e-4)


def test_start_equals_slice_of_longer_trajectory_inside() -> None:
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(size=(30, 3)) * [0.5, 0.5, 0.05], axis=0)
    full = trajectory_derivatives(poses, DT)
    start = np.array([*poses[0], full.speed[0], full.accel_lon[0]])
    part = trajectory_derivatives(poses[1:], DT, start=start)
    # speed at step 1 uses the start pose: identical to the full series from there on (but the end)
    np.testing.assert_allclose(part.speed, full.speed[1:], atol=1e-12)
    np.testing.assert_allclose(part.yaw_rate[:-1], full.yaw_rate[1:-1], atol=1e-12)


def test_repeated_points_and_standstill_are_zero_and_finite() -> None:
    poses = np.tile([[1.0, 2.0, 0.4]], (10, 1))
    d = trajectory_derivatives(poses, DT)
    for name, value in d.as_dict().items():
        np.testing.assert_array_equal(value, 0.0, err_msg=name)


def test_short_series() -> None:
    one = trajectory_derivatives(np.array([[0.0, 0.0, 0.0]]), DT)
    assert one.speed.shape == (1,) and one.speed[0] == 0.0
    two = trajectory_derivatives(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), DT)
    np.testing.assert_allclose(two.speed, 10.0)
    np.testing.assert_allclose(two.accel_lon, 0.0)


def test_batched_matches_one_by_one() -> None:
    rng = np.random.default_rng(1)
    poses = np.cumsum(rng.normal(size=(2, 3, 16, 3)), axis=-2)
    batched = trajectory_derivatives(poses, DT)
    for i in range(2):
        for j in range(3):
            single = trajectory_derivatives(poses[i, j], DT)
            for name, value in single.as_dict().items():
                np.testing.assert_allclose(getattr(batched, name)[i, j], value, atol=1e-12, err_msg=name)
    assert batched.curvature.shape == (2, 3, 16)


def test_batched_start_broadcast() -> None:
    poses = np.stack([straight(3.0, 0.0, T), straight(4.0, 1.0, T)])
    start = np.array([[-0.3, 0.0, 0.0, 3.0, 0.0],
                      [-0.4 * math.cos(1.0), -0.4 * math.sin(1.0), 1.0, 4.0, 0.0]])
    start[:, :2] += poses[:, 0, :2]
    d = trajectory_derivatives(poses, DT, start=start)
    np.testing.assert_allclose(d.speed, np.broadcast_to([[3.0], [4.0]], d.speed.shape), atol=1e-9)
    np.testing.assert_allclose(d.jerk_lon, 0.0, atol=1e-8)


def test_numpy_and_torch_identical() -> None:
    rng = np.random.default_rng(2)
    poses = np.cumsum(rng.normal(size=(4, 25, 3)), axis=-2)
    start = rng.normal(size=(4, 5))
    dn = trajectory_derivatives(poses, DT, start=start)
    dt_ = trajectory_derivatives(torch.from_numpy(poses), DT, start=torch.from_numpy(start))
    assert isinstance(dn.speed, np.ndarray) and isinstance(dt_.speed, torch.Tensor)
    for name, value in dn.as_dict().items():
        np.testing.assert_array_equal(value, getattr(dt_, name).numpy(), err_msg=name)
    assert isinstance(dn, Derivatives)


def test_float32_torch_keeps_dtype() -> None:
    d = trajectory_derivatives(torch.zeros(2, 5, 3, dtype=torch.float32), DT)
    assert d.speed.dtype == torch.float32


def test_gradcheck_at_repeated_points() -> None:
    base = torch.zeros(12, 3, dtype=torch.float64)
    base[6:, 0] = 0.5  # standstill, a jump, standstill again
    base[:, 2] = 0.3
    start = torch.tensor([0.0, 0.0, 0.3, 0.0, 0.0], dtype=torch.float64)

    def all_fields(p: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(trajectory_derivatives(p, DT, start=s).as_dict().values())

    assert torch.autograd.gradcheck(all_fields, (base.clone().requires_grad_(), start.clone().requires_grad_()))
    p = base.clone().requires_grad_()
    sum(f.square().sum() for f in all_fields(p, start)).backward()
    assert torch.isfinite(p.grad).all()


def test_bad_input_raises_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"poses must have shape \[..., T, 3\]"):
        trajectory_derivatives(np.zeros((5, 2)), DT)
    with pytest.raises(ValueError, match="dt must be"):
        trajectory_derivatives(np.zeros((5, 3)), 0.0)
    with pytest.raises(ValueError, match=r"start must have shape \(2, 5\)"):
        trajectory_derivatives(np.zeros((2, 5, 3)), DT, start=np.zeros((3, 5)))
    with pytest.raises(TypeError, match="poses must be"):
        trajectory_derivatives([[0.0, 0.0, 0.0]], DT)  # type: ignore[arg-type]


# --- properties -----------------------------------------------------------------------------------

finite = st.floats(-50.0, 50.0, allow_nan=False, width=64)


@st.composite
def pose_series(draw: st.DrawFn) -> np.ndarray:
    n = draw(st.integers(1, 20))
    poses = draw(arrays(np.float64, (n, 3), elements=finite))
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    repeats = draw(arrays(np.bool_, (n,)))  # some steps repeat the previous pose exactly
    for i in range(1, n):
        if repeats[i]:
            poses[i] = poses[i - 1]
    return poses


@settings(max_examples=60, deadline=None)
@given(pose_series())
def test_outputs_finite(poses: np.ndarray) -> None:
    d = trajectory_derivatives(poses, DT)
    for name, value in d.as_dict().items():
        assert np.isfinite(value).all(), name
    assert (np.abs(d.steering_angle) < math.pi / 2).all()


@settings(max_examples=60, deadline=None)
@given(pose_series(), st.floats(-math.pi, math.pi), finite, finite)
def test_rigid_motion_invariance(poses: np.ndarray, angle: float, tx: float, ty: float) -> None:
    c, s = math.cos(angle), math.sin(angle)
    moved = np.empty_like(poses)
    moved[:, 0] = c * poses[:, 0] - s * poses[:, 1] + tx
    moved[:, 1] = s * poses[:, 0] + c * poses[:, 1] + ty
    moved[:, 2] = np.angle(np.exp(1j * (poses[:, 2] + angle)))
    a, b = trajectory_derivatives(poses, DT), trajectory_derivatives(moved, DT)
    for name in ("speed", "accel_lon", "curvature", "yaw_rate", "steering_angle"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=1e-6, rtol=1e-6, err_msg=name)


@settings(max_examples=40, deadline=None)
@given(pose_series())
def test_gradients_finite(poses: np.ndarray) -> None:
    p = torch.from_numpy(poses).requires_grad_()
    d = trajectory_derivatives(p, DT)
    sum(v.square().sum() for v in d.as_dict().values()).backward()
    assert torch.isfinite(p.grad).all()


# --- frames ---------------------------------------------------------------------------------------


def test_rear_axle_center_shift_known_answer_and_round_trip() -> None:
    params = VehicleParams()
    center = np.array([[10.0, 5.0, math.pi / 2], [0.0, 0.0, 0.0]])
    rear = rear_axle_from_center(center, params)
    np.testing.assert_allclose(rear, [[10.0, 5.0 - 1.461, math.pi / 2], [-1.461, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(center_from_rear_axle(rear, params), center, atol=1e-12)
    t = rear_axle_from_center(torch.from_numpy(center))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_array_equal(t.numpy(), rear)
    with pytest.raises(ValueError, match=r"poses must have shape \[..., 3\]"):
        rear_axle_from_center(np.zeros((4, 2)))


def test_wrap_angle_range() -> None:
    a = torch.tensor([math.pi, -math.pi, 3 * math.pi, 0.5, -7.0], dtype=torch.float64)
    w = wrap_angle(a)
    assert (w > -math.pi).all() and (w <= math.pi).all()
    assert w[0] == pytest.approx(math.pi) and w[1] == pytest.approx(math.pi)
    np.testing.assert_allclose(torch.cos(w), torch.cos(a), atol=1e-12)
