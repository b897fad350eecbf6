"""Faults on the control path: a network output with NaN or inf gives the braking fallback with a status
saying why, and a malformed PlanningSample is refused at the planner's entry by field and shape."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from boxplan.kinematics import Limits, VehicleParams
from boxplan.model import ModelConfig, PlannerNet
from boxplan.planner import NONFINITE_NETWORK, RAW, EgoState, Planner
from boxplan.refine import QPRefiner, RefineStatus
from boxplan.refine.violations import measured_violations
from boxplan.scene.features import FeatureConfig
from boxplan.scene.sample_checks import SampleError, check_sample
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario

CONFIG = ModelConfig(hidden=32, context=32, heads=2)
H = FeatureConfig().sample.history_steps + 1
P = FeatureConfig().sample.map_points


@pytest.fixture(scope="module")
def model() -> PlannerNet:
    torch.manual_seed(0)
    net = PlannerNet(CONFIG)
    with torch.no_grad():  # a non-trivial head so plans differ from zero
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return net


@pytest.fixture(scope="module")
def scenario():
    return straight_scenario(steps=150)


class Poison:
    """A forward hook that writes `value` into the network's plans `rows` (the rest are left alone)."""

    def __init__(self, model: PlannerNet, rows: list[int], value: float):
        self.rows, self.value = rows, value
        self.handle = model.register_forward_hook(self)

    def __call__(self, module, inputs, out):  # noqa: ANN001
        out = out.clone()
        out[self.rows, 3, 1] = self.value
        return out

    def __enter__(self) -> Poison:
        return self

    def __exit__(self, *exc: object) -> None:
        self.handle.remove()


def _assert_clamped(plan, start: EgoState) -> None:
    """The plan is finite and within every limit, measured from its start as every metric measures it."""
    assert np.all(np.isfinite(plan.trajectory)) and np.all(np.isfinite(plan.controls))
    ego = np.array([[0.0, 0.0, 0.0, start.speed, start.accel]])
    excess = measured_violations(plan.trajectory[None], ego, 0.1, VehicleParams(), Limits())
    assert all(v[0] <= 1e-6 for v in excess.values()), excess


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("refiner", [None, QPRefiner()], ids=["no refiner", "refiner"])
def test_a_nonfinite_network_plan_gives_the_braking_fallback(model, scenario, value: float, refiner) -> None:
    planner = Planner(model, FeatureConfig(), refiner=refiner, precision="fp32")
    start = EgoState(speed=10.0, accel=0.5)
    with Poison(model, [0], value):
        plan = planner.plan((scenario, 3.0), start)
    assert plan.status == NONFINITE_NETWORK and plan.refined is None
    assert not np.all(np.isfinite(plan.raw))  # the network's output, as it came
    _assert_clamped(plan, start)
    # A braking stop straight ahead: never back, never sideways, slower every step once the start's
    # acceleration has been taken off (at the jerk limit), standing at the end.
    speed = np.diff(np.concatenate([[0.0], plan.trajectory[:, 0]])) / 0.1
    assert np.all(speed >= -1e-9) and np.all(np.diff(speed[5:]) <= 1e-9) and speed[-1] < 0.05
    np.testing.assert_allclose(plan.trajectory[:, 1:], 0.0, atol=1e-9)


def test_only_the_nonfinite_plans_of_a_batch_fall_back(model, scenario) -> None:
    planner = Planner(model, FeatureConfig(), refiner=QPRefiner(), precision="fp32")
    observations = [(scenario, 2.5), (scenario, 3.0), (scenario, 4.0)]
    clean = planner.plan_batch(observations)
    with Poison(model, [1], float("nan")):
        plans = planner.plan_batch(observations)
    assert [p.status for p in plans][1] == NONFINITE_NETWORK
    for i in (0, 2):
        assert plans[i].status in {s.value for s in RefineStatus}
        np.testing.assert_allclose(plans[i].trajectory, clean[i].trajectory, atol=1e-9)
    _assert_clamped(plans[1], plans[1].start)
    with Poison(model, [0, 1, 2], float("nan")):  # none finite: the refiner is not called at all
        assert [p.status for p in planner.plan_batch(observations)] == [NONFINITE_NETWORK] * 3


def test_a_standing_car_stays_put(model, scenario) -> None:
    planner = Planner(model, FeatureConfig(), precision="fp32")
    with Poison(model, [0], float("nan")):
        plan = planner.plan((scenario, 3.0), EgoState(speed=0.0, accel=0.0))
    np.testing.assert_allclose(plan.trajectory, 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- malformed samples


def _copy(sample):
    return {f.name: np.copy(v) if isinstance(v, np.ndarray) else v for f in fields(sample)
            for v in [getattr(sample, f.name)]}


BAD_SAMPLES = {
    "agent type 99": (lambda s: {"agents_type": np.array([1, 99, 1])}, "agents_type", "AgentType values 0..11", "99"),
    "agent type -1": (lambda s: {"agents_type": np.array([-1, 1, 1])}, "agents_type", "0..11", "-1"),
    "agent types as floats": (lambda s: {"agents_type": s.agents_type.astype(float)}, "agents_type",
                              "integer array of shape [3]", "float64"),
    "no valid ego step": (lambda s: {"ego_history_valid": np.zeros(H, dtype=bool)}, "ego_history_valid",
                          "true at t0", "false at t0"),
    "ego invalid at t0": (lambda s: {"ego_history_valid": np.arange(H) < H - 1}, "ego_history_valid",
                          "true at t0", "false at t0"),
    "short ego history": (lambda s: {"ego_history": s.ego_history[-10:], "ego_history_valid": np.ones(10, bool)},
                          "ego_history", f"[{H}, 5]", "shape [10, 5]"),
    "ego history mask as ints": (lambda s: {"ego_history_valid": np.ones(H, dtype=np.int64)},
                                 "ego_history_valid", f"bool array of shape [{H}]", "int64"),
    "short agent history": (lambda s: {"agents_history": s.agents_history[:, -5:]}, "agents_history",
                            f"[N, {H}, 5]", "shape [3, 5, 5]"),
    "agent mask rows": (lambda s: {"agents_history_valid": s.agents_history_valid[:2]}, "agents_history_valid",
                        f"[3, {H}]", f"shape [2, {H}]"),
    "agents_size rows": (lambda s: {"agents_size": s.agents_size[:2]}, "agents_size", "[3, 2]", "shape [2, 2]"),
    "negative agent size": (lambda s: {"agents_size": -s.agents_size}, "agents_size", "positive", "non-positive"),
    "negative ego_size": (lambda s: {"ego_size": np.array([-4.8, 2.0])}, "ego_size", "positive", "-4.8"),
    "ego_size as [3]": (lambda s: {"ego_size": np.array([4.8, 2.0, 1.5])}, "ego_size", "[2]", "shape [3]"),
    "agent ids": (lambda s: {"agent_ids": ("a0",)}, "agent_ids", "3 ids", "tuple of 1"),
    "map rows of 10 points": (lambda s: {"map_polylines": s.map_polylines[:, :10], "map_valid": s.map_valid[:, :10]},
                              "map_polylines", f"[M, {P}, 2]", "shape [3, 10, 2]"),
    "map mask rows": (lambda s: {"map_valid": s.map_valid[:1]}, "map_valid", f"[3, {P}]", f"shape [1, {P}]"),
    "map type 42": (lambda s: {"map_types": np.array([1, 42, 1])}, "map_types", "MapType values", "42"),
    "NaN at a valid agent step": (lambda s: {"agents_history": np.where(True, np.nan, s.agents_history)},
                                  "agents_history", "finite where valid", "NaN or inf"),
    "list for an array": (lambda s: {"ego_history": s.ego_history.tolist()}, "ego_history", f"[{H}, 5]", "list"),
    "future of 7 steps": (lambda s: {"expert_future": np.zeros((7, 3)), "expert_future_valid": np.ones(7, bool)},
                          "expert_future", "[0 or 80, 3]", "shape [7, 3]"),
}


@pytest.mark.parametrize("case", list(BAD_SAMPLES))
def test_a_malformed_sample_is_refused_by_field_and_shape(model, scenario, case: str) -> None:
    edit, field, expected, got = BAD_SAMPLES[case]
    sample = build_sample(scenario, 30, futures=False)
    assert sample.agents_type.shape == (3,) and sample.map_types.shape == (3,)
    bad = replace(sample, **edit(sample))
    before = _copy(bad)
    planner = Planner(model, FeatureConfig(), precision="fp32")
    with pytest.raises(SampleError) as err:
        planner.plan(bad)
    message = str(err.value)
    assert message.startswith(f"PlanningSample.{field}: expected ") and expected in message and got in message
    assert isinstance(err.value, ValueError)  # what plan documents it raises for a bad observation
    after = _copy(bad)
    for name, value in before.items():  # the caller's sample is left as it was
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(after[name], value)
    assert planner.plan(sample).status == RAW  # and the planner plans on


def test_a_well_formed_sample_passes_unchanged(scenario) -> None:
    sample = build_sample(scenario, 30)
    assert check_sample(sample, FeatureConfig().sample) is sample
    assert check_sample(build_sample(scenario, 30, futures=False)) is not None
    with pytest.raises(SampleError, match="expected a PlanningSample, got dict"):
        check_sample({})


@pytest.mark.parametrize("speed", [0.5, 3.0, 10.0, 20.0, 29.0])
@pytest.mark.parametrize("accel", [-3.0, -1.0, 0.0, 1.0, 2.4])
def test_the_fallback_holds_every_limit_from_ordinary_starts(model, scenario, speed: float, accel: float) -> None:
    if speed < 1.0 and accel < -2.0:
        pytest.skip("braking this hard this slowly cannot stop within the jerk limit")
    planner = Planner(model, FeatureConfig(), precision="fp32")
    start = EgoState(speed=speed, accel=accel)
    plan = planner.stop_fallback([start], 80)[0]
    ego = np.array([[0.0, 0.0, 0.0, speed, accel]])
    excess = measured_violations(plan[None], ego, 0.1, VehicleParams(), Limits())
    assert all(v[0] <= 1e-6 for v in excess.values()), excess
