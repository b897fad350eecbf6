import numpy as np

from boxplan.perception.detection_model import (
    DetectionModelConfig,
    detect,
    detection_probability,
    false_positives,
    identity_switches,
    miss_counts,
    track_detections,
    tracked_rows,
)
from boxplan.perception.mosaic import default_mosaic
from boxplan.perception.noise import jitter_boxes
from boxplan.perception.projection import project_boxes_detailed
from boxplan.perception.tracker import track_sequence

CAR = 1  # AgentType.CAR


def car_at(x: float, y: float, steps: int) -> np.ndarray:
    """[1, steps, 8] a car standing at (x, y) in the ego frame at every step."""
    return np.tile([x, y, 0.8, 0.0, 4.5, 1.9, 1.6, CAR], (1, steps, 1)).astype(float)


def test_a_car_at_60_m_is_missed_more_often_than_at_10_m_and_as_often_as_the_model_says():
    steps = 4000
    config = DetectionModelConfig(false_positives=0.0, second_view=False)
    rates = {}
    for d in (10.0, 60.0):
        proj = project_boxes_detailed(car_at(d, 0.0, steps), np.ones((1, steps), dtype=bool))
        det = detect(proj, np.random.default_rng(0), config)
        side = float(np.minimum(proj.features[0, 0, 3], proj.features[0, 0, 4]))
        p = float(detection_probability(proj.distance[0, 0], side, 0.0, config))
        miss = 1.0 - det.detected.mean()
        assert abs(miss - (1.0 - p)) < 4.0 * np.sqrt(p * (1 - p) / steps)  # binomial, 4 sigma
        shown, missed = miss_counts(proj.distance, det.shown, det.detected)
        bin_ = np.searchsorted([0.0, 10.0, 20.0, 30.0, 50.0, 80.0], proj.distance[0, 0], side="right") - 1
        assert shown[bin_] == steps and shown.sum() == steps and missed[bin_] == steps - det.detected.sum()
        rates[d] = miss
    assert rates[60.0] > rates[10.0] + 0.2
    assert rates[10.0] < 0.15  # a near, large, unoccluded car: only the recall ceiling misses it


def test_missing_rises_with_occlusion_and_small_size():
    c = DetectionModelConfig()
    assert detection_probability(20.0, 30.0, 0.8, c) < detection_probability(20.0, 30.0, 0.0, c)
    assert detection_probability(20.0, 3.0, 0.0, c) < 0.5 * detection_probability(20.0, 30.0, 0.0, c)
    assert detection_probability(c.range_50, 1e3, 0.0, c) == np.float64(c.recall_max * 0.5)


def test_box_jitter_is_proportional_to_box_size():
    big = np.tile([3.0, 100.0, 100.0, 80.0, 40.0], (20000, 1))
    small = np.tile([3.0, 100.0, 100.0, 8.0, 4.0], (20000, 1))
    vis = np.ones(20000, dtype=bool)
    spread = []
    for boxes in (big, small):
        out = jitter_boxes(boxes, vis, 0.0, np.random.default_rng(1), min_size_px=0.01, relative_sigma=0.05)
        spread.append((out[:, 1:5] - boxes[:, 1:5]).std(axis=0))
    np.testing.assert_allclose(spread[0] / spread[1], 10.0, rtol=0.05)
    # x_tl's noise scales with w (80 px -> sigma 4 px), y_tl's with h (40 px -> 2 px)
    np.testing.assert_allclose(spread[0][:2], [4.0, 2.0], rtol=0.05)


def test_an_object_in_two_cameras_overlap_is_detected_in_both_cells():
    mosaic = default_mosaic()
    perfect = DetectionModelConfig(recall_max=1.0, range_50=1e3, size_50_px=1e-3, size_width_px=1e-3,
                                   sigma_px=0.0, relative_sigma=0.0, false_positives=0.0)
    proj = project_boxes_detailed(car_at(0.0, 10.0, 3), np.ones((1, 3), dtype=bool), mosaic)  # beside the ego
    assert proj.second_visible.all()
    det = detect(proj, np.random.default_rng(0), perfect, mosaic)
    assert det.visible.all() and det.source.tolist() == [0, 0]
    cells = [mosaic.rect[c] for c in (proj.camera[0, 0],)]
    x0, y0, w, h = cells[0]
    main, other = det.features[0, 0], det.features[1, 0]
    assert x0 <= main[1] and main[1] + main[3] <= x0 + w + 1e-3 and y0 <= main[2] <= y0 + h
    assert not (x0 <= other[1] + 0.5 * other[3] <= x0 + w and y0 <= other[2] + 0.5 * other[4] <= y0 + h)
    feats, vis, cls = tracked_rows(det, track_detections(det))
    assert len(feats) == 2 and vis.all() and cls.tolist() == [3, 3]  # two tracks, both cars (DetClass.CAR)
    perfect_one = DetectionModelConfig(**{**perfect.__dict__, "second_view": False})
    assert detect(proj, np.random.default_rng(0), perfect_one, mosaic).visible.shape == (1, 3)


def test_two_objects_crossing_keep_their_tracks_and_a_swap_counts_two_switches():
    steps = 30
    t = np.arange(steps, dtype=float)
    feats = np.zeros((2, steps, 5))
    feats[:, :, 0] = 3
    feats[0, :, 1], feats[1, :, 1] = 100.0 + 4.0 * t, 216.0 - 4.0 * t  # they pass each other at t = 14.5
    feats[0, :, 2], feats[1, :, 2] = 300.0, 312.0  # overlapping half their height as they cross
    feats[:, :, 3:5] = [20.0, 24.0]
    ids = track_sequence(feats, np.ones((2, steps), dtype=bool))
    assert (ids >= 0).all()
    assert identity_switches(ids, 2) == 0
    assert len(set(ids[0])) == 1 and len(set(ids[1])) == 1 and ids[0, 0] != ids[1, 0]
    swapped = ids.copy()
    swapped[:, 15:] = ids[::-1, 15:]
    assert identity_switches(swapped, 2) == 2
    # a track lost and found again under a new id, then the old id again: two switches
    assert identity_switches(np.array([[0, 0, -1, 5, 5, 0]]), 1) == 2


def test_false_positives_lie_in_camera_cells_at_the_given_rate():
    mosaic = default_mosaic()
    config = DetectionModelConfig(false_positives=0.5)
    feats, vis, scores = false_positives(4000, np.random.default_rng(3), config, mosaic)
    assert abs(vis.sum() / 4000 - 0.5) < 0.05
    boxes = feats[vis]
    cells = mosaic.rect[np.isfinite(mosaic.rect[:, 0])]
    inside = ((boxes[:, None, 1] >= cells[None, :, 0] - 1e-3)
              & (boxes[:, None, 1] + boxes[:, None, 3] <= cells[None, :, 0] + cells[None, :, 2] + 1e-3)
              & (boxes[:, None, 2] >= cells[None, :, 1] - 1e-3)
              & (boxes[:, None, 2] + boxes[:, None, 4] <= cells[None, :, 1] + cells[None, :, 3] + 1e-3))
    assert inside.any(axis=1).all()
    assert ((scores[vis] >= 0.1) & (scores[vis] <= 0.6)).all()


def test_detection_is_deterministic_per_generator_seed():
    proj = project_boxes_detailed(car_at(40.0, 2.0, 21), np.ones((1, 21), dtype=bool))
    c = DetectionModelConfig()
    a = detect(proj, np.random.default_rng(7), c)
    b = detect(proj, np.random.default_rng(7), c)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.visible, b.visible)
