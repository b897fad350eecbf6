"""Ablation noise: box jitter statistics, drop rate, id switches; seeded and reproducible."""

import numpy as np
import pytest

from boxplan.perception.noise import NoiseConfig, apply_noise, drop_detections, jitter_boxes, switch_ids
from boxplan.perception.tracker import tracks_to_rows


def boxes(n=400, t=50):
    f = np.zeros((n, t, 5), np.float32)
    f[..., 0] = 3
    f[..., 1:] = [100.0, 200.0, 40.0, 30.0]
    return f, np.ones((n, t), bool)


def test_zero_noise_is_the_identity():
    f, vis = boxes(5, 4)
    vis[0, 1] = False
    f[~vis] = 0
    out = apply_noise(f, vis, NoiseConfig(), np.random.default_rng(0))
    np.testing.assert_array_equal(out.features, f)
    np.testing.assert_array_equal(out.visible, vis)
    np.testing.assert_array_equal(out.track_ids, np.where(vis, np.arange(5)[:, None], -1))


def test_corner_jitter_has_the_expected_spread():
    f, vis = boxes()
    sigma = 2.0
    out = jitter_boxes(f, vis, sigma, np.random.default_rng(1))
    cx = out[..., 1] + out[..., 3] / 2 - 120.0
    w = out[..., 3] - 40.0
    # Corners get N(0, sigma) each: the centre moves by sigma / sqrt(2), the width by sigma * sqrt(2).
    assert cx.std() == pytest.approx(sigma / np.sqrt(2), rel=0.03)
    assert w.std() == pytest.approx(sigma * np.sqrt(2), rel=0.03)
    assert abs(cx.mean()) < 0.02 and abs(w.mean()) < 0.04
    np.testing.assert_array_equal(out[..., 0], f[..., 0])  # the class never changes
    again = jitter_boxes(f, vis, sigma, np.random.default_rng(1))
    np.testing.assert_array_equal(out, again)


def test_jitter_leaves_invisible_boxes_and_keeps_a_minimum_size():
    f, vis = boxes(3, 2)
    f[..., 3:] = 0.5
    vis[1] = False
    out = jitter_boxes(f, vis, 5.0, np.random.default_rng(2), min_size_px=1.0)
    assert np.all(out[vis][:, 3:] >= 1.0)
    np.testing.assert_array_equal(out[1], f[1])


def test_drop_rate():
    _, vis = boxes()
    kept = drop_detections(vis, 0.25, np.random.default_rng(3))
    assert kept.mean() == pytest.approx(0.75, abs=0.01)
    vis[0] = False
    assert not drop_detections(vis, 0.25, np.random.default_rng(3))[0].any()
    out = apply_noise(*boxes(), NoiseConfig(drop_rate=0.3), np.random.default_rng(4))
    assert np.all(out.features[~out.visible] == 0) and np.all(out.track_ids[~out.visible] == -1)


def test_id_switches_split_a_row_from_the_switch_on():
    _, vis = boxes(300, 20)
    vis[:, 5] = False
    base = np.broadcast_to(np.arange(300)[:, None], vis.shape)
    ids = switch_ids(base, vis, 0.1, np.random.default_rng(5))
    assert np.all(ids[~vis] == -1)
    assert np.all(ids[:, 0] == np.arange(300))  # an object's first step keeps its id
    changes = 0
    for n in range(300):
        seq = ids[n][vis[n]]
        new = np.flatnonzero(np.diff(seq) != 0) + 1
        changes += new.size
        assert np.all(seq[new] >= 300)  # fresh ids only, never an old one back
        assert np.unique(seq).size == new.size + 1
    assert changes / (300 * 18) == pytest.approx(0.1, abs=0.015)  # 18 switchable steps per row
    rows_of = {int(i): set(np.nonzero(ids == i)[0].tolist()) for i in np.unique(ids[ids >= 300])}
    assert all(len(r) == 1 for r in rows_of.values())  # a fresh id belongs to one object only
    assert switch_ids(base, vis, 1.0, np.random.default_rng(0))[0, 1:][vis[0, 1:]].tolist() == list(range(300, 318))


def test_switched_rows_become_separate_tracks():
    f, vis = boxes(20, 10)
    out = apply_noise(f, vis, NoiseConfig(box_sigma_px=1.0, id_switch_rate=0.2), np.random.default_rng(6))
    rows, rvis, rid = tracks_to_rows(out.features, out.visible, out.track_ids)
    assert rvis.sum() == out.visible.sum()
    assert rid.size == 20 + int(out.track_ids.max()) - 19


def test_bad_config_and_shapes():
    with pytest.raises(ValueError, match="drop_rate"):
        NoiseConfig(drop_rate=1.5)
    with pytest.raises(ValueError, match="box_sigma_px"):
        NoiseConfig(box_sigma_px=-1.0)
    with pytest.raises(ValueError, match=r"\[N, T, 5\]"):
        apply_noise(np.zeros((2, 5)), np.ones(2, bool), NoiseConfig(), np.random.default_rng(0))
