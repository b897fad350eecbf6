"""Shared test helpers: where the real logs are, and small hand-made scenarios."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from boxplan.scene.scenario import AgentType, MapFeature, MapType, Scenario

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

# CI (.ci/run sets HYPOTHESIS_PROFILE=ci) draws the same examples on every run, so a submission's result
# never hangs on the draw; local runs explore new examples and replay their failures from .hypothesis/.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def one_thread():
    """Run a test on one torch thread (the cores are shared; OpenMP threads only slow small models)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real driving logs not found at {path} (they live beside the checkout in ../shared/data)")
    return path


def straight_scenario(
    steps: int = 120,
    speed: float = 10.0,
    yaw: float = 0.3,
    origin: tuple[float, float] = (100.0, -50.0),
    agents: int = 3,
    dt: float = 0.1,
) -> Scenario:
    """An ego driving straight at `speed` along `yaw`, agents ahead in the same lane at the same speed,
    a lane centre line and its two edges."""
    t = np.arange(steps) * dt
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    normal = np.array([-heading[1], heading[0]])
    ego_xy = np.asarray(origin) + np.outer(speed * t, heading)
    ego = np.column_stack([ego_xy, np.full(steps, yaw), np.tile(speed * heading, (steps, 1))])
    states = np.zeros((agents, steps, 5))
    for i in range(agents):
        states[i, :, :2] = ego_xy + (12.0 * (i + 1)) * heading
        states[i, :, 2] = yaw
        states[i, :, 3:] = speed * heading
    valid = np.ones((agents, steps), dtype=bool)
    length = speed * steps * dt + 200.0
    centre = np.asarray(origin) + np.outer(np.linspace(-50.0, length, 60), heading)
    features = (
        MapFeature("lane", MapType.LANE, centre),
        MapFeature("left", MapType.ROAD_EDGE, centre + 2.0 * normal),
        MapFeature("right", MapType.ROAD_EDGE, centre - 2.0 * normal),
    )
    area = np.vstack([centre + 2.0 * normal, (centre - 2.0 * normal)[::-1]])
    return Scenario(
        scenario_id="straight",
        source="tests",
        timestamps=t,
        ego=ego,
        ego_valid=np.ones(steps, dtype=bool),
        ego_size=np.array([4.8, 2.0]),
        agents=states,
        agents_valid=valid,
        agents_size=np.tile([4.5, 1.9], (agents, 1)),
        agents_type=np.full(agents, int(AgentType.CAR), dtype=np.int64),
        agent_ids=tuple(f"a{i}" for i in range(agents)),
        map_features=features,
        drivable_areas=(area,),
    )
