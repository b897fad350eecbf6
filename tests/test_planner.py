from dataclasses import replace

import numpy as np
import pytest
import torch

from boxplan.model import ModelConfig, PlannerNet, save_checkpoint
from boxplan.planner import RAW, Planner
from boxplan.refine import QPRefiner, RefineStatus
from boxplan.scene.features import FeatureConfig, collate
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario

CONFIG = ModelConfig(hidden=32, context=32, heads=2)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = PlannerNet(CONFIG)
    with torch.no_grad():  # a non-trivial head so plans differ from zero
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, {"model": CONFIG.to_dict(), "features": FeatureConfig().to_dict()})
    return path, model


def test_checkpoint_planner_matches_the_network(checkpoint):
    path, model = checkpoint
    scenario = straight_scenario(steps=150)
    planner = Planner.from_checkpoint(path, precision="fp32")
    plan = planner.plan((scenario, 3.0))
    sample = build_sample(scenario, 30)
    with torch.no_grad():
        expected = model.eval()(collate([sample])).double().numpy()[0]
    np.testing.assert_allclose(plan.raw, expected, atol=1e-6)
    # bf16 matmuls in the GNN (the default on CPUs with AMX) move the plan by far less than a metre.
    fast = Planner.from_checkpoint(path, precision="bf16").plan((scenario, 3.0))
    np.testing.assert_allclose(fast.raw, expected, atol=0.02 * np.abs(expected).max() + 1e-3)
    assert plan.status == RAW and plan.refined is None
    np.testing.assert_array_equal(plan.trajectory, plan.raw)
    assert plan.controls.shape == (2,) and np.all(np.isfinite(plan.controls))
    assert set(plan.timings) == {"features", "network", "refine", "control", "total"}


def test_sample_and_scenario_time_give_the_same_plan(checkpoint):
    planner = Planner.from_checkpoint(checkpoint[0])
    scenario = straight_scenario(steps=150)
    a = planner.plan(build_sample(scenario, 25))
    b = planner.plan((scenario, 2.5))
    np.testing.assert_array_equal(a.raw, b.raw)


def test_plan_without_controls_is_the_same_plan(checkpoint):
    planner = Planner.from_checkpoint(checkpoint[0], refiner=QPRefiner())
    scenario = straight_scenario(steps=150)
    full = planner.plan((scenario, 2.5))
    bare = planner.plan((scenario, 2.5), controls=False)
    assert bare.controls is None and full.controls is not None
    np.testing.assert_array_equal(bare.trajectory, full.trajectory)
    assert bare.status == full.status


def test_plan_batch_matches_single_plans(checkpoint):
    planner = Planner.from_checkpoint(checkpoint[0], refiner=QPRefiner())
    scenario = straight_scenario(steps=150)
    batch = planner.plan_batch([(scenario, 2.5), (scenario, 4.0)])
    one = planner.plan((scenario, 4.0))
    np.testing.assert_allclose(batch[1].raw, one.raw, atol=1e-5)
    np.testing.assert_allclose(batch[1].trajectory, one.trajectory, atol=1e-3)


def test_refined_plan_is_drivable_and_reported(checkpoint):
    planner = Planner.from_checkpoint(checkpoint[0], refiner=QPRefiner())
    plan = planner.plan((straight_scenario(steps=150), 3.0))
    assert plan.status in {s.value for s in RefineStatus}
    assert plan.trajectory.shape == (80, 3) and np.all(np.isfinite(plan.trajectory))
    assert plan.refined is not None and len(plan.refined.status) == 1


def test_malformed_observations_are_refused(checkpoint):
    planner = Planner.from_checkpoint(checkpoint[0])
    scenario = straight_scenario(steps=150)
    with pytest.raises(ValueError, match="PlanningSample or"):
        planner.plan("scenario.pkl")
    with pytest.raises(ValueError, match="finite number of seconds"):
        planner.plan((scenario, float("nan")))
    sample = build_sample(scenario, 30)
    bad = replace(sample, map_polylines=np.full_like(sample.map_polylines, np.nan))
    with pytest.raises(ValueError, match="feature 'map_points'"):
        planner.plan(bad)


def test_a_failed_solve_never_raises(checkpoint):
    # an impossible time limit makes every OSQP solve fail: the plan comes back clamped, with its status
    planner = Planner.from_checkpoint(checkpoint[0], refiner=QPRefiner(time_limit=1e-7, backend="osqp"))
    plan = planner.plan((straight_scenario(steps=150), 3.0))
    assert plan.status == RefineStatus.FALLBACK_CLAMP.value
    assert np.all(np.isfinite(plan.trajectory)) and np.all(np.isfinite(plan.controls))


def test_checkpoint_without_features_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "bare.pt", PlannerNet(CONFIG))
    with pytest.raises(ValueError, match="no 'features' config"):
        Planner.from_checkpoint(path)
