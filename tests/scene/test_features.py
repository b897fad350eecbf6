import numpy as np
import pytest
import torch

from boxplan.scene.features import FeatureConfig, collate
from boxplan.scene.samples import (
    SampleConfig,
    build_sample,
    densify,
    iter_samples,
    resample,
    valid_t0_indices,
)
from boxplan.scene.scenario import MapType
from tests.conftest import straight_scenario


def one_batch():
    s = straight_scenario()
    return collate([build_sample(s, 20), build_sample(s, 30)], FeatureConfig(agent_repr="bev"))


def test_sliding_windows_cover_every_valid_t0():
    s = straight_scenario(steps=120)
    t0 = valid_t0_indices(s, SampleConfig())
    assert t0.tolist() == list(range(20, 40))  # 20 history steps before, 80 after
    assert valid_t0_indices(s, SampleConfig(window_stride=7)).tolist() == [20, 27, 34]
    assert len(valid_t0_indices(straight_scenario(steps=100), SampleConfig())) == 0


def test_invalid_ego_step_removes_windows_through_it():
    from dataclasses import replace

    s = straight_scenario(steps=120)
    valid = s.ego_valid.copy()
    valid[60] = False
    t0 = valid_t0_indices(replace(s, ego_valid=valid), SampleConfig())
    assert len(t0) == 0  # every window of 101 steps in 120 covers step 60


def test_sample_in_ego_frame_known_answers():
    s = straight_scenario(speed=10.0, yaw=0.3)
    smp = build_sample(s, 25)
    # ego at the origin facing +x; history behind, future ahead, at 1 m per 0.1 s
    np.testing.assert_allclose(smp.ego_history[-1, :3], 0.0, atol=1e-9)
    np.testing.assert_allclose(smp.ego_history[:, 0], -np.arange(20, -1, -1) * 1.0, atol=1e-9)
    np.testing.assert_allclose(smp.expert_future[:, 0], np.arange(1, 81) * 1.0, atol=1e-9)
    np.testing.assert_allclose(smp.expert_future[:, 1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(smp.ego_history[-1, 3:], [10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(smp.agents_history[:, -1, 0], [12.0, 24.0, 36.0], atol=1e-9)
    assert smp.agents_future.shape == (3, 80, 5) and smp.agents_future_valid.all()


def test_agents_limited_by_radius_and_count():
    s = straight_scenario(agents=6)  # agents at 12, 24, ..., 72 m
    assert build_sample(s, 20).agents_history.shape[0] == 4  # within 50 m
    smp = build_sample(s, 20, SampleConfig(max_agents=2))
    np.testing.assert_allclose(smp.agents_history[:, -1, 0], [12.0, 24.0], atol=1e-9)


def test_map_cropped_to_radius_and_resampled_evenly():
    smp = build_sample(straight_scenario(), 30, SampleConfig(map_radius=30.0, map_points=11))
    assert smp.map_types.tolist()[0] == MapType.LANE  # the centre line is nearest
    lane = smp.map_polylines[0]
    assert np.abs(lane[:, 0]).max() <= 30.0 + 1e-9
    steps = np.hypot(*np.diff(lane, axis=0).T)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-6)
    np.testing.assert_allclose(smp.map_polylines[1:, :, 1].__abs__(), 2.0, atol=1e-9)  # the two edges


def test_densify_and_resample():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    d = densify(line, 2.0)
    assert len(d) == 6 and np.hypot(*np.diff(d, axis=0).T).max() <= 2.0 + 1e-12
    r = resample(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]), 5)
    np.testing.assert_allclose(r, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]], atol=1e-12)


def test_features_and_ego_state():
    b = one_batch()
    assert b.agents.shape == (2, 3, 21, FeatureConfig(agent_repr="bev").agent_features)
    torch.testing.assert_close(b.ego_state[:, 0], torch.tensor([10.0, 10.0]))
    assert b.ego_state[:, 1:].abs().max() < 1e-4  # no acceleration, no turning
    # bev: cos/sin of the agents' relative yaw (0) and their one-hot type sum to 1
    torch.testing.assert_close(b.agents[..., 2], torch.ones(2, 3, 21))
    torch.testing.assert_close(b.agents[..., 8:].sum(-1), torch.ones(2, 3, 21))
    # map tangents are unit vectors along the road
    torch.testing.assert_close(b.map_points[..., 2], torch.ones_like(b.map_points[..., 2]))


def test_collate_pads_and_masks():
    from dataclasses import replace

    s = straight_scenario(agents=3)
    few = replace(s, agents=s.agents[:1], agents_valid=s.agents_valid[:1], agents_size=s.agents_size[:1],
                  agents_type=s.agents_type[:1], agent_ids=s.agent_ids[:1])
    b = collate([build_sample(s, 20), build_sample(few, 20)])
    assert b.agents.shape[1] == 3
    assert b.agents_mask[1, 1:].any().item() is False and b.agents_mask[1, 0].all()
    assert (b.agents[1, 1:] == 0).all()


def test_no_agents_and_empty_map_still_collate():
    from dataclasses import replace

    s = straight_scenario(agents=0)
    s = replace(s, map_features=(), drivable_areas=())
    b = collate(list(iter_samples(s))[:2])
    assert b.agents.shape[1] == 1 and not b.agents_mask.any()
    assert b.map_points.shape[1] == 1 and not b.map_mask.any()


def test_wrong_step_size_is_refused():
    from boxplan.scene.scenario import ScenarioError

    s = straight_scenario(dt=0.2)
    with pytest.raises(ScenarioError, match="dt = 0.1"):
        build_sample(s, 20)


def test_agent_repr_is_checked():
    config = FeatureConfig(agent_repr="image_boxes")
    assert config.agent_features == 5
    with pytest.raises(ValueError, match="agent_repr"):
        FeatureConfig(agent_repr="lidar")


def test_far_element_skipping_changes_nothing():
    from dataclasses import replace

    from boxplan.scene.frames import ego_from_world
    from boxplan.scene.samples import MapIndex, _nearest_map
    from tests.conftest import SHARED_DATA

    scenarios = [straight_scenario(steps=150)]
    if (SHARED_DATA / "scenarionet" / "nuscenes_0").exists():
        from boxplan.scene.readers import read_scenarios

        scenarios += read_scenarios(SHARED_DATA / "scenarionet" / "nuscenes_0")
    for s in scenarios:
        index = MapIndex.build(s, SampleConfig().map_types)
        every = replace(index, radii=np.full_like(index.radii, np.inf))  # no element skipped
        for k in (0, 60, 149):
            e_from_w = ego_from_world(*s.ego[k, :3])
            for config in (SampleConfig(), SampleConfig(map_radius=5.0)):
                a, b = _nearest_map(index, e_from_w, config), _nearest_map(every, e_from_w, config)
                for x, y in zip(a, b):
                    np.testing.assert_array_equal(x, y)


def _with_ego_history(poses: np.ndarray, valid: np.ndarray | None = None):
    """A sample of the straight scenario whose ego history is `poses` [H, 3] (velocity columns 0)."""
    from dataclasses import replace

    sample = build_sample(straight_scenario(), 20)
    history = np.zeros((len(poses), 5))
    history[:, :3] = poses
    return replace(sample, ego_history=history, ego_history_valid=np.ones(len(poses), bool) if valid is None else valid)


def test_ego_state_is_exact_for_constant_acceleration_and_a_circle():
    from boxplan.scene.features import ego_state

    t = (np.arange(21) - 20) * 0.1  # t0 = 0 last
    v0, a = 8.0, -2.5  # speed and acceleration at t0
    straight = np.stack([v0 * t + 0.5 * a * t**2, np.zeros(21), np.zeros(21)], axis=-1)
    np.testing.assert_allclose(ego_state(_with_ego_history(straight), 0.1), [v0, a, 0.0, 0.0], atol=1e-9)
    # A circle of radius 20 m at 10 m/s, turning left: its chord speed, yaw rate 0.5 rad/s, curvature 1/20.
    w, r = 0.5, 20.0
    circle = np.stack([r * np.sin(w * t), r * (1 - np.cos(w * t)), w * t], axis=-1)
    chord = 2 * r * np.sin(w * 0.1 / 2) / 0.1
    speed, accel, yaw_rate, curvature = ego_state(_with_ego_history(circle), 0.1)
    np.testing.assert_allclose([speed, accel, yaw_rate], [chord, 0.0, w], atol=1e-9)
    assert curvature == pytest.approx(1 / r, rel=1e-3)


def test_ego_state_is_robust_to_jittered_poses():
    """Pose jitter of 2 cm (as logged poses have) moves the fitted acceleration by well under 1 m/s^2,
    where the last finite difference of the same poses is off by several m/s^2."""
    from boxplan.kinematics import trajectory_derivatives
    from boxplan.scene.features import ego_state

    t = (np.arange(21) - 20) * 0.1
    clean = np.stack([10.0 * t + 0.5 * t**2, np.zeros(21), np.zeros(21)], axis=-1)  # a = 1 m/s^2
    rng = np.random.default_rng(0)
    fitted, differenced = [], []
    for _ in range(200):
        poses = clean.copy()
        poses[:, :2] += rng.normal(0.0, 0.02, (21, 2))
        fitted.append(ego_state(_with_ego_history(poses), 0.1)[1] - 1.0)
        differenced.append(trajectory_derivatives(poses, 0.1).accel_lon[-1] - 1.0)
    assert np.max(np.abs(fitted)) < 1.0
    assert np.percentile(np.abs(differenced), 90) > 5.0


def test_ego_state_fits_only_the_valid_tail():
    """Poses before an invalid step are not used: a jump there changes nothing; under 3 valid poses the
    logged speed is taken, with no acceleration or turning."""
    from boxplan.scene.features import ego_state

    t = (np.arange(21) - 20) * 0.1
    poses = np.stack([6.0 * t, np.zeros(21), np.zeros(21)], axis=-1)
    valid = np.ones(21, bool)
    valid[15] = False
    jumped = poses.copy()
    jumped[:15, 0] -= 30.0
    np.testing.assert_allclose(ego_state(_with_ego_history(jumped, valid), 0.1), [6.0, 0.0, 0.0, 0.0], atol=1e-9)
    short = _with_ego_history(poses, np.arange(21) >= 19)
    short.ego_history[-1, 3:5] = (3.0, 4.0)
    np.testing.assert_allclose(ego_state(short, 0.1), [5.0, 0.0, 0.0, 0.0])


def test_ego_fit_window_round_trips_and_is_checked():
    config = FeatureConfig(ego_fit_window=0.8)
    assert FeatureConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="ego_fit_window"):
        FeatureConfig(ego_fit_window=0.0)


def test_a_sample_without_futures_has_the_same_past():
    """build_sample(futures=False), the planner's: T = 0, every past field as with futures."""
    s = straight_scenario()
    full, past = build_sample(s, 20), build_sample(s, 20, futures=False)
    assert past.agents_future.shape[1] == 0 and past.expert_future.shape == (0, 3)
    for name in ("ego_history", "agents_history", "agents_history_valid", "map_polylines", "map_valid"):
        np.testing.assert_array_equal(getattr(past, name), getattr(full, name))
    b = collate([past])
    assert b.target.shape == (1, 0, 3) and b.agents_future.shape[2] == 0


def test_lines_densified_in_one_pass_equal_line_by_line() -> None:
    from boxplan.scene.samples import densify, densify_lines

    rng = np.random.default_rng(5)
    lines = [rng.normal(size=(n, 2)) * rng.uniform(0.1, 20.0) for n in (1, 2, 5, 1, 30, 3)]
    lines[2][2] = lines[2][1]  # a repeated point: one piece of zero length
    for spacing in (0.5, 2.0):
        got = densify_lines(lines, spacing)
        assert len(got) == len(lines)
        for line, dense in zip(lines, got):
            np.testing.assert_array_equal(dense, densify(line, spacing))
            assert np.all(np.hypot(*np.diff(dense, axis=0).T) <= spacing + 1e-9)
