"""Measured (logged) motion: jitter filtered, real motion kept."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics import ego_is_comfortable, kinematic_feasibility
from boxplan.eval.metrics.measured import measured_poses, measured_track
from boxplan.kinematics import trajectory_derivatives

DT = 0.1


def _braking(steps: int, v0: float, accel: float, yaw: float = 0.4) -> np.ndarray:
    t = DT * np.arange(steps)
    s = v0 * t + 0.5 * accel * t**2
    return np.column_stack([s * np.cos(yaw), s * np.sin(yaw), np.full(steps, yaw)])


def test_jitter_is_not_driving_but_hard_braking_is() -> None:
    clean = _braking(60, 15.0, -3.0)
    noisy = clean.copy()
    noisy[:, :2] += np.random.default_rng(0).normal(0.0, 0.02, size=(60, 2))  # 2 cm localisation jitter
    raw = trajectory_derivatives(noisy, DT)
    assert np.abs(raw.accel_lon).max() > 8.0  # differentiated as logged: "accelerations" nobody drove
    assert not ego_is_comfortable(noisy, DT).comfortable[0]
    measured = trajectory_derivatives(measured_poses(noisy), DT)
    np.testing.assert_allclose(measured.accel_lon[10:-10], -3.0, atol=0.6)
    assert ego_is_comfortable(measured_poses(noisy), DT).comfortable[0]
    assert kinematic_feasibility(measured_poses(clean), DT).passed[0]
    hard = _braking(40, 20.0, -6.0)  # real discomfort stays: -6 m/s^2 is below nuPlan's -4.05
    assert not ego_is_comfortable(measured_poses(hard), DT).comfortable[0]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.integers(5, 80),
)
def test_motion_quadratic_in_time_is_kept_exactly(cx, cy, cyaw, steps) -> None:
    t = DT * np.arange(steps)
    poses = np.column_stack([np.polyval(cx, t), np.polyval(cy, t), np.polyval(cyaw, t)])
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    out = measured_poses(poses)
    np.testing.assert_allclose(out[:, :2], poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (out[:, 2] - poses[:, 2]))), 0.0, atol=1e-6)


def test_a_turn_keeps_its_curvature() -> None:
    radius, speed, steps = 20.0, 8.0, 80
    angle = speed * DT * np.arange(steps) / radius
    poses = np.column_stack([radius * np.sin(angle), radius * (1 - np.cos(angle)), angle])
    d = trajectory_derivatives(measured_poses(poses), DT)
    np.testing.assert_allclose(d.curvature[5:-5], 1.0 / radius, rtol=0.02)
    np.testing.assert_allclose(d.speed[5:-5], speed, rtol=0.01)


def test_a_track_is_filtered_run_by_run() -> None:
    track = np.zeros((30, 5))
    track[:, 0] = 10.0 * DT * np.arange(30)
    track[:, 3] = 10.0
    valid = np.ones(30, dtype=bool)
    valid[12:15] = False
    track[12:15] = [500.0, 500.0, 3.0, 0.0, 0.0]  # what sits behind invalid steps is never mixed in
    out = measured_track(track, valid, DT)
    np.testing.assert_allclose(out[valid, :2], track[valid, :2], atol=1e-9)
    np.testing.assert_allclose(out[valid, 3], 10.0, atol=1e-9)
    np.testing.assert_array_equal(out[~valid], track[~valid])
    short = measured_track(track[:2], valid[:2], DT)  # too short to fit: unchanged
    np.testing.assert_array_equal(short, track[:2])
