"""The planner in closed loop reads tracked mosaic boxes built as the cache builds them, from one
tracker carried across the run's steps."""

import numpy as np
import pytest
import torch

from boxplan.eval.policies import PlannerPolicy
from boxplan.eval.simulate import SimConfig, simulate
from boxplan.model import ModelConfig, PlannerNet
from boxplan.perception import tracker as tracker_module
from boxplan.perception.detection_model import DetectionModelConfig
from boxplan.planner import Planner
from boxplan.scene.features import FeatureConfig, sample_arrays
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario

# Every object found, where it is: the cache's and the closed loop's rows can be compared step by step.
SURE = DetectionModelConfig(recall_max=1.0, range_50=1e4, size_50_px=0.01, size_width_px=0.001, occlusion_miss=0.0,
                            sigma_px=0.0, relative_sigma=0.0, false_positives=0.0)
STEPS = 12


def side_by_side(swap_at: int | None = None):
    """Two cars ahead, 12 m in the ego's lane and 20 m in the lane to its left, at the ego's speed;
    `swap_at`: from that step on the log gives each car's states to the other's id (the world is the
    same, only the logged identities change)."""
    log = straight_scenario(steps=80, agents=2)
    heading = np.array([np.cos(0.3), np.sin(0.3)])
    agents = log.agents.copy()
    agents[1, :, :2] += -4.0 * heading + 3.5 * np.array([-heading[1], heading[0]])
    if swap_at is not None:
        agents[:, swap_at:] = agents[::-1, swap_at:].copy()
    return log.with_tracks(agents=agents)


def seen_by_network(features: FeatureConfig, log, config: SimConfig):
    """Simulate a planner on `features` and return the agent rows [N, H, 5] and masks [N, H] its
    network read at each step, the policy and the rollout."""
    torch.manual_seed(0)
    model = PlannerNet(ModelConfig(hidden=16, context=16, heads=2, agent_repr="image_boxes", agent_features=5))
    seen = []
    model.register_forward_pre_hook(lambda _m, args: seen.append((args[0].agents[0].numpy().copy(), args[0].agents_mask[0].numpy().copy())))
    policy = PlannerPolicy(Planner(model, features, precision="fp32"))
    rollout = simulate(log, policy, config)
    return seen, policy, rollout


def sorted_rows(agents: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The non-empty rows in a fixed order (track ids, and so row order, are the tracker's own)."""
    rows = agents[mask.any(axis=1)]
    return rows[np.lexsort(rows.reshape(len(rows), -1).T[::-1])]


CONFIG = SimConfig(duration_s=STEPS * 0.1, start_s=3.0, tracker="perfect")


@pytest.mark.parametrize("detector", [DetectionModelConfig(), SURE], ids=["default", "sure"])
def test_the_first_closed_loop_step_reads_what_the_cache_holds(detector):
    # The tracker is warmed up over the first sample's history window exactly as the cache tracks it.
    features = FeatureConfig(detector=detector)
    log = side_by_side()
    seen, _, _ = seen_by_network(features, log, CONFIG)
    start = log.index_at(log.timestamps[0] + CONFIG.start_s)
    cached = sample_arrays(build_sample(log, start, features.sample, futures=False), features)
    k = len(cached["agents"])
    np.testing.assert_array_equal(seen[0][0][:k], cached["agents"].astype(np.float32))
    np.testing.assert_array_equal(seen[0][1][:k], cached["agents_mask"])
    assert not seen[0][1][k:].any()


def test_later_steps_read_the_cache_rows_when_every_object_is_detected():
    # With a fresh tracker per window (the cache) or one carried across the run, the boxes grouped into
    # tracks are the same when nothing is missed. The cache's sample is built from the simulated past.
    features = FeatureConfig(detector=SURE)
    seen, _, rollout = seen_by_network(features, side_by_side(), CONFIG)
    for step, (agents, mask) in zip(rollout.steps, seen):
        cached = sample_arrays(build_sample(rollout.scene, int(step), features.sample, futures=False), features)
        assert mask.any(axis=1).sum() == 2
        np.testing.assert_allclose(sorted_rows(agents, mask), sorted_rows(cached["agents"], cached["agents_mask"]), atol=1e-4)


def test_one_tracker_per_run_fed_one_frame_per_step(monkeypatch):
    made, updates = [], []
    init, update = tracker_module.ByteTracker.__init__, tracker_module.ByteTracker.update
    monkeypatch.setattr(tracker_module.ByteTracker, "__init__", lambda self, c=None: (made.append(1), init(self, c))[1])
    monkeypatch.setattr(tracker_module.ByteTracker, "update", lambda self, *a, **k: (updates.append(1), update(self, *a, **k))[1])
    features = FeatureConfig()
    seen, policy, _ = seen_by_network(features, side_by_side(), CONFIG)
    h = features.sample.history_steps + 1
    assert len(seen) == STEPS
    assert len(made) == 1  # warmed up once, then carried
    assert len(updates) == h + STEPS - 1  # the warm-up window, then one frame per step
    assert policy.tracks.window.tracker.frame == h + STEPS - 1


def test_logged_identities_never_reach_the_network():
    # The same world with the two cars' logged ids exchanged mid-run: the network reads the same rows.
    features = FeatureConfig()
    start = int(round(CONFIG.start_s / 0.1))
    plain, _, _ = seen_by_network(features, side_by_side(), CONFIG)
    swapped, _, _ = seen_by_network(features, side_by_side(swap_at=start + 4), CONFIG)
    assert len(plain) == len(swapped) == STEPS
    for (a, ma), (b, mb) in zip(plain, swapped):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ma, mb)
    assert all(m.any(axis=1).sum() >= 1 for _, m in plain)
    # Rows of logged objects (the detector model off) do see the exchange: a car's history jumps.
    logged = FeatureConfig(detector=DetectionModelConfig(enabled=False))
    plain, _, _ = seen_by_network(logged, side_by_side(), CONFIG)
    swapped, _, _ = seen_by_network(logged, side_by_side(swap_at=start + 4), CONFIG)
    assert any(not np.array_equal(a, b) for (a, _), (b, _) in zip(plain, swapped))
