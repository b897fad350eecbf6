"""What the refiner hands back: `RefinedTrajectory` (a batch of refined plans) and `RefineStatus`."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import Enum

import numpy as np

from boxplan.kinematics import Derivatives
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.refine.interior import NOT_CALLED
from boxplan.refine.violations import measured_derivatives, violations_of

__all__ = ["NOT_CALLED", "RefineStatus", "RefinedTrajectory"]


class RefineStatus(str, Enum):
    """What a refined plan is."""

    SOLVED = "solved"
    """The QP solved and held every (linearised) limit; with more than one SQP pass, also a plan whose
    limits measured on its poses from its start state all hold (`qp.MEASURED_TOLERANCE`), whatever the
    rows said."""
    SOLVED_RELAXED = "solved_relaxed"
    """The QP solved with some slacks active: the limits could not all be met (e.g. from the initial
    state); the violations left are as small as the L1 penalty makes them. Also a solution that holds
    its QP's limits but breaks them by more than `passes.SELF_TOLERANCE` linearised around its own heading
    (the re-linearisation did not settle in `sqp_passes`; not checked with sqp_passes = 1). Either way,
    with more than one pass, its measured limits break somewhere."""
    FALLBACK_CLAMP = "fallback_clamp"
    """The QP failed twice (the primary back end, then its restart): the raw plan passed through the
    kinematic clamp."""


@dataclass
class RefinedTrajectory:
    """Refined plans, one row per plan (B = 1 for a single [T, 3] input).

    Signals at the T steps dt..T*dt (geometric centre, ego frame). `derivatives` are measured from
    (positions, yaw) with boxplan.kinematics.trajectory_derivatives (start = ego state), the way every
    metric measures a plan; `curvature` and `violations` (family -> [B] largest excess over the
    limit, 0 when held: `boxplan.kinematics.limits`) are read from them. They are computed when first
    read (the measurement costs about as much as a solve).
    """

    positions: np.ndarray
    """[B, T, 2] m"""
    yaw: np.ndarray
    """[B, T] rad, heading of the velocity (the reference heading near standstill)"""
    speed: np.ndarray
    """[B, T] m/s (>= 0)"""
    acceleration: np.ndarray
    """[B, T] m/s^2 along the heading"""
    velocity: np.ndarray
    """[B, T, 2] m/s, the QP's velocity vectors"""
    accel_xy: np.ndarray
    """[B, T, 2] m/s^2, the QP's acceleration vectors"""
    status: list[RefineStatus]
    """[B]"""
    model_violations: dict[str, np.ndarray]
    """QP family -> [B], largest excess of the QP's own linearised limits at its solution (NaN for a clamp)"""
    solve_time_s: np.ndarray
    """[B] wall time of the fast-exit check and solver calls for each plan (all passes and restarts)"""
    iterations: np.ndarray
    """[B] solver iterations for each plan (all passes and restarts)"""
    solver_status: np.ndarray
    """[B] status code of each plan's last solve by the primary back end (NOT_CALLED, 0: no solver
    call needed). Interior point: 1 solved, 7 out of iterations, 10 numerical trouble
    (`interior.SOLVED`, `MAX_ITER`, `NUMERICAL`); OSQP: OSQP 1.x's codes (1 solved, 3 primal
    infeasible, 8 time limit, ...: `backends.OSQP_*`); piqp: 1 solved, 11 not (`backends.PIQP_FAILED`)"""
    solver: list[str]
    """[B] what produced each plan: "interior" (the interior point), "osqp", "piqp", "none" (the
    unconstrained optimum held every limit) or "clamp" (the fallback)"""
    ego_state: np.ndarray
    """[B, 5] the ego states the plans start from (for the measured violations)"""
    dt: float
    params: VehicleParams
    limits: Limits
    hard_braking: np.ndarray | None = None
    """[B] bool: the plans whose raw plan asked to brake harder than comfort allows, refined (and
    measured) with the vehicle's hard braking bounds (`Limits.hard_braking`); None: none of them"""
    _derivatives: Derivatives | None = field(default=None, repr=False)
    _violations: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def derivatives(self) -> Derivatives:
        """The signals measured from the poses ([B, T] each, numpy); computed on first use."""
        if self._derivatives is None:
            self._derivatives = measured_derivatives(self.poses(), self.ego_state, self.dt, self.params)
        return self._derivatives

    @property
    def curvature(self) -> np.ndarray:
        """[B, T] 1/m (positive to the left), as every metric measures it from the poses."""
        return self.derivatives.curvature

    @property
    def violations(self) -> dict[str, np.ndarray]:
        """Measured family -> [B] (see the class docstring); computed on first use."""
        if self._violations is None:
            self._violations = violations_of(self.derivatives, self.params, self.limits, self.hard_braking)
        return self._violations

    def poses(self) -> np.ndarray:
        """[B, T, 3] (x, y, yaw)."""
        return np.concatenate((self.positions, self.yaw[..., None]), axis=-1)

    def __len__(self) -> int:
        return self.positions.shape[0]

    def item(self, i: int) -> RefinedTrajectory:
        """Plan i as a RefinedTrajectory with B = 1."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"plan index {i} out of range for a batch of {len(self)}")
        i = i % len(self)
        picked = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("dt", "params", "limits"):
                picked[f.name] = value
            elif f.name == "_derivatives":
                picked[f.name] = None if value is None else Derivatives(**{k: v[i : i + 1] for k, v in value.as_dict().items()})
            elif f.name in ("status", "solver"):
                picked[f.name] = [value[i]]
            elif isinstance(value, dict):
                picked[f.name] = {k: v[i : i + 1] for k, v in value.items()}
            elif isinstance(value, np.ndarray):
                picked[f.name] = value[i : i + 1]
            else:
                picked[f.name] = value
        return RefinedTrajectory(**picked)

    @staticmethod
    def combine(parts: list[tuple[np.ndarray, RefinedTrajectory]], batch: int, limits: Limits) -> RefinedTrajectory:
        """One batch of `batch` plans from parts (rows [P] of the batch, their RefinedTrajectory), each
        row in exactly one part; `limits` are the batch's (the parts' dt and params are alike)."""
        first = parts[0][1]
        out: dict = {"dt": first.dt, "params": first.params, "limits": limits, "_derivatives": None, "_violations": None}
        for f in fields(RefinedTrajectory):
            if f.name in out:
                continue
            values = [getattr(p, f.name) for _, p in parts]
            if f.name == "hard_braking":
                values = [np.zeros(len(p), dtype=bool) if v is None else v for v, (_, p) in zip(values, parts)]
            if f.name in ("status", "solver"):
                merged: list = [None] * batch
                for (rows, _), v in zip(parts, values):
                    for r, item in zip(rows, v):
                        merged[r] = item
                out[f.name] = merged
            elif isinstance(values[0], dict):
                out[f.name] = {k: _scatter([(rows, v[k]) for (rows, _), v in zip(parts, values)], batch) for k in values[0]}
            else:
                out[f.name] = _scatter([(rows, v) for (rows, _), v in zip(parts, values)], batch)
        return RefinedTrajectory(**out)


def _scatter(parts: list[tuple[np.ndarray, np.ndarray]], batch: int) -> np.ndarray:
    """[batch, ...] with each part's rows [P] set to its values [P, ...]."""
    first = parts[0][1]
    out = np.empty((batch,) + first.shape[1:], dtype=first.dtype)
    for rows, values in parts:
        out[rows] = values
    return out
