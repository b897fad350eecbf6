"""Small Batch builders for the loss tests: only the fields the losses read carry data."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from boxplan.scene.batch import Batch

HISTORY, MAP_ELEMENTS, MAP_POINTS, AGENT_FEATURES = 2, 1, 2, 8


def build_batch(
    target: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    ego_state: torch.Tensor | None = None,
    agents_future: torch.Tensor | None = None,
    agents_future_mask: torch.Tensor | None = None,
) -> Batch:
    """A Batch around target [B, T, 3]; unused fields are zeros (False masks) of the right shapes.

    Missing loss inputs default to: every target step available, ego_state zeros, one masked agent.
    """
    b, t, _ = target.shape
    dtype = target.dtype
    if agents_future is None:
        agents_future = torch.zeros(b, 1, t, 5, dtype=dtype)
        agents_future_mask = torch.zeros(b, 1, t, dtype=torch.bool)
    elif agents_future_mask is None:
        agents_future_mask = torch.ones(agents_future.shape[:3], dtype=torch.bool)
    n = agents_future.shape[1]
    return Batch(
        ego_history=torch.zeros(b, HISTORY, 6, dtype=dtype),
        ego_history_mask=torch.zeros(b, HISTORY, dtype=torch.bool),
        ego_state=torch.zeros(b, 4, dtype=dtype) if ego_state is None else ego_state,
        agents=torch.zeros(b, n, HISTORY, AGENT_FEATURES, dtype=dtype),
        agents_mask=torch.zeros(b, n, HISTORY, dtype=torch.bool),
        agents_type=torch.zeros(b, n, dtype=torch.int64),
        agents_future=agents_future,
        agents_future_mask=agents_future_mask,
        map_points=torch.zeros(b, MAP_ELEMENTS, MAP_POINTS, 4, dtype=dtype),
        map_mask=torch.zeros(b, MAP_ELEMENTS, MAP_POINTS, dtype=torch.bool),
        map_type=torch.zeros(b, MAP_ELEMENTS, dtype=torch.int64),
        target=target,
        target_mask=torch.ones(b, t, dtype=torch.bool) if target_mask is None else target_mask,
    )


@pytest.fixture
def make_batch() -> Callable[..., Batch]:
    """The `build_batch` factory as a fixture."""
    return build_batch


def build_straight_plan(steps: int, speed: float, dt: float = 0.1, accel: float = 0.0, batch: int = 1) -> torch.Tensor:
    """Centre poses [B, T, 3] driving along +x from the origin: x = v t + a t^2 / 2 at t = dt..T*dt."""
    t = torch.arange(1, steps + 1, dtype=torch.float64) * dt
    x = speed * t + 0.5 * accel * t * t
    plan = torch.stack((x, torch.zeros_like(x), torch.zeros_like(x)), dim=-1)
    return plan.expand(batch, steps, 3).clone()


@pytest.fixture
def straight_plan() -> Callable[..., torch.Tensor]:
    """The `build_straight_plan` factory as a fixture."""
    return build_straight_plan
