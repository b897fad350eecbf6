"""Batch: padded float32 feature tensors with validity masks, the network's only input type."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

# Per-step ego features: x, y, cos(yaw), sin(yaw), vx, vy (ego frame at t0).
EGO_FEATURES = 6
# Per-point map features: x, y, unit tangent (dx, dy); FeatureConfig.route adds a fifth, the route flag.
MAP_FEATURES = 4
# Logged agent futures for the collision loss: x, y, yaw, length, width.
AGENT_FUTURE_FEATURES = 5
# The route path (Batch.route_path): points from the ego along the route's centre line, this far apart.
ROUTE_PATH_POINTS = 64
ROUTE_PATH_SPACING = 1.0


def straight_path(batch_size: int, points: int = ROUTE_PATH_POINTS, spacing: float = ROUTE_PATH_SPACING) -> torch.Tensor:
    """[B, R, 2] float32: straight ahead from the origin along +x (no route to follow)."""
    path = torch.zeros(batch_size, points, 2)
    path[..., 0] = torch.arange(points, dtype=torch.float32) * spacing
    return path


@dataclass
class Batch:
    """A batch of planning samples in the ego frame at t0 (ego at the origin facing +x).

    B samples, H history steps (the last one is t0), T future steps, N agents, M map elements,
    P points per element, Fa agent features (depends on the agent representation).
    """

    ego_history: torch.Tensor
    """[B, H, 6] float32: x, y, cos yaw, sin yaw, vx, vy."""
    ego_history_mask: torch.Tensor
    """[B, H] bool."""
    ego_state: torch.Tensor
    """[B, 4] float32 at t0: speed, longitudinal acceleration, yaw rate, steering-free curvature (1/m)."""
    agents: torch.Tensor
    """[B, N, H, Fa] float32: `bev` (x, y, cos yaw, sin yaw, vx, vy, length, width, type one-hot)
    or `image_boxes` (class, x_tl, y_tl, w, h in mosaic pixels)."""
    agents_mask: torch.Tensor
    """[B, N, H] bool."""
    agents_type: torch.Tensor
    """[B, N] int64 of AgentType (0 where padded)."""
    agents_future: torch.Tensor
    """[B, N, T, 5] float32: logged x, y, yaw, length, width (collision loss)."""
    agents_future_mask: torch.Tensor
    """[B, N, T] bool."""
    map_points: torch.Tensor
    """[B, M, P, Fm] float32: x, y, unit tangent dx, dy (Fm = 4), and the route flag (Fm = 5, 1 on the
    route's lanes) where the features have one."""
    map_mask: torch.Tensor
    """[B, M, P] bool."""
    map_type: torch.Tensor
    """[B, M] int64 of MapType (0 where padded)."""
    target: torch.Tensor
    """[B, T, 3] float32: the expert's future x, y, yaw."""
    target_mask: torch.Tensor
    """[B, T] bool."""
    route_path: torch.Tensor | None = None
    """[B, R, 2] float32: the path ahead along the route's lanes (boxplan.scene.features.route_path),
    from the ego at the origin, points ROUTE_PATH_SPACING apart by arc length; None: straight ahead
    along +x (`straight_path`), which is also what a sample with no route lane near the ego gets."""

    def __post_init__(self) -> None:
        b, h = self.ego_history.shape[:2]
        if self.route_path is None:
            self.route_path = straight_path(b).to(self.ego_history.device)
        n, t = self.agents_future.shape[1], self.target.shape[1]
        m, p = self.map_points.shape[1:3]
        fa = self.agents.shape[-1]
        fm = self.map_points.shape[-1] if self.map_points.shape[-1] in (MAP_FEATURES, MAP_FEATURES + 1) else MAP_FEATURES
        expected = {
            "ego_history": (b, h, EGO_FEATURES),
            "ego_history_mask": (b, h),
            "ego_state": (b, 4),
            "agents": (b, n, h, fa),
            "agents_mask": (b, n, h),
            "agents_type": (b, n),
            "agents_future": (b, n, t, AGENT_FUTURE_FEATURES),
            "agents_future_mask": (b, n, t),
            "map_points": (b, m, p, fm),
            "map_mask": (b, m, p),
            "map_type": (b, m),
            "target": (b, t, 3),
            "target_mask": (b, t),
            "route_path": (b, self.route_path.shape[1], 2),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Batch field '{name}' must have shape {list(shape)}, got {list(got)}")
        if self.route_path.shape[1] < 2:
            raise ValueError(f"Batch field 'route_path' needs at least 2 points ([B, R >= 2, 2]), got "
                             f"{list(self.route_path.shape)}")

    def __len__(self) -> int:
        return int(self.ego_history.shape[0])

    def to(self, device: torch.device | str) -> Batch:
        """A copy with every tensor on `device`."""
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def index(self, idx: slice | torch.Tensor) -> Batch:
        """The samples selected by `idx` along the batch dimension."""
        return Batch(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concat(batches: list[Batch]) -> Batch:
        """Concatenate batches with equal padding along the batch dimension."""
        return Batch(**{f.name: torch.cat([getattr(b, f.name) for b in batches]) for f in fields(Batch)})
