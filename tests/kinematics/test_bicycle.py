"""Kinematic bicycle model: hand-worked rollouts, lags, clipping, numpy/torch agreement, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from boxplan.kinematics import VehicleParams, rollout, step, trajectory_derivatives
from boxplan.kinematics.bicycle import ACCEL, SPEED, STEER, YAW, X, Y

P = VehicleParams()
DT = 0.1


def test_straight_line() -> None:
    state0 = np.array([1.0, 2.0, math.pi / 4, 10.0, 0.0, 0.0])
    states = rollout(state0, np.zeros((50, 2)), DT, P)
    assert states.shape == (51, 6)
    t = np.arange(51) * DT
    np.testing.assert_allclose(states[:, X], 1.0 + 10.0 * t * math.cos(math.pi / 4), atol=1e-9)
    np.testing.assert_allclose(states[:, Y], 2.0 + 10.0 * t * math.sin(math.pi / 4), atol=1e-9)
    np.testing.assert_allclose(states[:, YAW], math.pi / 4, atol=1e-12)
    np.testing.assert_allclose(states[:, SPEED], 10.0)


def test_constant_acceleration_forward_euler() -> None:
    a, v0 = 2.0, 1.0
    controls = np.tile([a, 0.0], (30, 1))
    states = rollout(np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0]), controls, DT, P)
    k = np.arange(31)
    np.testing.assert_allclose(states[:, SPEED], v0 + a * k * DT, atol=1e-12)
    # Euler: x_k = sum_{j<k} v_j dt = v0 k dt + a dt^2 k (k - 1) / 2
    np.testing.assert_allclose(states[:, X], v0 * k * DT + a * DT**2 * k * (k - 1) / 2, atol=1e-12)
    np.testing.assert_allclose(states[1:, ACCEL], a)


@pytest.mark.parametrize("delta", [0.1, -0.3])
def test_constant_steering_drives_a_circle(delta: float) -> None:
    v = 5.0
    states = rollout(np.array([0.0, 0.0, 0.0, v, delta, 0.0]), np.zeros((200, 2)), DT, P)
    radius = P.wheelbase / math.tan(abs(delta))
    # forward Euler draws a regular polygon: its vertices lie on a circle of circumradius
    # (v dt / 2) / sin(w dt / 2), w = v tan(delta) / L, which tends to L / tan(delta) as dt -> 0
    w = v * math.tan(delta) / P.wheelbase
    circumradius = (v * DT / 2) / math.sin(abs(w) * DT / 2)
    xy = states[:, :2]
    # the polygon's centre sits where the first chord's perpendicular bisector meets the normal
    chord_mid = np.array([v * DT / 2, 0.0])
    centre_poly = chord_mid + np.array([0.0, math.copysign(1.0, delta)]) * math.sqrt(
        circumradius**2 - (v * DT / 2) ** 2
    )
    np.testing.assert_allclose(np.hypot(*(xy - centre_poly).T), circumradius, rtol=1e-9)
    assert circumradius == pytest.approx(radius, rel=(w * DT) ** 2 / 12)  # error ~ (w dt)^2 / 24
    np.testing.assert_allclose(np.diff(np.unwrap(states[:, YAW])), w * DT, atol=1e-12)
    # and the derivatives module reads back curvature tan(delta) / L
    d = trajectory_derivatives(states[:, :3], DT, P.wheelbase)
    np.testing.assert_allclose(d.curvature[1:-1], math.tan(delta) / P.wheelbase, rtol=2e-3)


def test_steering_rate_integrates_and_clips() -> None:
    controls = np.tile([0.0, 0.5], (40, 1))
    states = rollout(np.array([0.0, 0.0, 0.0, 3.0, 0.0, 0.0]), controls, DT, P)
    expected = np.minimum(0.5 * np.arange(41) * DT, P.max_steering_angle)
    np.testing.assert_allclose(states[:, STEER], expected, atol=1e-12)
    assert states[-1, STEER] == pytest.approx(math.pi / 3)
    # a state that starts beyond the limit is clipped too
    clipped = rollout(np.array([0.0, 0.0, 0.0, 3.0, -2.0, 0.0]), np.zeros((1, 2)), DT, P)
    assert clipped[0, STEER] == pytest.approx(-math.pi / 3)


def test_accel_lag_first_order_response() -> None:
    controls = np.tile([1.0, 0.0], (20, 1))
    states = rollout(np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0]), controls, DT, P, lags=True)
    alpha = DT / (DT + 0.2)  # 1/3 of the gap per step
    k = np.arange(21)
    np.testing.assert_allclose(states[:, ACCEL], 1.0 - (1.0 - alpha) ** k, atol=1e-12)
    np.testing.assert_allclose(np.diff(states[:, SPEED]) / DT, states[1:, ACCEL], atol=1e-12)
    assert states[10, ACCEL] == pytest.approx(1.0 - (2.0 / 3.0) ** 10)  # ~0.983 after 1 s


def test_steering_lag_scales_the_rate() -> None:
    controls = np.tile([0.0, 0.2], (10, 1))
    states = rollout(np.zeros(6), controls, DT, P, lags=True)
    beta = DT / (DT + 0.05)  # nuPlan: angle moves 2/3 of the way to angle + rate * dt
    np.testing.assert_allclose(states[:, STEER], beta * 0.2 * np.arange(11) * DT, atol=1e-12)


def test_batched_broadcast_and_numpy_torch_identical() -> None:
    rng = np.random.default_rng(0)
    state0 = np.concatenate([rng.normal(size=(4, 3, 3)), rng.uniform(0, 10, (4, 3, 1)),
                             rng.uniform(-0.3, 0.3, (4, 3, 1)), rng.normal(size=(4, 3, 1))], axis=-1)
    controls = rng.normal(size=(4, 3, 25, 2))
    for lags in (False, True):
        batched = rollout(state0, controls, DT, P, lags=lags)
        t = rollout(torch.from_numpy(state0), torch.from_numpy(controls), DT, P, lags=lags)
        # one formula over both array libraries; numpy and torch may round a transcendental 1 ulp apart
        np.testing.assert_allclose(batched, t.numpy(), rtol=1e-14, atol=1e-13)
        single = rollout(state0[2, 1], controls[2, 1], DT, P, lags=lags)
        np.testing.assert_allclose(batched[2, 1], single, atol=1e-12)
    # one state, several control sequences
    many = rollout(state0[0, 0], controls[:, 0], DT, P)
    assert many.shape == (4, 26, 6)
    np.testing.assert_allclose(many[1], rollout(state0[0, 0], controls[1, 0], DT, P), atol=1e-12)


def test_step_matches_rollout() -> None:
    state = np.array([1.0, -1.0, 0.3, 4.0, 0.1, 0.5])
    control = np.array([0.7, -0.2])
    np.testing.assert_allclose(step(state, control, DT, P, lags=True),
                               rollout(state, control[None], DT, P, lags=True)[1], atol=1e-15)


def test_yaw_wrapped() -> None:
    states = rollout(np.array([0.0, 0.0, 3.0, 10.0, 0.3, 0.0]), np.zeros((100, 2)), DT, P)
    assert (states[:, YAW] > -math.pi).all() and (states[:, YAW] <= math.pi).all()


def test_differentiable_through_controls() -> None:
    state0 = torch.tensor([0.0, 0.0, 0.0, 5.0, 0.0, 0.0], dtype=torch.float64)
    controls = torch.zeros(10, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: rollout(state0, c, DT, P, lags=True), (controls,))


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match=r"state0 must have shape \[..., 6\]"):
        rollout(np.zeros(5), np.zeros((3, 2)), DT, P)
    with pytest.raises(ValueError, match=r"controls must have shape \[..., T, 2\]"):
        rollout(np.zeros(6), np.zeros((3, 3)), DT, P)
    with pytest.raises(ValueError, match="do not broadcast"):
        rollout(np.zeros((2, 6)), np.zeros((3, 4, 2)), DT, P)
    with pytest.raises(ValueError, match="dt must be"):
        rollout(np.zeros(6), np.zeros((3, 2)), -0.1, P)
