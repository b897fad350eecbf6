"""QPRefiner on raw plans whose headings are noise: the MEASURED limits hold wherever it says SOLVED.

A network's raw heading can point 0.3 rad away from where its positions go. Limits projected on that
heading (one QP) are the wrong limits; the default refiner re-linearises around its own solution and
marks a plan SOLVED only when the limits hold around the solution's own heading.
"""

from __future__ import annotations

import numpy as np

from boxplan.refine.qp import QPRefiner
from boxplan.refine.result import RefineStatus

from .conftest import DT

ACCEL_TOL, JERK_TOL = 0.05, 0.1
"""m/s^2, m/s^3: how far the measured (finite-difference) limits may be exceeded."""


def noisy_plans(rng: np.random.Generator, n: int, T: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """n smooth S-curves that speed up harder than a_max, cruise, then brake; heading noise 0.3 rad,
    position jitter 5 cm.  -> raw [n, T, 3], ego [n, 5]."""
    t = np.arange(T + 1) * DT
    raws, egos = [], []
    for _ in range(n):
        v0 = rng.uniform(5.0, 10.0)
        accel = np.where(
            t < 2.0, rng.uniform(1.5, 5.0), np.where((t >= 5.0) & (t < 7.0), -rng.uniform(2.0, 6.0), 0.0)
        )
        speed = np.maximum(v0 + np.concatenate(([0.0], np.cumsum(accel[:-1]) * DT)), 1.0)
        kappa = rng.uniform(0.01, 0.03) * np.sin(2.0 * np.pi * t / rng.uniform(4.0, 8.0))
        yaw = np.concatenate(([0.0], np.cumsum(speed[:-1] * kappa[:-1]) * DT))
        x = np.concatenate(([0.0], np.cumsum(speed[:-1] * np.cos(yaw[:-1])) * DT))
        y = np.concatenate(([0.0], np.cumsum(speed[:-1] * np.sin(yaw[:-1])) * DT))
        noise = rng.normal(0.0, (0.05, 0.05, 0.3), (T, 3))
        raws.append(np.stack((x[1:], y[1:], yaw[1:]), axis=-1) + noise)
        egos.append([0.0, 0.0, 0.0, v0, 0.0])
    return np.asarray(raws), np.asarray(egos)


def worst_lon(out) -> tuple[float, float]:  # noqa: ANN001
    """Largest measured accel_lon and jerk_lon excess over the SOLVED plans."""
    solved = np.array([s == RefineStatus.SOLVED for s in out.status])
    return float(out.violations["accel_lon"][solved].max()), float(out.violations["jerk_lon"][solved].max())


def test_measured_limits_hold_on_solved_plans_with_noisy_headings(refiner80: QPRefiner) -> None:
    raw, ego = noisy_plans(np.random.default_rng(3), 12)
    out = refiner80.refine(raw, ego)
    solved = [s == RefineStatus.SOLVED for s in out.status]
    assert sum(solved) >= 6, out.status  # the property below is not vacuous
    accel, jerk = worst_lon(out)
    assert accel <= ACCEL_TOL and jerk <= JERK_TOL, (accel, jerk)
    for name in ("speed", "accel_lat", "curvature", "yaw_rate"):
        assert out.violations[name][np.array(solved)].max() <= 0.05, name


def test_one_qp_on_the_raw_plans_breaks_the_measured_limits(refiner80: QPRefiner) -> None:
    """The control: the same plans through a single QP (its SOLVED speaks of its linearisation only)."""
    raw, ego = noisy_plans(np.random.default_rng(3), 12)
    accel, jerk = worst_lon(QPRefiner(horizon=80, dt=DT, sqp_passes=1).refine(raw, ego))
    assert accel > ACCEL_TOL or jerk > JERK_TOL
    assert refiner80.sqp_passes > 1  # the default re-linearises
