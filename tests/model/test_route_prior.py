"""The route prior (ModelConfig.prior = "route"): the rollout along Batch.route_path, worked by hand."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from boxplan.model import PlannerNet, random_batch
from boxplan.model.augment import mirror
from boxplan.model.prior import CRUISE_ACCEL, along_path, apply_prior, distance_profile, kinematic_prior
from boxplan.scene.batch import straight_path
from tests.model.helpers import tiny_config

T, DT = 80, 0.1


def _quarter_turn(radius: float, n: int = 2000) -> torch.Tensor:
    """[1, n + 40, 2]: a left quarter circle about (0, radius) from the origin, then 40 m north."""
    a = np.linspace(0.0, np.pi / 2, n)
    arc = np.column_stack([radius * np.sin(a), radius * (1.0 - np.cos(a))])
    north = np.column_stack([np.full(40, radius), radius + np.arange(1, 41, dtype=float)])
    return torch.tensor(np.vstack([arc, north]), dtype=torch.float64)[None]


def _state(speed: float) -> torch.Tensor:
    return torch.tensor([[speed, 0.0, 0.0, 0.0]], dtype=torch.float64)


def test_a_straight_route_gives_the_straight_rollout_and_the_same_residual() -> None:
    state = torch.tensor([[8.0, 0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [15.0, -1.0, 0.1, 0.01]])
    path = straight_path(3)
    straight = kinematic_prior(state, T, DT, "constant_velocity")
    torch.testing.assert_close(kinematic_prior(state, T, DT, "route", path), straight)
    residual = torch.randn(3, T, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(apply_prior(residual, state, DT, "route", path),
                               apply_prior(residual, state, DT, "constant_velocity"), atol=1e-5, rtol=0)


def test_on_a_quarter_turn_the_rollout_is_on_the_arc_at_arc_length_v_t() -> None:
    r, v = 20.0, 5.0
    out = kinematic_prior(_state(v), T, DT, "route", _quarter_turn(r))[0]
    t = torch.arange(1, T + 1, dtype=torch.float64) * DT
    s = v * t
    on = s < np.pi / 2 * r  # the first 31.4 m, on the arc
    want = torch.stack([r * torch.sin(s / r), r * (1 - torch.cos(s / r)), s / r], dim=-1)
    torch.testing.assert_close(out[on], want[on], atol=1e-3, rtol=0)
    # Then north along x = r: 40 m at 8 s is 8.6 m past the arc's end.
    torch.testing.assert_close(out[-1], torch.tensor([r, r + 40.0 - np.pi / 2 * r, np.pi / 2], dtype=torch.float64),
                               atol=1e-3, rtol=0)


def test_the_residual_moves_the_plan_along_and_across_the_path() -> None:
    """On the arc: +2 m along is 2 m further on the arc; +1 m across (to the left, toward the centre)
    is on the circle of radius r - 1 at the same angle; a heading residual adds to the path's."""
    r, v = 20.0, 5.0
    path, s = _quarter_turn(r), torch.full((1, 1), 10.0, dtype=torch.float64)
    along = along_path(path, s, torch.tensor([[[2.0, 0.0, 0.0]]], dtype=torch.float64))[0, 0]
    torch.testing.assert_close(along, torch.tensor([r * np.sin(0.6), r * (1 - np.cos(0.6)), 0.6], dtype=torch.float64),
                               atol=1e-3, rtol=0)
    across = along_path(path, s, torch.tensor([[[0.0, 1.0, 0.1]]], dtype=torch.float64))[0, 0]
    torch.testing.assert_close(across, torch.tensor([(r - 1) * np.sin(0.5), r - (r - 1) * np.cos(0.5), 0.6],
                                                    dtype=torch.float64), atol=1e-3, rtol=0)
    # Braking: a residual of -v t along holds the plan at the start, and it stays on the path.
    stop = apply_prior(torch.cat([-(torch.arange(1, T + 1) * DT * v).view(1, T, 1).double(),
                                  torch.zeros(1, T, 2, dtype=torch.float64)], -1), _state(v), DT, "route", path)
    torch.testing.assert_close(stop[0, :, :2], torch.zeros(T, 2, dtype=torch.float64), atol=1e-5, rtol=0)


def test_mirroring_commutes_with_the_route_prior() -> None:
    """The plan of the mirrored batch is the mirrored plan (y and yaw negated), residual and all."""
    batch = random_batch(4, agents=3, map_elements=4, history=6, points=5, horizon=T, seed=1)
    a = np.linspace(0.0, 1.2, 64)[None, :, None]
    curve = torch.tensor(np.concatenate([25 * np.sin(a), 25 * (1 - np.cos(a))], -1).repeat(4, 0), dtype=torch.float32)
    batch = replace(batch, route_path=curve)
    residual = torch.randn(4, T, 3, generator=torch.Generator().manual_seed(3))
    flipped = mirror(batch, torch.ones(4, dtype=torch.bool), "bev")
    plan = apply_prior(residual, batch.ego_state, DT, "route", batch.route_path)
    mirrored = apply_prior(residual * torch.tensor([1.0, -1.0, -1.0]), flipped.ego_state, DT, "route", flipped.route_path)
    torch.testing.assert_close(mirrored, plan * torch.tensor([1.0, -1.0, -1.0]), atol=1e-4, rtol=0)


def test_an_untrained_network_with_the_route_prior_plans_the_rollout() -> None:
    batch = random_batch(3, agents=3, map_elements=4, history=6, points=5, horizon=20, seed=4)
    a = np.linspace(0.0, 1.0, 64)[None, :, None]
    batch = replace(batch, route_path=torch.tensor(
        np.concatenate([30 * np.sin(a), -30 * (1 - np.cos(a))], -1).repeat(3, 0), dtype=torch.float32))
    net = PlannerNet(tiny_config(prior="route")).eval()
    with torch.no_grad():
        plan = net(batch)
    torch.testing.assert_close(plan, kinematic_prior(batch.ego_state, 20, DT, "route", batch.route_path))
    assert torch.all(plan[:, -1, 1] < 0)  # it turns right with the path


def test_the_route_prior_needs_a_path() -> None:
    with pytest.raises(ValueError, match="route path"):
        kinematic_prior(_state(3.0), T, DT, "route")


def test_a_cruise_speed_gets_the_prior_going_from_standstill() -> None:
    """From rest toward 10 m/s at CRUISE_ACCEL (1 m/s^2): s = t^2 / 2, 32 m at 8 s; a faster ego keeps
    its speed; 0 (off) keeps a standing ego standing."""
    state = torch.tensor([[0.0, 0.0, 0.0, 0.0], [12.0, 0.0, 0.0, 0.0], [8.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    s = distance_profile(state, T, DT, "route", cruise_speed=10.0)
    t = torch.arange(1, T + 1, dtype=torch.float64) * DT
    torch.testing.assert_close(s[0], 0.5 * CRUISE_ACCEL * t**2)
    torch.testing.assert_close(s[1], 12.0 * t)
    # 8 -> 10 m/s in 2 s (18 m), then 10 m/s: 18 + 60 m at 8 s.
    assert s[2, -1].item() == pytest.approx(18.0 + 60.0)
    assert torch.all(distance_profile(state, T, DT, "constant_velocity")[0] == 0)


def _bend_path(radius: float, straight: float) -> torch.Tensor:
    """[1, 64, 2]: `straight` m along +x, then a left turn of `radius`, 1 m apart."""
    from boxplan.scene.features import _resample_ahead

    a = np.linspace(0.0, np.pi / 2, 400)
    arc = np.column_stack([straight + radius * np.sin(a), radius * (1.0 - np.cos(a))])
    line = np.vstack([np.column_stack([np.linspace(0.0, straight, 50), np.zeros(50)]), arc[1:]])
    return torch.tensor(_resample_ahead(line, 64, 1.0), dtype=torch.float64)[None]


def test_the_bend_limited_prior_slows_to_the_lateral_limit_before_the_bend() -> None:
    """15 m/s toward a 20 m bend 30 m ahead with 2 m/s^2 allowed: at most sqrt(2 * 20) = 6.32 m/s on
    the bend, braking at BEND_DECEL before it (v^2 <= 6.32^2 + 2 * 1.5 * distance to the bend)."""
    from boxplan.model.prior import BEND_DECEL, bend_limited_distance

    s = bend_limited_distance(_state(15.0), _bend_path(20.0, 30.0), T, DT, max_lateral_accel=2.0)[0]
    v = torch.diff(s, prepend=torch.zeros(1, dtype=s.dtype)) / DT  # mean speed of each step
    # On the bend, away from the curvature's 5 m averaging window at its ends (the path's chords give
    # the curvature to 1e-4).
    on_bend = (s > 33.0) & (s < 56.0)
    assert on_bend.sum() > 10
    torch.testing.assert_close(v[on_bend], torch.full_like(v[on_bend], np.sqrt(2.0 * 20.0)), atol=2e-3, rtol=0)
    # Before it, each step's speed is within the braking envelope of the bend's full curvature (at 32 m,
    # past the averaging window) to within one step of travel (2 m); the first step drops at once
    # from 15 m/s onto it.
    start = s[:-1]
    before = start < 25.0
    envelope = 2.0 * 20.0 + 2 * BEND_DECEL * (32.0 + 2.0 - start[before])
    assert torch.all(v[1:][before] ** 2 <= envelope + 1e-6)
    assert v[0] < 15.0
    assert torch.all(torch.diff(v[s < 33.0]) <= 0)  # it only slows down up to the bend
    assert v[-1] > v[on_bend].max() + 0.1  # and speeds up again where the path straightens past 61 m


def test_the_bend_limit_leaves_a_straight_route_at_constant_velocity() -> None:
    from boxplan.model.prior import bend_limited_distance

    t = torch.arange(1, T + 1, dtype=torch.float64) * DT
    s = bend_limited_distance(_state(12.0), straight_path(1).double(), T, DT, max_lateral_accel=1.0)
    torch.testing.assert_close(s[0], 12.0 * t)
    with_cruise = bend_limited_distance(_state(0.0), straight_path(1).double(), T, DT, 1.0, cruise_speed=10.0)
    torch.testing.assert_close(with_cruise[0], distance_profile(_state(0.0), T, DT, "route", 10.0)[0])
    # The network's prior follows ModelConfig.max_lateral_accel.
    got = kinematic_prior(_state(15.0), T, DT, "route", _bend_path(20.0, 30.0), max_lateral_accel=2.0)
    assert got[0, -1, 0] < kinematic_prior(_state(15.0), T, DT, "route", _bend_path(20.0, 30.0))[0, -1, 0]


def test_the_route_prior_refuses_a_cache_without_the_route_and_the_config_checks_its_speeds(tmp_path) -> None:
    from boxplan.model import BatchDataset, ModelConfig, train
    from boxplan.scene.features import FeatureConfig
    from boxplan.scene.samples import SampleConfig
    from tests.model.helpers import training_case

    config, data = training_case(model=tiny_config(prior="route"))

    class Cache(BatchDataset):
        def __init__(self, batch, feature_config):
            super().__init__(batch)
            self.config = feature_config

    plain = FeatureConfig(SampleConfig(future_steps=20), agent_repr="bev")
    with pytest.raises(ValueError, match="route = true"):
        train(config, Cache(data.batch, plain), tmp_path, progress=False)
    for bad in (dict(cruise_speed=-1.0), dict(max_lateral_accel=float("nan")), dict(prior="route_ahead")):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ModelConfig(**bad)
    loaded = ModelConfig.from_dict({"prior": "route", "cruise_speed": 8, "max_lateral_accel": 1})
    assert (loaded.cruise_speed, loaded.max_lateral_accel) == (8.0, 1.0)
