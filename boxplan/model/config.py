"""ModelConfig: the planner network's hyper-parameters, and the fixed scales of its inputs and outputs.

Input scales are constants, not statistics of a data set, so a checkpoint needs nothing but its config
to rebuild exactly the model that was trained:

- positions (ego, agents, map points):  divided by POSITION_SCALE = 50 m
- velocities (ego and `bev` agents):    divided by SPEED_SCALE = 10 m/s
- agent length and width (`bev`):       divided by SIZE_SCALE = 5 m
- mosaic box pixels (`image_boxes`):    divided by PIXEL_SCALE = 640 px (the paper's 640 x 640 mosaic)
- cos / sin of yaw, unit tangents and one-hot types are used as they are.

The network's raw outputs are multiplied by OUTPUT_SCALE = (50 m, 50 m, 1 rad) to give the plan, or,
with a kinematic `prior`, the residual added to the prior's rollout from the ego state at t0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from boxplan.checks import choice_field, float_field, int_field
from boxplan.scene.batch import MAP_FEATURES
from boxplan.scene.features import AGENT_REPRS, BEV_FEATURES, IMAGE_BOX_FEATURES

POSITION_SCALE = 50.0
SPEED_SCALE = 10.0
SIZE_SCALE = 5.0
PIXEL_SCALE = 640.0
OUTPUT_SCALE = (POSITION_SCALE, POSITION_SCALE, 1.0)

# The `bev` agent features that are scaled (x, y, cos, sin, vx, vy, length, width); the type one-hot
# that follows them is used as it is.
BEV_SCALES = (POSITION_SCALE, POSITION_SCALE, 1.0, 1.0, SPEED_SCALE, SPEED_SCALE, SIZE_SCALE, SIZE_SCALE)
# Ego history features (x, y, cos, sin, vx, vy) and map point features (x, y, tangent dx, dy).
EGO_SCALES = (POSITION_SCALE, POSITION_SCALE, 1.0, 1.0, SPEED_SCALE, SPEED_SCALE)
MAP_SCALES = (POSITION_SCALE, POSITION_SCALE, 1.0, 1.0)

READOUTS = ("sum", "max", "mean")
GNNS = ("pool", "learned_edges")
PRIORS = ("none", "constant_velocity", "constant_acceleration", "route")


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of PlannerNet (defaults: the paper's network).

    hidden:         width of the per-point features and of each element's descriptor (the paper: 256).
    gnn_layers:     local GNN layers over each element's points (the paper: 3).
    readout:        the element's final readout over its last GNN layer's valid points: `sum` (the
                    paper), `max` (Urban Driver, VectorNet) or `mean`.
    aggregate:      with `gnn = "pool"`, each layer's aggregate (the message to the next layer) over the
                    element's valid points, before the last layer: `max` (VectorNet's subgraph), `sum`
                    or `mean`. Checkpoints written before this field pooled with `readout` there, and
                    load so (boxplan.model.checkpoint).
    gnn:            the local GNN over an element's points: `pool` (VectorNet's subgraph: each layer's
                    message is the element pooled with `aggregate`) or `learned_edges` (a complete graph whose
                    edge weights are learned attention over the element's points, the paper's "no
                    pre-defined graph"; boxplan.model.gnn).
    heads:          attention heads; must divide `context`.
    context:        width of the attention output, the context vector (the paper: 128).
    horizon:        T, planned steps (80 = 8 s at 0.1 s).
    agent_repr:     `image_boxes` (the paper's input, FeatureConfig's default) or `bev` (see boxplan.scene.features).
    agent_features: Fa, the last axis of Batch.agents; must match `agent_repr`.
    box_classes:    number of detector classes in `image_boxes` features (the paper's 10).
    dropout:        dropout on the attention weights and in the head (0 = none, deterministic).
    map_features:   Fm, the last axis of Batch.map_points: 4, or 5 with the route flag (FeatureConfig.route).
    prior:          what the head's output is a residual to: `none` (the output is the plan itself),
                    the straight rollout of `constant_velocity` / `constant_acceleration` from
                    Batch.ego_state (x / y / yaw residual), or `route`: at constant velocity along
                    Batch.route_path, the route's centre line ahead (a residual along / across the path;
                    the path is built by FeatureConfig.route, else straight ahead). See boxplan.model.prior.
    cruise_speed:   m/s; above 0 the prior's speed rises toward it at prior.CRUISE_ACCEL where the ego
                    is slower (so a plan from standstill starts from a moving prior); 0: the ego's speed.
    max_lateral_accel: m/s^2; above 0 the `route` prior slows for the path's bends, to at most
                    sqrt(max_lateral_accel / |curvature|), braking ahead of them (prior.BEND_DECEL); 0: off.
    dt:             the plan's step in seconds (the prior's rollout).
    """

    hidden: int = 256
    gnn_layers: int = 3
    readout: str = "sum"
    aggregate: str = "max"
    gnn: str = "pool"
    heads: int = 8
    context: int = 128
    horizon: int = 80
    agent_repr: str = "image_boxes"
    agent_features: int = IMAGE_BOX_FEATURES
    box_classes: int = 10
    dropout: float = 0.0
    map_features: int = MAP_FEATURES
    prior: str = "none"
    cruise_speed: float = 0.0
    max_lateral_accel: float = 0.0
    dt: float = 0.1

    def __post_init__(self) -> None:
        for name in ("hidden", "gnn_layers", "heads", "context", "horizon", "agent_features", "box_classes"):
            int_field(self, name, low=1)
        if self.hidden % 2:
            raise ValueError(f"ModelConfig.hidden must be even (node and aggregate halves), got {self.hidden}")
        choice_field(self, "readout", READOUTS)
        choice_field(self, "aggregate", READOUTS)
        choice_field(self, "gnn", GNNS)
        choice_field(self, "agent_repr", AGENT_REPRS)
        float_field(self, "dropout", low=0.0, below=1.0)
        choice_field(self, "prior", PRIORS)
        float_field(self, "cruise_speed", low=0.0)
        float_field(self, "max_lateral_accel", low=0.0)
        float_field(self, "dt", above=0.0)
        choice_field(self, "map_features", (MAP_FEATURES, MAP_FEATURES + 1))  # x, y, tangent (, route flag)
        if self.context % self.heads:
            raise ValueError(
                f"ModelConfig.heads ({self.heads}) must divide ModelConfig.context ({self.context})"
            )
        if self.agent_repr == "bev" and self.agent_features < len(BEV_SCALES):
            raise ValueError(
                f"ModelConfig.agent_features must be at least {len(BEV_SCALES)} for `bev` agents "
                f"(x, y, cos, sin, vx, vy, length, width, type one-hot; {BEV_FEATURES} by default), "
                f"got {self.agent_features}"
            )
        if self.agent_repr == "image_boxes" and self.agent_features != IMAGE_BOX_FEATURES:
            raise ValueError(
                f"ModelConfig.agent_features must be {IMAGE_BOX_FEATURES} for `image_boxes` agents "
                f"(class, x_tl, y_tl, w, h), got {self.agent_features}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (safe for torch.load(weights_only=True) and JSON)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any], where: str = "model config") -> ModelConfig:
        """From `to_dict`'s layout; unknown keys are refused by name."""
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a table, got {d!r}")
        known = {f.name for f in fields(ModelConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
        d = dict(d)
        if "agent_features" not in d:  # it follows the representation
            d["agent_features"] = BEV_FEATURES if d.get("agent_repr") == "bev" else IMAGE_BOX_FEATURES
        try:
            return ModelConfig(**d)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from e
