from dataclasses import replace

import numpy as np
import pytest
import torch

from boxplan.scene.batch import Batch
from boxplan.scene.frames import ego_from_world, transform_poses, world_from_pose, wrap_angle
from boxplan.scene.scenario import ScenarioError
from tests.conftest import straight_scenario


def test_valid_scenario_builds():
    s = straight_scenario()
    assert s.num_steps == 120 and s.num_agents == 3 and s.dt == pytest.approx(0.1)


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("ego", np.zeros((120, 4)), "'ego' must be an array of shape [120, 5]"),
        ("agents_valid", np.ones((3, 119), dtype=bool), "'agents_valid' must be an array of shape [3, 120]"),
        ("agents_type", np.zeros(3, dtype=np.float64), "dtype kind 'i'"),
        ("timestamps", np.zeros(120), "strictly increasing"),
        ("agents_size", np.zeros((3, 2)), "positive"),
        ("agent_ids", ("a",), "3 ids"),
    ],
)
def test_violations_name_the_field_and_shape(field, value, words):
    with pytest.raises(ScenarioError, match="straight") as info:
        replace(straight_scenario(), **{field: value})
    assert words in str(info.value)


def test_nan_only_refused_at_valid_steps():
    s = straight_scenario()
    agents, valid = s.agents.copy(), s.agents_valid.copy()
    agents[0, 5] = np.nan
    with pytest.raises(ScenarioError, match="'agents' must be .* finite where agents_valid"):
        replace(s, agents=agents)
    valid[0, 5] = False
    replace(s, agents=agents, agents_valid=valid)  # NaN where invalid is fine


def test_world_ego_world_round_trip_exact():
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-1e4, 1e4, (50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    x, y, yaw = 1234.5, -987.25, 2.9
    back = transform_poses(world_from_pose(x, y, yaw), transform_poses(ego_from_world(x, y, yaw), poses))
    assert np.abs(back[:, :2] - poses[:, :2]).max() < 1e-9
    assert np.abs(wrap_angle(back[:, 2] - poses[:, 2])).max() < 1e-12


def test_wrap_angle_range():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 0.5]))
    assert np.all(a > -np.pi) and np.all(a <= np.pi)
    assert a[0] == pytest.approx(np.pi) and a[1] == pytest.approx(np.pi) and a[4] == 0.5


def test_batch_refuses_a_wrong_shape():
    from tests.scene.test_features import one_batch

    b = one_batch()
    with pytest.raises(ValueError, match=r"'target_mask' must have shape \[2, 80\], got \[2, 79\]"):
        replace(b, target_mask=torch.zeros(2, 79, dtype=torch.bool))
    assert isinstance(b.to("cpu"), Batch)


def test_with_tracks_validates_the_new_arrays_and_shares_the_map():
    s = straight_scenario()
    ego = s.ego.copy()
    ego[:, 0] += 1.0
    moved = s.with_tracks(ego=ego)
    assert moved.map_features is s.map_features and moved.ego[0, 0] == s.ego[0, 0] + 1.0
    with pytest.raises(ScenarioError, match="'ego' must be an array of shape \\[120, 5\\]"):
        s.with_tracks(ego=ego[:, :4])
    with pytest.raises(ValueError, match="not track fields"):
        s.with_tracks(map_features=())


def test_tracks_written_unchecked_are_caught_by_validate_tracks():
    scenario = straight_scenario(steps=30)
    bad = scenario.ego.copy()
    bad[5, 0] = np.nan  # a valid step
    unchecked = scenario.with_tracks(validate=False, ego=bad)
    assert np.isnan(unchecked.ego[5, 0])
    with pytest.raises(ScenarioError, match="ego"):
        unchecked.validate_tracks()
    scenario.validate_tracks()  # a well-formed scene passes
