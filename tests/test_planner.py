from dataclasses import replace

import numpy as np
import pytest
import torch

from boxplan.kinematics import Limits, VehicleParams
from boxplan.model import ModelConfig, PlannerNet, save_checkpoint
from boxplan.planner import ESTIMATED, GIVEN, RAW, EgoState, Planner
from boxplan.refine import QPRefiner, RefineStatus
from boxplan.scene.features import FeatureConfig, collate, ego_state
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario

CONFIG = ModelConfig(hidden=32, context=32, heads=2, agent_repr="bev", agent_features=20)  # the checkpoint's bev features
DT = 0.1


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = PlannerNet(CONFIG)
    with torch.no_grad():  # a non-trivial head so plans differ from zero
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, {"model": CONFIG.to_dict(), "features": FeatureConfig(agent_repr="bev").to_dict()})
    return path, model


def test_checkpoint_planner_matches_the_network(checkpoint):
    path, model = checkpoint
    scenario = straight_scenario(steps=150)
    planner = Planner.from_checkpoint(path, precision="fp32", guard=None)
    plan = planner.plan((scenario, 3.0))
    sample = build_sample(scenario, 30)
    with torch.no_grad():
        expected = model.eval()(collate([sample], FeatureConfig(agent_repr="bev"))).double().numpy()[0]
    np.testing.assert_allclose(plan.raw, expected, atol=1e-6)
    # bf16 matmuls in the GNN (the default on CPUs with AMX) move the plan by far less than a metre.
    fast = Planner.from_checkpoint(path, precision="bf16").plan((scenario, 3.0))
    np.testing.assert_allclose(fast.raw, expected, atol=0.02 * np.abs(expected).max() + 1e-3)
    assert plan.status == RAW and plan.refined is None
    np.testing.assert_array_equal(plan.trajectory, plan.raw)
    assert plan.controls.shape == (2,) and np.all(np.isfinite(plan.controls))
    assert set(plan.timings) == {"features", "network", "guard", "refine", "control", "total"}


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
    with pytest.raises(ValueError, match="PlanningSample.map_polylines: .* finite where valid"):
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


class ScriptedNet(torch.nn.Module):
    """A stand-in network that proposes one fixed raw plan [T, 3] for every observation."""

    def __init__(self, plan: np.ndarray):
        super().__init__()
        self.register_buffer("plan", torch.as_tensor(plan, dtype=torch.float32))

    def set_inference_precision(self, precision: str) -> "ScriptedNet":
        return self

    def forward(self, batch) -> torch.Tensor:
        return self.plan.expand(batch.ego_state.shape[0], -1, -1)


def accelerating_plan(speed: float, accel: float, steps: int = 80) -> np.ndarray:
    """[T, 3] straight ahead from `speed` at constant `accel`: x = v t + a t^2 / 2."""
    t = DT * np.arange(1, steps + 1)
    return np.column_stack([speed * t + 0.5 * accel * t**2, np.zeros(steps), np.zeros(steps)])


# The scenario's ego drives at 10 m/s, so the estimator says (10, 0); the car is "really" at 12 m/s,
# speeding up at 1 m/s^2, and the raw plan continues that motion.
GIVEN_STATE = EgoState(speed=12.0, accel=1.0, steering=0.0)
JERK_STEP = Limits().max_abs_lon_jerk * DT**3 / 6  # the most one step's jerk can move the first pose


def scripted_planner() -> Planner:
    return Planner(ScriptedNet(accelerating_plan(12.0, 1.0)), FeatureConfig(agent_repr="bev"), QPRefiner())


def test_a_given_ego_state_is_where_the_refined_plan_starts():
    plan = scripted_planner().plan((straight_scenario(steps=150), 3.0), GIVEN_STATE)
    assert plan.start_source == GIVEN and plan.start == GIVEN_STATE
    np.testing.assert_allclose(plan.refined.ego_state[0], [0.0, 0.0, 0.0, 12.0, 1.0])
    assert plan.status == RefineStatus.SOLVED.value
    # Constant jerk j over the first step from (v0, a0): x1 = v0 dt + a0 dt^2 / 2 + j dt^3 / 6, |j| <= j_max.
    x1 = plan.trajectory[0, 0]
    assert abs(x1 - (12.0 * DT + 0.5 * 1.0 * DT**2)) <= JERK_STEP + 1e-4
    assert all(v[0] <= 1e-6 for v in plan.refined.violations.values())  # measured from the given state


def test_without_an_ego_state_the_estimate_is_the_start():
    scenario = straight_scenario(steps=150)
    plan = scripted_planner().plan((scenario, 3.0))
    speed, accel, _, curvature = ego_state(build_sample(scenario, 30), DT)
    assert plan.start_source == ESTIMATED
    steering = np.arctan(VehicleParams().wheelbase * curvature)
    np.testing.assert_allclose(plan.start.as_array(), [speed, accel, steering], atol=1e-5)  # float32 features
    np.testing.assert_allclose(plan.refined.ego_state[0, 3:], [speed, accel], atol=1e-5)
    # From the estimated 10 m/s the first step cannot reach the raw plan's 1.205 m: jerk caps it.
    assert abs(plan.trajectory[0, 0] - 10.0 * DT) <= JERK_STEP + 1e-4


def test_a_batch_mixes_given_and_estimated_starts():
    planner = scripted_planner()
    scenario = straight_scenario(steps=150)
    both = planner.plan_batch([(scenario, 3.0), (scenario, 3.0)], ego_states=[GIVEN_STATE, None])
    assert [p.start_source for p in both] == [GIVEN, ESTIMATED]
    np.testing.assert_allclose(both[0].trajectory, planner.plan((scenario, 3.0), GIVEN_STATE).trajectory, atol=1e-9)
    np.testing.assert_allclose(both[1].trajectory, planner.plan((scenario, 3.0)).trajectory, atol=1e-9)


def test_the_tracker_starts_from_the_given_state():
    planner = scripted_planner()
    seen = []

    class Recorder:
        def control(self, state, reference):
            seen.append(np.array(state))
            return np.zeros(2)

    planner.tracker = Recorder()
    planner.plan((straight_scenario(steps=150), 3.0), EgoState(12.0, 1.0, 0.05))
    np.testing.assert_allclose(seen[0][3:], [12.0, 0.05, 1.0])  # speed, steering, accel at the rear axle
    np.testing.assert_allclose(seen[0][:3], [-VehicleParams().rear_axle_to_center, 0.0, 0.0])


def test_an_ego_state_array_is_read_as_speed_accel_steering():
    plan = scripted_planner().plan((straight_scenario(steps=150), 3.0), np.array([12.0, 1.0, 0.0]), controls=False)
    assert plan.start == GIVEN_STATE and plan.start_source == GIVEN


def test_malformed_ego_states_are_refused_by_name():
    planner = scripted_planner()
    observation = (straight_scenario(steps=150), 3.0)
    with pytest.raises(ValueError, match=r"EgoState.speed must be a finite number, got nan"):
        EgoState(float("nan"), 0.0)
    with pytest.raises(ValueError, match=r"EgoState.accel must be a finite number, got 'fast'"):
        EgoState(1.0, "fast")
    with pytest.raises(ValueError, match=r"EgoState.steering must be a finite number, got True"):
        EgoState(1.0, 0.0, True)
    with pytest.raises(ValueError, match=r"ego_state: expected an EgoState or \[3\].*shape \[5\]"):
        planner.plan(observation, np.zeros(5))
    with pytest.raises(ValueError, match=r"ego_state: expected finite \[3\]"):
        planner.plan(observation, [1.0, np.inf, 0.0])
    with pytest.raises(ValueError, match=r"ego_states\[1\]: expected an EgoState"):
        planner.plan_batch([observation, observation], ego_states=[None, "12 m/s"])
    with pytest.raises(ValueError, match=r"ego_states: expected a sequence of 1 \(EgoState or None\)"):
        planner.plan_batch([observation], ego_states=GIVEN_STATE)
    with pytest.raises(ValueError, match=r"ego_states: expected one per observation \(2\), got 1"):
        planner.plan_batch([observation, observation], ego_states=[GIVEN_STATE])


def test_a_failed_solve_from_a_given_state_never_raises():
    planner = Planner(
        ScriptedNet(accelerating_plan(12.0, 1.0)), FeatureConfig(agent_repr="bev"), QPRefiner(time_limit=1e-7, backend="osqp")
    )
    plan = planner.plan((straight_scenario(steps=150), 3.0), EgoState(25.0, -3.0, 0.3))
    assert plan.status == RefineStatus.FALLBACK_CLAMP.value and plan.start_source == GIVEN
    assert np.all(np.isfinite(plan.trajectory)) and np.all(np.isfinite(plan.controls))


def test_the_yield_guard_stops_the_plan_behind_a_standing_car() -> None:
    # A network planning straight on at the ego's 10 m/s (zero head, constant-velocity prior) and a car
    # standing in the lane 30 m ahead: the guarded plan stops with its front 2 m (the guard's margin) short
    # of the car's rear, on the raw plan's path; without the guard the plan drives through it.
    config = replace(CONFIG, prior="constant_velocity")
    scenario = straight_scenario(steps=150, agents=1, yaw=0.0)
    t0 = 30
    agents = scenario.agents.copy()
    agents[0, :, :2] = scenario.ego[t0, :2] + [30.0, 0.0]
    agents[0, :, 3:5] = 0.0
    scenario = scenario.with_tracks(agents=agents)
    planner = Planner(PlannerNet(config), FeatureConfig(agent_repr="bev"), precision="fp32")
    plan = planner.plan((scenario, t0 * DT))
    unguarded = Planner(PlannerNet(config), FeatureConfig(agent_repr="bev"), precision="fp32", guard=None)
    unguarded = unguarded.plan((scenario, t0 * DT))
    ego_length, car_length = scenario.ego_size[0], scenario.agents_size[0, 0]
    assert unguarded.trajectory[-1, 0] > 70.0 and not unguarded.yielded
    assert plan.yielded
    assert plan.trajectory[-1, 0] == pytest.approx(30.0 - car_length / 2 - ego_length / 2 - 2.0, abs=0.2)
    on_path = np.interp(plan.trajectory[:, 0], plan.raw[:, 0], plan.raw[:, 1])  # the raw path is straight ahead
    np.testing.assert_allclose(plan.trajectory[:, 1], on_path, atol=1e-6)
