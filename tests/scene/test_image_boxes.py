import numpy as np
import pytest

from boxplan.perception.detection_model import DetectionModelConfig
from boxplan.scene.features import FeatureConfig, collate
from boxplan.scene.image_boxes import boxes_in_step_frames
from boxplan.scene.samples import build_sample
from tests.conftest import straight_scenario


def test_boxes_are_in_each_steps_own_ego_frame():
    # everyone drives at the same speed, so each agent sits at a fixed offset from the ego at every step
    smp = build_sample(straight_scenario(agents=2), 30)
    boxes = boxes_in_step_frames(smp)
    np.testing.assert_allclose(boxes[0, :, 0], 12.0, atol=1e-9)
    np.testing.assert_allclose(boxes[1, :, 0], 24.0, atol=1e-9)
    np.testing.assert_allclose(boxes[..., 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(boxes[..., 3], 0.0, atol=1e-9)
    assert boxes[0, 0, 2] == pytest.approx(boxes[0, 0, 6] / 2)  # centre height = half the box height


def test_image_boxes_batch_puts_the_lead_car_in_the_front_cell():
    perfect = FeatureConfig(agent_repr="image_boxes", detector=DetectionModelConfig(enabled=False))
    b = collate([build_sample(straight_scenario(agents=3), 30)], perfect)
    assert b.agents.shape == (1, 3, 21, 5)
    lead = b.agents[0, 0, -1]
    assert b.agents_mask[0, 0].all()
    # front camera cell is the top-middle third of the 640 x 640 mosaic; the car is centred horizontally
    cx = float(lead[1] + lead[3] / 2)
    assert 640 / 3 < cx < 2 * 640 / 3 and abs(cx - 320) < 1.0
    assert float(lead[2] + lead[4]) <= 640 / 3
    # the two cars behind it in the same lane are hidden by it
    assert not b.agents_mask[0, 1:, -1].any()


def _boxes(noise, seed=0):
    from boxplan.scene.image_boxes import image_box_features

    return image_box_features(build_sample(straight_scenario(agents=1), 30), noise, seed)


def test_perception_noise_knobs():
    from boxplan.perception.noise import NoiseConfig

    clean, seen = _boxes(NoiseConfig())
    assert seen[0].all()
    # missed detections: all dropped
    assert not _boxes(NoiseConfig(drop_rate=1.0))[1].any()
    # jitter: reproducible for a seed, different for another, class kept, size about the same
    a, va = _boxes(NoiseConfig(box_sigma_px=2.0), seed=1)
    b, _ = _boxes(NoiseConfig(box_sigma_px=2.0), seed=1)
    c, _ = _boxes(NoiseConfig(box_sigma_px=2.0), seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and va.all()
    np.testing.assert_array_equal(a[..., 0], clean[..., 0])
    assert 0.5 < np.abs(a[..., 1:] - clean[..., 1:]).mean() < 4.0
    # an identity switch at every step: the current track is only the last step old
    _, vs = _boxes(NoiseConfig(id_switch_rate=1.0))
    assert vs[0].tolist() == [False] * 20 + [True]


def test_noise_needs_image_boxes():
    from boxplan.perception.noise import NoiseConfig

    with pytest.raises(ValueError, match="image_boxes. only"):
        FeatureConfig(agent_repr="bev", noise=NoiseConfig(drop_rate=0.1))
    with pytest.raises(ValueError, match="detector.enabled = false"):
        FeatureConfig(noise=NoiseConfig(drop_rate=0.1))
    off = DetectionModelConfig(enabled=False)
    config = FeatureConfig(agent_repr="image_boxes", detector=off, noise=NoiseConfig(drop_rate=0.1), noise_seed=3)
    assert FeatureConfig.from_dict(config.to_dict()) == config


def test_tracked_boxes_are_tracks_of_detected_classes_reproducible_per_sample():
    from boxplan.scene.image_boxes import tracked_box_features

    smp = build_sample(straight_scenario(agents=3), 30)
    a = tracked_box_features(smp, seed=0)
    b = tracked_box_features(smp, seed=0)
    np.testing.assert_array_equal(a.features, b.features)
    # the lead car (12 m ahead, the two behind it hidden) is one track, typed from its detected class
    lead = int(np.argmax(a.visible.sum(axis=1)))
    assert a.visible[lead].mean() > 0.6 and a.agent_type[lead] == 1  # AgentType.CAR
    assert a.id_switches == 0 and a.shown.sum() == 21  # one object in view at each of the 21 steps
    others = [tracked_box_features(smp, seed=s).features for s in range(1, 4)]
    assert any(o.shape != a.features.shape or not np.array_equal(o, a.features) for o in others)
    # the batch's agent rows are the tracks (padded to the logged objects' count for the futures)
    batch = collate([smp])
    rows = max(len(a.features), 3)
    assert batch.agents.shape == (1, rows, 21, 5) and batch.agents_future.shape[1] == rows


def test_cache_reports_identity_switches_and_misses_by_distance(tmp_path):
    import json

    from boxplan.scene.cache import build_cache

    summary = build_cache([straight_scenario(agents=3)], tmp_path / "c", progress=False)
    report = json.loads((tmp_path / "c" / "manifest.json").read_text())["perception"]
    assert report["samples"] == summary.samples and report["id_switches"] >= 0
    by_bin = {(b["from_m"], b["to_m"]): b for b in report["miss_by_distance"]}
    # only the lead car is in view, about 10 m from the front camera, once per history step
    near = by_bin[(10.0, 20.0)] if by_bin[(10.0, 20.0)]["shown"] else by_bin[(0.0, 10.0)]
    assert near["shown"] == 21 * summary.samples and 0 <= near["missed"] < near["shown"] * 0.3
    assert "identity switches" in summary.text() and "misses by distance" in summary.text()


def test_tracks_beyond_max_agents_keep_the_latest_and_largest():
    from dataclasses import replace

    from boxplan.scene.image_boxes import tracked_box_features

    smp = build_sample(straight_scenario(agents=3), 30)
    hist = smp.agents_history.copy()
    hist[:, :, 1] += np.array([0.0, 5.0, -5.0])[:, None]  # side by side: all three in view
    smp = replace(smp, agents_history=hist)
    every = tracked_box_features(smp, seed=0)
    two = tracked_box_features(smp, seed=0, max_tracks=2)
    assert len(every.features) >= 3 and len(two.features) == 2
    lead = int(np.argmax(every.features[:, -1, 3] * every.features[:, -1, 4]))  # the nearest, 12 m ahead
    assert any(np.array_equal(row, every.features[lead]) for row in two.features)
