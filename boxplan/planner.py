"""The planner-with-refiner API: observation -> features -> network -> QP refiner -> controls.

    planner = Planner.from_checkpoint("runs/a/checkpoint.pt", refiner=QPRefiner())
    plan = planner.plan(sample)                    # a PlanningSample
    plan = planner.plan((scenario, 3.0))           # or a Scenario and a time in seconds
    plan = planner.plan(sample, EgoState(speed=12.0, accel=0.5, steering=0.02))  # the car's own state
    plan.trajectory, plan.controls, plan.status, plan.start, plan.start_source, plan.timings

Plans are [T, 3] (x, y, yaw) of the ego's box centre in the ego frame at t0, at `dt` steps after t0.
The refiner and the tracker start from the vehicle's current state when the caller gives it (a vehicle
or a simulator knows it); otherwise from the state the features estimate off the pose history
(`boxplan.scene.features.ego_state`), which lags and smooths the real one.
`plan` raises on a malformed observation or ego state (ValueError naming the field and the expected
shape) and never on a bad solve: the refiner reports a status and falls back to a clamped raw plan; a
network output with NaN or inf is never refined or tracked: that plan is a braking stop through the
same kinematic clamp (status NONFINITE_NETWORK); the controls track whatever is returned.
"""

from __future__ import annotations

import math
import time
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from boxplan.checks import float_field
from boxplan.guard import OBJECT_FIELDS, GuardConfig, objects_in_view, objects_of, yield_plan
from boxplan.kinematics import (
    Limits,
    LQRTracker,
    VehicleParams,
    curvature_of_steering,
    rear_axle_from_center,
    steering_of,
)
from boxplan.model import PlannerNet, load_checkpoint
from boxplan.refine import QPRefiner, RefinedTrajectory
from boxplan.refine.fallback import kinematic_clamp
from boxplan.scene.batch import Batch
from boxplan.scene.features import AgentRows, FeatureConfig, batch_from_arrays, sample_arrays, stack_arrays
from boxplan.scene.sample_checks import check_sample
from boxplan.scene.samples import MapIndex, PlanningSample, build_sample
from boxplan.scene.scenario import Scenario

Observation = PlanningSample | tuple[Scenario, float]

RAW = "raw"
"""Status of a plan from a planner without a refiner."""
NONFINITE_NETWORK = "fallback_nonfinite_network"
"""Status of a plan whose network output held NaN or inf: the network's numbers are not used; the plan
is a straight braking stop from the start state through the kinematic clamp (`Planner.stop_fallback`)."""

GIVEN = "given"
"""Plan.start_source: the caller's EgoState."""
ESTIMATED = "estimated"
"""Plan.start_source: estimated from the observation's pose history (no EgoState was given)."""


@dataclass(frozen=True)
class EgoState:
    """The vehicle's current motion at t0, as the vehicle or a simulator knows it.

    speed: m/s, the velocity's component along the heading. On a rigid body that component is the same
        at every point of the longitudinal axis (in a turn the centre's extra velocity is sideways), so
        this is both the rear axle's speed in the bicycle model and the along-heading speed that the
        refiner and the feasibility checks measure at the box centre: no frame conversion is needed.
    accel: m/s^2, the rate of change of `speed` (longitudinal acceleration, as applied, after any
        actuator lag).
    steering: rad, the front-wheel steering angle (positive turns left), where the tracker starts.
    """

    speed: float
    accel: float
    steering: float = 0.0

    def __post_init__(self) -> None:
        for name in ("speed", "accel", "steering"):
            float_field(self, name)  # finite; numpy scalars are kept as plain floats

    @staticmethod
    def from_array(values: np.ndarray | Sequence[float], name: str = "ego_state") -> EgoState:
        """From [3] (speed m/s, accel m/s^2, steering rad); ValueError naming `name` otherwise."""
        a = np.asarray(values, dtype=np.float64) if _numeric(values) else None
        if a is None or a.shape != (3,):
            shape = "not numeric" if a is None else f"shape {list(a.shape)}"
            raise ValueError(f"{name}: expected an EgoState or [3] (speed m/s, accel m/s^2, steering rad), got {shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: expected finite [3] (speed, accel, steering), got {a.tolist()}")
        return EgoState(float(a[0]), float(a[1]), float(a[2]))

    def as_array(self) -> np.ndarray:
        """[3] (speed, accel, steering)."""
        return np.array([self.speed, self.accel, self.steering])


def _numeric(values: object) -> bool:
    try:
        return np.asarray(values).dtype.kind in "iuf"
    except (TypeError, ValueError):  # ragged sequences
        return False


def as_ego_state(value: EgoState | np.ndarray | Sequence[float], name: str = "ego_state") -> EgoState:
    """An EgoState, or one made from [3] (speed, accel, steering); ValueError naming `name` otherwise."""
    return value if isinstance(value, EgoState) else EgoState.from_array(value, name)


@dataclass
class Plan:
    """One planning cycle's result.

    raw: [T, 3] the network's plan. refined: the refiner's output for this plan (None without a refiner).
    trajectory: [T, 3] what the controls track (the refined poses; the raw plan, re-timed by the yield
    guard where it yielded, without a refiner). yielded: the yield guard re-timed the raw plan (`guard`)
    before it was refined.
    controls: [2] (acceleration m/s^2, steering rate rad/s) for the next step, at the rear axle; None
    when the caller tracks the trajectory itself (`plan(..., controls=False)`, as the simulator does
    from its exact vehicle state).
    status: the refiner's status name, "raw", or NONFINITE_NETWORK (`raw` holds NaN or inf; `refined` is
    None and `trajectory` the braking fallback).
    start: the ego state at t0 the refiner and the tracker started from; start_source: GIVEN (the
    caller's) or ESTIMATED (off the pose history). timings: seconds per stage (features, network, guard,
    refine, control, total).
    """

    raw: np.ndarray
    refined: RefinedTrajectory | None
    trajectory: np.ndarray
    controls: np.ndarray | None
    status: str
    start: EgoState
    start_source: str
    yielded: bool = False
    timings: dict[str, float] = field(default_factory=dict)


MAP_INDEXES = 64
"""Maps whose index a Planner keeps (the least recently planned on is dropped first)."""


class Planner:
    """A trained network plus an optional refiner and the LQR tracker that turns a plan into controls.

    guard: the yield guard (`boxplan.guard`) between the network and the refiner, which re-times a raw
    plan along its own path to stay behind the objects it would meet (`plan_batch`'s objects); None plans
    without it."""

    def __init__(
        self,
        model: PlannerNet,
        features: FeatureConfig,
        refiner: QPRefiner | None = None,
        params: VehicleParams = VehicleParams(),
        dt: float = 0.1,
        precision: str = "auto",
        guard: GuardConfig | None = GuardConfig(),
    ):
        self.model = model.eval().set_inference_precision(precision)
        self.guard = guard
        self.features = features
        self.refiner = refiner
        self.params = params
        self.dt = dt
        self.tracker = LQRTracker(params, dt)
        self._map_index: OrderedDict[int, tuple[tuple, MapIndex]] = OrderedDict()
        # The samples this planner built from (Scenario, time) observations, while the caller holds
        # them: handed back (a closed loop's tracker reads the sample first), they need no checking.
        self._built: weakref.WeakValueDictionary[int, PlanningSample] = weakref.WeakValueDictionary()

    @staticmethod
    def from_checkpoint(
        path: str | Path,
        refiner: QPRefiner | None = None,
        params: VehicleParams = VehicleParams(),
        precision: str = "auto",
        guard: GuardConfig | None = GuardConfig(),
    ) -> Planner:
        """Rebuild the trained network and its feature config from a checkpoint (weights_only load)."""
        model, config = load_checkpoint(path)
        if "features" not in config:
            raise ValueError(f"{path}: checkpoint has no 'features' config (train it with `boxplan train`)")
        features = FeatureConfig.from_dict(config["features"], f"{path} features")
        return Planner(model, features, refiner, params, precision=precision, guard=guard)

    def sample(self, observation: Observation) -> PlanningSample:
        """The PlanningSample of an observation (a sample already, checked field by field against the
        feature config, or a Scenario and a time)."""
        if isinstance(observation, PlanningSample):
            if self._built.get(id(observation)) is observation:
                return observation
            return check_sample(observation, self.features.sample)
        if _is_scenario_time(observation):
            scenario, t = observation
            if not isinstance(t, (int, float)) or not math.isfinite(t):
                raise ValueError(f"observation time must be a finite number of seconds, got {t!r}")
            index = scenario.index_at(float(t))
            sample = build_sample(scenario, index, self.features.sample, self._index(scenario), futures=False)
            self._built[id(sample)] = sample
            return sample
        raise ValueError(
            f"observation must be a PlanningSample or (Scenario, time in s), got {type(observation).__name__}"
        )

    def _index(self, scenario: Scenario) -> MapIndex:
        # Closed-loop runs ask about the same map every step (new track arrays, the same map features
        # tuple), lockstep runs about MAP_INDEXES maps in turn: index each once. The tuple is kept, so
        # its id cannot be reused while cached.
        features = scenario.map_features
        cached = self._map_index.get(id(features))
        if cached is None or cached[0] is not features:
            cached = (features, MapIndex.build(scenario, self.features.sample.map_types))
            self._map_index[id(features)] = cached
            while len(self._map_index) > MAP_INDEXES:
                self._map_index.popitem(last=False)
        self._map_index.move_to_end(id(features))
        return cached[1]

    def plan(
        self,
        observation: Observation,
        ego_state: EgoState | None = None,
        controls: bool = True,
        agents: AgentRows | None = None,
        objects: np.ndarray | None = None,
        resume: float = 0.0,
    ) -> Plan:
        """Plan for one observation; `ego_state` is the vehicle's current state (None: estimate it);
        `agents`, `objects`, `resume`: see `plan_batch`."""
        return self.plan_batch([observation], controls, [ego_state], None if agents is None else [agents],
                               objects=None if objects is None else [objects], resume=[resume])[0]

    def plan_batch(
        self,
        observations: Sequence[Observation],
        controls: bool = True,
        ego_states: Sequence[EgoState | None] | None = None,
        agents: Sequence[AgentRows | None] | None = None,
        network_batch: int = 0,
        objects: Sequence[np.ndarray | None] | None = None,
        resume: Sequence[float] | None = None,
    ) -> list[Plan]:
        """Plan for several observations at once (one network call, one refiner call); `controls`
        False skips the tracker (Plan.controls None). ego_states: one per observation, each an
        EgoState, a [3] array (speed, accel, steering) or None (estimate that one's state).
        agents: one per observation, the agent rows the network reads (a closed loop's tracks,
        `scene.image_boxes.ClosedLoopTracks`), or None (built from the observation as the cache does).
        network_batch: observations per network call (0: all in one). The network's float matmuls
        round differently with the batch's size (plans move by about 1e-5 m), so 1 is what gives each
        plan bit for bit what `plan` gives it; the refiner solves each plan alike in any batch.
        objects: one per observation, the [N, 7] rows (x, y, yaw, vx, vy, length, width in the ego frame
        at t0) the yield guard keeps the plan clear of, or None (the observation's own agents at t0: the
        scenario's within `boxplan.guard.VIEW`, a sample's own). resume: one per observation, a speed (m/s)
        the guard may bring a plan back up to where nothing binds (the car's recent fastest; 0: none)."""
        if not observations:
            return []
        given = self._given_states(len(observations), ego_states)
        if agents is not None and len(agents) != len(observations):
            raise ValueError(f"agents: expected one per observation ({len(observations)}), got {len(agents)}")
        start = time.perf_counter()
        samples = [self.sample(o) for o in observations]
        seen = self._objects(observations, objects)
        rows = agents if agents is not None else [None] * len(samples)
        arrays = [sample_arrays(s, self.features, agents=a) for s, a in zip(samples, rows)]
        for s, a in zip(samples, arrays):
            _check_finite(s, a)
        batch = batch_from_arrays(stack_arrays(arrays))
        t_features = time.perf_counter()
        raw = self._network(batch, arrays, network_batch)
        t_network = time.perf_counter()
        estimated = batch.ego_state.double().numpy()  # [B, 4] speed, accel, yaw rate, curvature
        starts = [g if g is not None else self.estimated_state(e) for g, e in zip(given, estimated)]
        finite = np.isfinite(raw).all(axis=(1, 2))
        ups = [0.0] * len(samples) if resume is None else [float(r) for r in resume]
        if len(ups) != len(samples) or not all(math.isfinite(r) and r >= 0 for r in ups):
            raise ValueError(f"resume: expected {len(samples)} finite speeds >= 0 (m/s), got {resume!r}")
        guarded, yielded = self._yield(raw, samples, seen, starts, finite, batch.route_path.double().numpy(), ups)
        t_guard = time.perf_counter()
        refined = None
        if self.refiner is not None and finite.any():  # only plans the network gave numbers for
            ok_starts = [s for s, ok in zip(starts, finite) if ok]
            refined = self.refiner.refine(guarded[finite], refiner_state(ok_starts, self.params.wheelbase))
        fallback = self.stop_fallback([s for s, ok in zip(starts, finite) if not ok], raw.shape[1])
        row = np.cumsum(finite) - 1  # plan i's row among the finite plans
        t_refine = time.perf_counter()
        plans = []
        for i in range(len(samples)):
            trajectory, status, one = guarded[i], RAW, None
            if not finite[i]:
                trajectory, status = fallback[i - row[i] - 1], NONFINITE_NETWORK
            elif refined is not None:
                one = refined.item(int(row[i]))
                trajectory = np.column_stack([one.positions[0], one.yaw[0]])
                status = one.status[0].value if hasattr(one.status[0], "value") else str(one.status[0])
            command = self.controls(trajectory, starts[i]) if controls else None
            source = GIVEN if given[i] is not None else ESTIMATED
            plans.append(Plan(raw[i], one, trajectory, command, status, starts[i], source, bool(yielded[i])))
        t_control = time.perf_counter()
        n = len(plans)
        timings = {
            "features": (t_features - start) / n,
            "network": (t_network - t_features) / n,
            "guard": (t_guard - t_network) / n,
            "refine": (t_refine - t_guard) / n,
            "control": (t_control - t_refine) / n,
            "total": (t_control - start) / n,
        }
        for p in plans:
            p.timings = dict(timings)
        return plans

    def _objects(
        self, observations: Sequence[Observation], objects: Sequence[np.ndarray | None] | None
    ) -> list[np.ndarray | None]:
        """The guard's object rows per observation: the caller's ([N, 7], checked), else those of a
        (Scenario, time) observation within VIEW (only with a guard to read them); None: the sample's own
        agents (`_yield`)."""
        if objects is None:
            objects = [None] * len(observations)
        if len(objects) != len(observations):
            raise ValueError(f"objects: expected one per observation ({len(observations)}), got {len(objects)}")
        out: list[np.ndarray | None] = []
        for i, (o, rows) in enumerate(zip(observations, objects)):
            if rows is None and self.guard is not None and _is_scenario_time(o):
                rows = objects_in_view(o[0], o[0].index_at(float(o[1])))
            if rows is not None:
                rows = np.asarray(rows, dtype=np.float64)
                if rows.ndim != 2 or rows.shape[1] != OBJECT_FIELDS or not np.isfinite(rows).all():
                    raise ValueError(f"objects[{i}]: expected finite [N, {OBJECT_FIELDS}] rows (x, y, yaw, vx, vy, "
                                     f"length, width), got shape {list(rows.shape)}")
            out.append(rows)
        return out

    def _yield(
        self, raw: np.ndarray, samples: list[PlanningSample], objects: list[np.ndarray | None],
        starts: list[EgoState], finite: np.ndarray, roads: np.ndarray, resume: list[float],
    ) -> tuple[np.ndarray, np.ndarray]:
        """(plans [B, T, 3] the yield guard re-timed where the objects bind, [B] bool where it did); the raw
        plans themselves without a guard. objects: per plan, None for the sample's agents at t0; roads
        [B, R, 2]: the route path ahead of each (Batch.route_path), where a followed lead drives on."""
        yielded = np.zeros(len(raw), dtype=bool)
        if self.guard is None:
            return raw, yielded
        out = raw.copy()
        for i in np.nonzero(finite)[0]:
            sample, rows = samples[i], objects[i]
            if rows is None:
                rows = objects_of(sample.agents_history, sample.agents_history_valid, sample.agents_size)
            size = (float(sample.ego_size[0]), float(sample.ego_size[1]))
            out[i], yielded[i] = yield_plan(raw[i], starts[i].speed, rows, size, self.dt, self.guard, self.limits,
                                            roads[i], resume[i])
        return out, yielded

    def _network(self, batch: Batch, arrays: list[dict[str, np.ndarray]], network_batch: int) -> np.ndarray:
        """[B, T, 3] raw plans: `batch` in one call, or `arrays` `network_batch` at a time."""
        with torch.inference_mode():
            if network_batch <= 0 or network_batch >= len(arrays):
                return self.model(batch).double().numpy()
            chunks = [arrays[i : i + network_batch] for i in range(0, len(arrays), network_batch)]
            return np.concatenate([self.model(batch_from_arrays(stack_arrays(c))).double().numpy() for c in chunks])

    @staticmethod
    def _given_states(count: int, ego_states: Sequence[EgoState | None] | None) -> list[EgoState | None]:
        """The caller's states, validated, one per observation (None where none was given)."""
        if ego_states is None:
            return [None] * count
        if isinstance(ego_states, EgoState) or not hasattr(ego_states, "__len__"):
            raise ValueError(f"ego_states: expected a sequence of {count} (EgoState or None), got {type(ego_states).__name__}")
        if len(ego_states) != count:
            raise ValueError(f"ego_states: expected one per observation ({count}), got {len(ego_states)}")
        name = "ego_state" if count == 1 else "ego_states[{}]"
        return [None if s is None else as_ego_state(s, name.format(i)) for i, s in enumerate(ego_states)]

    @property
    def limits(self) -> Limits:
        """The limits plans are held to: the refiner's, else the defaults."""
        return self.refiner.limits if self.refiner is not None else Limits()

    def stop_fallback(self, starts: Sequence[EgoState], horizon: int) -> np.ndarray:
        """[B, horizon, 3] plans for network outputs that cannot be used: straight ahead from each start,
        a jerk-limited braking stop (`braking_distances`) through the refiner's kinematic clamp."""
        reference = np.zeros((len(starts), horizon, 3))
        for b, start in enumerate(starts):
            reference[b, :, 0] = braking_distances(start, horizon, self.dt, self.limits)
        if not starts:
            return reference
        return kinematic_clamp(reference, refiner_state(starts)[:, :5], self.dt, self.params, self.limits)

    def estimated_state(self, features_state: np.ndarray) -> EgoState:
        """The EgoState of the features' estimate [4] (speed, accel, yaw rate, curvature): the steering
        that drives its curvature on this vehicle's wheelbase."""
        steering = float(steering_of(float(features_state[3]), self.params.wheelbase))
        return EgoState(float(features_state[0]), float(features_state[1]), steering)

    def controls(self, trajectory: np.ndarray, start: EgoState) -> np.ndarray:
        """(acceleration, steering rate) tracking `trajectory` [T, 3] from the ego at the origin in
        state `start`."""
        current = np.zeros((1, 3))
        reference = rear_axle_from_center(np.vstack([current, trajectory]), self.params)
        state = np.array([*reference[0], start.speed, start.steering, start.accel])
        return self.tracker.control(state, reference)


def _is_scenario_time(observation: object) -> bool:
    """The observation is a (Scenario, time) pair (its time is checked where it is read)."""
    return isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[0], Scenario)


def braking_distances(start: EgoState, horizon: int, dt: float, limits: Limits) -> np.ndarray:
    """[horizon] distances along the heading at dt..horizon*dt of a stop from `start`: any acceleration is
    taken off at 0.95 of the jerk limit, braking builds up to half the braking limit at half the jerk
    limit and is released in time to stop without a jolt (at 0.95 of it), so the clamp that follows it
    has nothing to cut from an ordinary start."""
    decel, jerk, firm = -0.5 * limits.min_lon_accel, 0.5 * limits.max_abs_lon_jerk, 0.95 * limits.max_abs_lon_jerk
    v, a = max(start.speed, 0.0), min(max(start.accel, limits.min_lon_accel), limits.max_lon_accel)
    x, out = 0.0, np.zeros(horizon)
    for k in range(horizon):
        # Release the brake once the speed left is what releasing it from here at `firm` jerk takes off.
        if a < 0.0 and v + a * dt - a * a / (2.0 * firm) <= 0.0:
            a = min(a + firm * dt, 0.0)
        else:
            build = firm if a > 0.0 else jerk  # off the throttle quickly, onto the brake gently
            a = max(a - build * dt, -decel) if a > -decel else min(a + jerk * dt, -decel)
        if v + a * dt < 0.0:  # the last of the speed: stop exactly, never back up
            a = -v / dt
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
        out[k] = x
    return out


def refiner_state(starts: Sequence[EgoState], wheelbase: float = VehicleParams().wheelbase) -> np.ndarray:
    """[B, 6] the refiner's ego states (x, y, yaw, speed, lon_accel, curvature) at the ego-frame origin:
    the curvature the steering drives on `wheelbase`, so that a car in a turn plans from that turn."""
    out = np.zeros((len(starts), 6))
    out[:, 3] = [s.speed for s in starts]
    out[:, 4] = [s.accel for s in starts]
    out[:, 5] = curvature_of_steering(np.array([s.steering for s in starts], dtype=np.float64), wheelbase)
    return out


def _check_finite(sample: PlanningSample, arrays: dict[str, np.ndarray]) -> None:
    for name, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(
                f"observation {sample.scenario_id!r} at t0 index {sample.t0_index}: feature '{name}' "
                f"{list(a.shape)} holds NaN or inf"
            )
