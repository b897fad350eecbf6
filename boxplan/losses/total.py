"""The planning loss: a weighted sum of imitation, jerk, curvature and collision terms."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from boxplan.checks import float_field, int_field
from boxplan.kinematics.params import Limits, VehicleParams
from boxplan.losses.collision import PENALTIES, REDUCTIONS, collision_loss
from boxplan.losses.common import MODES, plan_derivatives
from boxplan.losses.curvature import curvature_loss
from boxplan.losses.imitation import imitation_loss
from boxplan.losses.jerk import jerk_loss
from boxplan.scene.batch import Batch

TERMS = ("imitation", "jerk", "curvature", "collision")


@dataclass(frozen=True)
class LossWeights:
    """Term weights and the knobs of each term. A zero weight skips that term's computation."""

    imitation: float = 1.0
    jerk: float = 0.0
    curvature: float = 0.0
    collision: float = 0.0
    imitation_xy_weight: float = 1.0
    """Weight of |dx| + |dy| (per metre) inside the imitation term."""
    imitation_yaw_weight: float = 1.0
    """Weight of |wrapped dyaw| (per radian) inside the imitation term."""
    time_decay: float = 0.0
    """1/s: imitation step k weighs exp(-time_decay * (k + 1) * dt); 0 = no decay."""
    jerk_mode: str = "squared"
    """'squared' (mean jerk^2) or 'hinge' (mean relu(|jerk| - Limits.max_abs_lon_jerk)^2)."""
    curvature_mode: str = "squared"
    """'squared' (mean kappa^2) or 'hinge' (mean relu(|kappa| - VehicleParams.kappa_max)^2)."""
    collision_margin: float = 1.0
    """m: circle clearance below which the collision penalty starts."""
    collision_penalty: str = "squared"
    """'squared' relu(margin - d)^2 or 'linear' relu(margin - d)."""
    collision_reduction: str = "mean"
    """'mean' over valid (plan step, agent) pairs, or 'sum' per sample (averaged over the batch)."""
    ego_circles: int = 3
    """K circles covering the ego footprint in the collision term."""

    def __post_init__(self) -> None:
        for name in TERMS + ("imitation_xy_weight", "imitation_yaw_weight", "time_decay", "collision_margin"):
            float_field(self, name, low=0.0)
        choices = {
            "jerk_mode": MODES,
            "curvature_mode": MODES,
            "collision_penalty": PENALTIES,
            "collision_reduction": REDUCTIONS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"LossWeights.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        int_field(self, "ego_circles", low=1)

    @classmethod
    def from_dict(cls, values: dict[str, object], where: str = "config") -> LossWeights:
        """Build from a config table (e.g. TOML `[loss]`); unknown keys are refused by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{where}: unknown LossWeights field(s) {unknown}; known: {sorted(known)}")
        return cls(**values)  # type: ignore[arg-type]


@dataclass
class LossOutput:
    """The scalar to back-propagate and detached scalars for logging.

    parts: 'total', then for each computed term its unweighted value under the term's name
    ('imitation', 'jerk', 'curvature', 'collision') and its own parts as 'term/part'
    (e.g. 'imitation/ade', 'collision/min_clearance'). Skipped terms do not appear.
    """

    total: Tensor
    parts: dict[str, Tensor] = field(default_factory=dict)


class PlanningLoss(torch.nn.Module):
    """Weighted sum of the planning losses on a raw plan.

    forward(plan [B, T, 3] ego-frame centre poses at steps dt..T*dt, batch) -> LossOutput.
    Uses batch.target, target_mask (imitation), ego_state (jerk, curvature), agents_future and
    agents_future_mask (collision).
    """

    def __init__(
        self,
        weights: LossWeights = LossWeights(),
        params: VehicleParams = VehicleParams(),
        limits: Limits = Limits(),
        dt: float = 0.1,
    ) -> None:
        super().__init__()
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.weights = weights
        self.params = params
        self.limits = limits
        self.dt = float(dt)

    def forward(self, plan: Tensor, batch: Batch) -> LossOutput:
        expected = tuple(batch.target.shape)
        if tuple(plan.shape) != expected:
            raise ValueError(f"plan must have shape [B, T, 3] = {list(expected)} (batch.target), got {tuple(plan.shape)}")
        w = self.weights
        terms: dict[str, tuple[Tensor, dict[str, Tensor]]] = {}
        if w.imitation > 0:
            terms["imitation"] = imitation_loss(
                plan, batch.target, batch.target_mask, w.imitation_xy_weight, w.imitation_yaw_weight,
                w.time_decay, self.dt,
            )
        if w.jerk > 0 or w.curvature > 0:  # one derivative computation serves both terms
            d = plan_derivatives(plan, batch.ego_state, self.dt, self.params.wheelbase)
        if w.jerk > 0:
            terms["jerk"] = jerk_loss(
                plan, batch.ego_state, self.dt, w.jerk_mode, self.limits.max_abs_lon_jerk, self.params.wheelbase, d
            )
        if w.curvature > 0:
            terms["curvature"] = curvature_loss(
                plan, batch.ego_state, self.dt, w.curvature_mode, self.params.kappa_max, self.params.wheelbase, d
            )
        if w.collision > 0:
            terms["collision"] = collision_loss(
                plan, batch.agents_future, batch.agents_future_mask, self.params, w.ego_circles,
                w.collision_margin, w.collision_penalty, w.collision_reduction,  # type: ignore[arg-type]
            )
        total = plan.new_zeros(())
        parts: dict[str, Tensor] = {}
        for name, (value, sub) in terms.items():
            total = total + getattr(w, name) * value
            parts[name] = value.detach()
            parts.update({f"{name}/{key}": v.detach() for key, v in sub.items()})
        return LossOutput(total=total, parts={"total": total.detach(), **parts})
