"""Shared refiners (set up once per test session: OSQP/piqp setup and cvxpy compilation are not free)."""

from __future__ import annotations

import numpy as np
import pytest

from boxplan.refine.qp import QPRefiner

DT = 0.1


def _reference():  # noqa: ANN202
    """The cvxpy reference; tests that compare with it skip where the [reference] extra is absent."""
    pytest.importorskip("cvxpy", reason="the cvxpy reference needs the [reference] extra")
    from boxplan.refine import reference

    return reference
TIGHT = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)


@pytest.fixture(scope="session")
def refiner80() -> QPRefiner:
    return QPRefiner(horizon=80, dt=DT)


@pytest.fixture(scope="session")
def refiner30() -> QPRefiner:
    return QPRefiner(horizon=30, dt=DT, sqp_passes=1, hard_braking=False)  # one QP: the tests compare it with cvxpy


@pytest.fixture(scope="session")
def cvxpy30(refiner30: QPRefiner):  # noqa: ANN201
    return _reference().CvxpyRefineQP(refiner30.problem)


@pytest.fixture(scope="session")
def cvxpy30_hard(refiner30: QPRefiner):  # noqa: ANN201
    return _reference().CvxpyRefineQP(refiner30.problem, hard=True)


def line(T: int, speed: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A straight plan at constant speed from the origin, and the ego state it starts from."""
    t = np.arange(1, T + 1) * DT
    raw = np.stack((speed * t * np.cos(yaw), speed * t * np.sin(yaw), np.full(T, yaw)), axis=-1)
    return raw, np.array([0.0, 0.0, yaw, speed, 0.0])
