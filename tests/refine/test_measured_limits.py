"""The refiner's measured limits are the metrics': RefinedTrajectory.curvature is the curvature every
metric measures from its poses, and its violations are the feasibility metric's, family by family."""

from __future__ import annotations

import numpy as np

from boxplan.eval.metrics.feasibility import FAMILY_OF, kinematic_feasibility
from boxplan.kinematics import trajectory_derivatives
from boxplan.refine.qp import QPRefiner
from boxplan.refine.samples import random_plans

from .conftest import DT


def test_curvature_and_violations_agree_with_the_metrics(refiner30: QPRefiner) -> None:
    raw, ego = random_plans(np.random.default_rng(3), 8, 30, DT, harsh=True)
    out = refiner30.refine(raw, ego)
    measured = trajectory_derivatives(out.poses(), DT, refiner30.params.wheelbase, start=ego)
    np.testing.assert_array_equal(out.curvature, measured.curvature)
    feasibility = kinematic_feasibility(out.poses(), DT, start=ego, params=refiner30.params, limits=refiner30.limits)
    worst = feasibility.max_violation()
    for signal, family in FAMILY_OF.items():
        np.testing.assert_allclose(out.violations[family], worst[signal], atol=1e-12, err_msg=family)
    one = out.item(2)  # a plan picked from the batch measures alike
    np.testing.assert_array_equal(one.curvature[0], out.curvature[2])
