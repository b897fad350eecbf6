import numpy as np
import pytest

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
    b = collate([build_sample(straight_scenario(agents=3), 30)], FeatureConfig(agent_repr="image_boxes"))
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
        FeatureConfig(noise=NoiseConfig(drop_rate=0.1))
    config = FeatureConfig(agent_repr="image_boxes", noise=NoiseConfig(drop_rate=0.1), noise_seed=3)
    assert FeatureConfig.from_dict(config.to_dict()) == config
