"""The planner-with-refiner API: observation -> features -> network -> QP refiner -> controls.

    planner = Planner.from_checkpoint("runs/a/checkpoint.pt", refiner=QPRefiner())
    plan = planner.plan(sample)                    # a PlanningSample
    plan = planner.plan((scenario, 3.0))           # or a Scenario and a time in seconds
    plan.trajectory, plan.controls, plan.status, plan.timings

Plans are [T, 3] (x, y, yaw) of the ego's box centre in the ego frame at t0, at `dt` steps after t0.
`plan` raises on a malformed observation (ValueError naming the field) and never on a bad solve: the
refiner reports a status and falls back to a clamped raw plan; the controls track whatever is returned.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from boxplan.kinematics import LQRTracker, VehicleParams, rear_axle_from_center
from boxplan.model import PlannerNet, load_checkpoint
from boxplan.refine import QPRefiner, RefinedTrajectory
from boxplan.scene.features import FeatureConfig, batch_from_arrays, sample_arrays, stack_arrays
from boxplan.scene.samples import MapIndex, PlanningSample, build_sample
from boxplan.scene.scenario import Scenario

Observation = PlanningSample | tuple[Scenario, float]

RAW = "raw"
"""Status of a plan from a planner without a refiner."""


@dataclass
class Plan:
    """One planning cycle's result.

    raw: [T, 3] the network's plan. refined: the refiner's output for this plan (None without a refiner).
    trajectory: [T, 3] what the controls track (the refined poses; the raw plan without a refiner).
    controls: [2] (acceleration m/s^2, steering rate rad/s) for the next step, at the rear axle; None
    when the caller tracks the trajectory itself (`plan(..., controls=False)`, as the simulator does
    from its exact vehicle state).
    status: the refiner's status name, or "raw". timings: seconds per stage (features, network,
    refine, control, total).
    """

    raw: np.ndarray
    refined: RefinedTrajectory | None
    trajectory: np.ndarray
    controls: np.ndarray | None
    status: str
    timings: dict[str, float] = field(default_factory=dict)


class Planner:
    """A trained network plus an optional refiner and the LQR tracker that turns a plan into controls."""

    def __init__(
        self,
        model: PlannerNet,
        features: FeatureConfig,
        refiner: QPRefiner | None = None,
        params: VehicleParams = VehicleParams(),
        dt: float = 0.1,
        precision: str = "auto",
    ):
        self.model = model.eval().set_inference_precision(precision)
        self.features = features
        self.refiner = refiner
        self.params = params
        self.dt = dt
        self.tracker = LQRTracker(params, dt)
        self._map_index: tuple[tuple, MapIndex] | None = None

    @staticmethod
    def from_checkpoint(
        path: str | Path,
        refiner: QPRefiner | None = None,
        params: VehicleParams = VehicleParams(),
        precision: str = "auto",
    ) -> Planner:
        """Rebuild the trained network and its feature config from a checkpoint (weights_only load)."""
        model, config = load_checkpoint(path)
        if "features" not in config:
            raise ValueError(f"{path}: checkpoint has no 'features' config (train it with `boxplan train`)")
        features = FeatureConfig.from_dict(config["features"], f"{path} features")
        return Planner(model, features, refiner, params, precision=precision)

    def sample(self, observation: Observation) -> PlanningSample:
        """The PlanningSample of an observation (a sample already, or a Scenario and a time)."""
        if isinstance(observation, PlanningSample):
            return observation
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[0], Scenario):
            scenario, t = observation
            if not isinstance(t, (int, float)) or not math.isfinite(t):
                raise ValueError(f"observation time must be a finite number of seconds, got {t!r}")
            index = scenario.index_at(float(t))
            return build_sample(scenario, index, self.features.sample, self._index(scenario), futures=False)
        raise ValueError(
            f"observation must be a PlanningSample or (Scenario, time in s), got {type(observation).__name__}"
        )

    def _index(self, scenario: Scenario) -> MapIndex:
        # Closed-loop runs ask about the same map every step (new track arrays, the same map features
        # tuple): index it once. The tuple is kept, so its id cannot be reused while cached.
        features = scenario.map_features
        if self._map_index is None or self._map_index[0] is not features:
            self._map_index = (features, MapIndex.build(scenario, self.features.sample.map_types))
        return self._map_index[1]

    def plan(self, observation: Observation, controls: bool = True) -> Plan:
        return self.plan_batch([observation], controls)[0]

    def plan_batch(self, observations: Sequence[Observation], controls: bool = True) -> list[Plan]:
        """Plan for several observations at once (one network call, one refiner call); `controls`
        False skips the tracker (Plan.controls None)."""
        if not observations:
            return []
        start = time.perf_counter()
        samples = [self.sample(o) for o in observations]
        arrays = [sample_arrays(s, self.features) for s in samples]
        for s, a in zip(samples, arrays):
            _check_finite(s, a)
        batch = batch_from_arrays(stack_arrays(arrays))
        t_features = time.perf_counter()
        with torch.inference_mode():
            raw = self.model(batch).double().numpy()
        t_network = time.perf_counter()
        ego_state = np.zeros((len(samples), 5))
        ego_state[:, 3:5] = batch.ego_state[:, :2].double().numpy()
        refined = self.refiner.refine(raw, ego_state) if self.refiner is not None else None
        t_refine = time.perf_counter()
        plans = []
        for i in range(len(samples)):
            trajectory, status, one = raw[i], RAW, None
            if refined is not None:
                one = refined.item(i)
                trajectory = np.column_stack([one.positions[0], one.yaw[0]])
                status = one.status[0].value if hasattr(one.status[0], "value") else str(one.status[0])
            command = self.controls(trajectory, batch.ego_state[i].double().numpy()) if controls else None
            plans.append(Plan(raw[i], one, trajectory, command, status))
        t_control = time.perf_counter()
        n = len(plans)
        timings = {
            "features": (t_features - start) / n,
            "network": (t_network - t_features) / n,
            "refine": (t_refine - t_network) / n,
            "control": (t_control - t_refine) / n,
            "total": (t_control - start) / n,
        }
        for p in plans:
            p.timings = dict(timings)
        return plans

    def controls(self, trajectory: np.ndarray, ego_state: np.ndarray) -> np.ndarray:
        """(acceleration, steering rate) tracking `trajectory` [T, 3] from the ego at the origin with
        `ego_state` [4] (speed, acceleration, yaw rate, curvature)."""
        current = np.zeros((1, 3))
        reference = rear_axle_from_center(np.vstack([current, trajectory]), self.params)
        steering = math.atan(self.params.wheelbase * float(ego_state[3]))
        state = np.array([*reference[0], float(ego_state[0]), steering, float(ego_state[1])])
        return self.tracker.control(state, reference)


def _check_finite(sample: PlanningSample, arrays: dict[str, np.ndarray]) -> None:
    for name, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(
                f"observation {sample.scenario_id!r} at t0 index {sample.t0_index}: feature '{name}' "
                f"{list(a.shape)} holds NaN or inf"
            )
