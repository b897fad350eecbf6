"""Kinematic priors, mirroring, start perturbation and history dropout (boxplan.model.prior, augment)."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from boxplan.model import PlannerNet, TrainConfig, random_batch, train
from boxplan.model.augment import augment, drop_history, mirror, perturb_start
from boxplan.model.prior import MAX_PRIOR_ACCEL, kinematic_prior
from boxplan.scene.batch import Batch
from tests.model.helpers import tiny_config, training_case


def _batch(**kw) -> Batch:
    return random_batch(6, agents=4, map_elements=5, history=6, points=5, horizon=20, seed=2, **kw)


def _same(a: Batch, b: Batch) -> None:
    for f in fields(Batch):
        torch.testing.assert_close(getattr(a, f.name), getattr(b, f.name), rtol=0, atol=1e-5, msg=f.name)


def test_constant_velocity_prior_goes_straight_on_at_the_speed() -> None:
    state = torch.tensor([[10.0, 2.0, 0.1, 0.01], [-0.3, 0.0, 0.0, 0.0]])
    out = kinematic_prior(state, horizon=5, dt=0.1, kind="constant_velocity")
    t = torch.arange(1, 6) * 0.1
    torch.testing.assert_close(out[0, :, 0], 10.0 * t)
    assert torch.all(out[1] == 0) and torch.all(out[:, :, 1:] == 0)  # never backwards, never sideways


def test_constant_acceleration_prior_stops_and_clips() -> None:
    state = torch.tensor([[4.0, -2.0, 0.0, 0.0], [0.0, 10.0, 0.0, 0.0]])
    out = kinematic_prior(state, horizon=40, dt=0.1, kind="constant_acceleration")
    # 4 m/s braking at 2 m/s^2 stops after 2 s, 4 m on: s(1 s) = 4 - 1 = 3 m, then held at 4 m.
    assert out[0, 9, 0].item() == pytest.approx(3.0)
    assert torch.allclose(out[0, 19:, 0], torch.tensor(4.0))
    # From rest at 10 m/s^2 (a noisy fit) the prior accelerates at MAX_PRIOR_ACCEL only.
    assert out[1, -1, 0].item() == pytest.approx(0.5 * MAX_PRIOR_ACCEL * 4.0**2, rel=1e-5)
    assert torch.all(kinematic_prior(state, 40, 0.1, "none") == 0)


@pytest.mark.parametrize("kind", ["constant_velocity", "constant_acceleration"])
def test_prior_plus_a_zero_residual_is_the_rollout(kind: str) -> None:
    """The head starts at zero: an untrained network with a prior plans the prior's rollout."""
    batch = _batch()
    net = PlannerNet(tiny_config(prior=kind)).eval()
    with torch.no_grad():
        plan = net(batch)
    torch.testing.assert_close(plan, kinematic_prior(batch.ego_state, 20, 0.1, kind))
    assert plan[:, -1, 0].abs().max() > 1.0  # it moves


def test_mirroring_twice_is_identity_and_mirrors_the_target() -> None:
    batch = _batch()
    chosen = torch.tensor([True, False, True, True, False, False])
    once = mirror(batch, chosen, "bev")
    _same(mirror(once, chosen, "bev"), batch)
    torch.testing.assert_close(once.target[chosen, :, 1], -batch.target[chosen, :, 1])
    torch.testing.assert_close(once.target[chosen, :, 2], -batch.target[chosen, :, 2])
    torch.testing.assert_close(once.target[chosen, :, 0], batch.target[chosen, :, 0])
    torch.testing.assert_close(once.map_points[chosen][..., 1], -batch.map_points[chosen][..., 1])
    torch.testing.assert_close(once.ego_state[chosen, 2], -batch.ego_state[chosen, 2])
    _same(once.index(~chosen), batch.index(~chosen))


def test_mirrored_scene_is_the_mirror_image() -> None:
    """An agent at (5, 2) heading 0.5 rad to the left, moving left, becomes one at (5, -2) heading and moving right."""
    batch = _batch()
    a = batch.agents.clone()
    a[0, 0, -1, :6] = torch.tensor([5.0, 2.0, np.cos(0.5), np.sin(0.5), 3.0, 1.0], dtype=torch.float32)
    batch = replace(batch, agents=a)
    got = mirror(batch, torch.ones(6, dtype=torch.bool), "bev").agents[0, 0, -1, :6]
    torch.testing.assert_close(got, torch.tensor([5.0, -2.0, np.cos(0.5), -np.sin(0.5), 3.0, -1.0], dtype=torch.float32))


def test_zero_perturbation_is_identity() -> None:
    batch = _batch()
    _same(perturb_start(batch, torch.zeros(6), torch.zeros(6), 3.0, 0.1), batch)


def test_perturbed_start_moves_the_world_and_recovers_onto_the_logged_path() -> None:
    batch = _batch()
    offset, yaw = torch.full((6,), 1.0), torch.full((6,), 0.1)
    out = perturb_start(batch, offset, yaw, recovery_s=1.0, dt=0.1)
    _same(replace(out, agents=batch.agents, agents_future=batch.agents_future, map_points=batch.map_points,
                  target=batch.target, route_path=batch.route_path), batch)  # the ego's own inputs are untouched
    # A map point at (x, y) in the old frame is at R(-yaw) (x, y - 1) in the displaced ego's frame.
    x, y = batch.map_points[0, 0, 0, :2]
    c, s = np.cos(0.1), np.sin(0.1)
    want = torch.tensor([c * x + s * (y - 1.0), -s * x + c * (y - 1.0)])
    torch.testing.assert_close(out.map_points[0, 0, 0, :2], want)
    rx, ry = batch.route_path[0, 7]  # the route path moves with the map
    torch.testing.assert_close(out.route_path[0, 7], torch.tensor([c * rx + s * (ry - 1.0), -s * rx + c * (ry - 1.0)]))
    # After the recovery (1 s) the target is the logged future, rigidly moved into the new frame.
    fx, fy = batch.target[0, 15, :2]
    torch.testing.assert_close(out.target[0, 15, :2], torch.tensor([c * fx + s * (fy - 1.0), -s * fx + c * (fy - 1.0)]))
    torch.testing.assert_close(out.target[0, 15, 2], batch.target[0, 15, 2] - 0.1)
    # At the start it begins where the displaced ego is, not where the logged ego was.
    # At the start it begins where the displaced ego is (one step at up to 15 m/s from the origin, its
    # heading), not 1 m to the side where the logged ego was.
    assert torch.all(torch.hypot(*out.target[:, 0, :2].T) < 0.1 * 15.0 + 0.05)
    assert torch.all((out.target[:, 0, 2] - batch.target[:, 0, 2]).abs() < 0.01)


def test_history_dropout_keeps_only_t0() -> None:
    batch = _batch()
    chosen = torch.tensor([True, False, False, True, False, False])
    out = drop_history(batch, chosen)
    assert not out.ego_history_mask[chosen, :-1].any() and out.ego_history_mask[chosen, -1].all()
    assert torch.all(out.ego_history[chosen, :-1] == 0)
    torch.testing.assert_close(out.ego_history[:, -1], batch.ego_history[:, -1])
    _same(out.index(~chosen), batch.index(~chosen))


def test_augment_is_deterministic_for_a_generator_and_leaves_its_input() -> None:
    batch = _batch()
    before = {f.name: getattr(batch, f.name).clone() for f in fields(Batch)}
    kw = dict(mirror_p=0.5, perturb_p=0.5, history_dropout=0.5, agent_repr="bev")
    a = augment(batch, torch.Generator().manual_seed(1), **kw)
    b = augment(batch, torch.Generator().manual_seed(1), **kw)
    _same(a, b)
    for name, value in before.items():
        assert torch.equal(getattr(batch, name), value), name
    assert not torch.equal(a.target, batch.target)


def test_train_config_checks_the_augmentation_fields() -> None:
    for bad in (dict(mirror=1.5), dict(perturb=-0.1), dict(history_dropout=2.0), dict(recovery_s=0.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrainConfig(**bad)
    assert TrainConfig.from_dict({"train": {"mirror": 0.5}}).mirror == 0.5


def test_training_with_every_lever_learns(tmp_path) -> None:
    config, data = training_case(epochs=4, mirror=0.5, perturb=0.5, history_dropout=0.3,
                                 model=tiny_config(prior="constant_velocity"))
    result = train(config, data, tmp_path, progress=False)
    losses = result.step_losses
    assert np.mean(losses[-3:]) < np.mean(losses[:3])


def test_a_model_expecting_the_route_flag_refuses_a_batch_without_it() -> None:
    with pytest.raises(ValueError, match="map_points"):
        PlannerNet(tiny_config(map_features=5))(_batch())


def _mirrored_world(scenario):
    """The same drive reflected in the world's x axis (y -> -y, headings and lateral velocities negated)."""
    from boxplan.scene.scenario import MapFeature

    def states(a):
        out = a.copy()
        out[..., 1], out[..., 2], out[..., 4] = -a[..., 1], -a[..., 2], -a[..., 4]
        return out

    def points(p):
        return None if p is None else p * np.array([1.0, -1.0])

    features = tuple(MapFeature(f.id, f.type, points(f.polyline), points(f.polygon), f.speed_limit) for f in scenario.map_features)
    return replace(scenario.with_tracks(ego=states(scenario.ego), agents=states(scenario.agents)),
                   map_features=features, drivable_areas=tuple(points(a) for a in scenario.drivable_areas))


def test_mirroring_image_boxes_is_the_batch_of_the_mirrored_world() -> None:
    """A scene with cars ahead, ahead-left and beside-right, as perfect mosaic boxes: the mirrored
    batch is the batch of the mirrored world (boxes flipped in the mosaic, cells swapped)."""
    from boxplan.perception.detection_model import DetectionModelConfig
    from boxplan.scene.features import FeatureConfig, collate
    from boxplan.scene.samples import build_sample
    from tests.conftest import straight_scenario

    log = straight_scenario(agents=3, yaw=0.0, origin=(0.0, 0.0))
    agents = log.agents.copy()
    agents[1, :, :2] += [-4.0, 3.5]  # 20 m ahead, one lane to the left
    agents[2, :, :2] += [-34.0, -4.0]  # 2 m ahead of the ego's centre, beside it on the right
    log = log.with_tracks(agents=agents)
    perfect = FeatureConfig(detector=DetectionModelConfig(enabled=False))
    batch = collate([build_sample(log, 30)], perfect)
    expected = collate([build_sample(_mirrored_world(log), 30)], perfect)
    assert batch.agents_mask[0, :, -1].sum() == 3  # all three in view
    got = mirror(batch, torch.ones(1, dtype=torch.bool), "image_boxes")
    for f in fields(Batch):
        torch.testing.assert_close(getattr(got, f.name), getattr(expected, f.name), rtol=0, atol=2e-3, msg=f.name)
    assert not torch.equal(got.agents, batch.agents)
    _same(mirror(got, torch.ones(1, dtype=torch.bool), "image_boxes"), batch)


def test_start_perturbation_needs_bev_agents() -> None:
    with pytest.raises(ValueError, match="bev"):
        augment(_batch(), torch.Generator().manual_seed(0), perturb_p=0.5, agent_repr="image_boxes")
