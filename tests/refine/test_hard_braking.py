"""Hard braking: a raw plan that asks to brake harder than comfort is refined, and measured, at the
vehicle's hard braking bounds (`Limits.hard_braking`); every other plan exactly as before."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics.feasibility import kinematic_feasibility
from boxplan.kinematics import Derivatives, Limits, VehicleParams
from boxplan.kinematics.limits import limit_excess
from boxplan.refine.qp import QPRefiner

from .conftest import DT

PARAMS, LIMITS = VehicleParams(), Limits()
T = 80


def braking_plan(v0: float, decel: float, delay: float, seed: int, jerk: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """A straight raw plan at v0 that brakes from `delay` s on, its deceleration growing at `jerk`
    m/s^3 (inf: at once) to `decel` m/s^2, down to rest, with 1 cm of jitter; and the ego state [5]."""
    fine = 0.001
    t = np.arange(1, int(round(T * DT / fine)) + 1) * fine
    ramp = np.full_like(t, decel) if np.isinf(jerk) else np.minimum(decel, jerk * np.maximum(t - delay, 0.0))
    a = -ramp * (t > delay)
    v = np.maximum(v0 + np.cumsum(a) * fine, 0.0)
    x = (np.cumsum(v) * fine)[int(round(DT / fine)) - 1 :: int(round(DT / fine))]
    raw = np.stack((x, np.zeros(T), np.zeros(T)), -1)
    raw[:, :2] += np.random.default_rng(seed).normal(0.0, 0.01, (T, 2))
    return raw, np.array([0.0, 0.0, 0.0, v0, 0.0])


@pytest.fixture(scope="module")
def hard_refiner() -> QPRefiner:
    return QPRefiner(horizon=T, dt=DT, hard_braking=True)


@pytest.fixture(scope="module")
def comfort_only() -> QPRefiner:
    return QPRefiner(horizon=T, dt=DT, hard_braking=False)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(6.0, 25.0), st.floats(6.0, 8.0), st.floats(0.0, 0.3), st.integers(0, 2**31 - 1))
def test_a_plan_braking_harder_than_comfort_brakes_hard_within_the_vehicles_bounds(
    hard_refiner: QPRefiner, comfort_only: QPRefiner, v0: float, decel: float, delay: float, seed: int
) -> None:
    """Braking at once at 6-8 m/s^2 from 6-25 m/s: the refined plan is flagged, brakes past comfort, holds
    every limit measured with the hard braking bounds from its state, and stops shorter than the same
    plan refined at the comfort bounds."""
    raw, ego = braking_plan(v0, decel, delay, seed)
    out = hard_refiner.refine(raw, ego)
    assert out.hard_braking is not None and out.hard_braking[0]
    poses = np.concatenate((out.positions, out.yaw[..., None]), -1)
    hard = kinematic_feasibility(poses, DT, start=ego[None], hard_braking=out.hard_braking)
    assert hard.passed[0], hard.max_violation()
    assert hard.derivatives.accel_lon.min() < LIMITS.min_lon_accel
    comfort = comfort_only.refine(raw, ego)
    assert out.positions[0, -1, 0] < comfort.positions[0, -1, 0] - 0.5


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(1.0, 25.0), st.floats(0.0, 3.5), st.floats(0.0, 2.0), st.floats(0.5, 3.5), st.integers(0, 2**31 - 1))
def test_a_plan_within_comfort_braking_is_refined_as_without_hard_braking(
    hard_refiner: QPRefiner, comfort_only: QPRefiner, v0: float, decel: float, delay: float, jerk: float, seed: int
) -> None:
    """Braking within the comfort bounds (3.5 m/s^2 reached at 3.5 m/s^3 or less): not flagged, and bit
    for bit what a refiner without hard braking gives."""
    raw, ego = braking_plan(v0, decel, delay, seed, jerk)
    out, same = hard_refiner.refine(raw, ego), comfort_only.refine(raw, ego)
    assert out.hard_braking is None or not out.hard_braking.any()
    np.testing.assert_array_equal(out.positions, same.positions)
    np.testing.assert_array_equal(out.yaw, same.yaw)


def test_a_batch_mixes_hard_and_comfort_plans_in_its_own_order(hard_refiner: QPRefiner, comfort_only: QPRefiner) -> None:
    """Hard and comfort plans in one batch come back in the batch's order, each as refined alone (to
    1e-8 m: a fresh build's batched passes over the hard sub-batch round differently in the last bits)."""
    plans = [braking_plan(15.0, 7.0, 0.2, 1), braking_plan(10.0, 1.0, 0.0, 2, 1.0), braking_plan(20.0, 6.5, 0.0, 3)]
    raw, ego = np.stack([p[0] for p in plans]), np.stack([p[1] for p in plans])
    out = hard_refiner.refine(raw, ego)
    assert out.hard_braking is not None and out.hard_braking.tolist() == [True, False, True]
    for b in range(3):
        alone = hard_refiner.refine(raw[b], ego[b])
        np.testing.assert_allclose(out.positions[b], alone.positions[0], rtol=0.0, atol=1e-8)
        assert out.status[b] == alone.status[0]
    assert out.limits == LIMITS and out.violations["accel_lon"][0] == 0.0


def test_the_hard_bounds_measure_only_the_flagged_plans() -> None:
    """Two plans braking at 6 m/s^2 (1.95 beyond comfort, within the hard -8): only the flagged one holds."""
    accel = np.full((2, 5), -6.0)
    zeros = np.zeros((2, 5))
    d = Derivatives(np.full((2, 5), 10.0), accel, zeros, zeros, zeros, zeros, zeros, zeros, zeros)
    excess = limit_excess(d, PARAMS, LIMITS, ("accel_lon",), np.array([True, False]))["accel_lon"]
    np.testing.assert_allclose(excess, [[0.0] * 5, [6.0 + LIMITS.min_lon_accel] * 5])


def test_hard_bounds_looser_than_comfort_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="hard_min_lon_accel"):
        Limits(hard_min_lon_accel=-3.0)
    with pytest.raises(ValueError, match="hard_max_abs_lon_jerk"):
        Limits(hard_max_abs_lon_jerk=2.0)
    assert LIMITS.hard_braking().min_lon_accel == LIMITS.hard_min_lon_accel


def test_a_car_braking_harder_than_comfort_releases_its_brakes_at_the_hard_jerk(
    hard_refiner: QPRefiner, comfort_only: QPRefiner
) -> None:
    """A car at 8 m/s braking at -6 m/s^2 (after a hard stop was asked for) whose raw plan now goes on at
    8 m/s: flagged, and after 1 s it is faster than the same plan held to comfort, which unwinds -6 at
    4.13 m/s^3 and keeps braking for a second more; it holds the hard bounds from that state."""
    t = np.arange(1, T + 1) * DT
    raw = np.stack((8.0 * t, np.zeros(T), np.zeros(T)), -1)
    ego = np.array([0.0, 0.0, 0.0, 8.0, -6.0])
    out, comfort = hard_refiner.refine(raw, ego), comfort_only.refine(raw, ego)
    assert out.hard_braking is not None and out.hard_braking[0]
    assert out.speed[0, 9] > comfort.speed[0, 9] + 0.5
    poses = np.concatenate((out.positions, out.yaw[..., None]), -1)
    assert kinematic_feasibility(poses, DT, start=ego[None], hard_braking=out.hard_braking).passed[0]
