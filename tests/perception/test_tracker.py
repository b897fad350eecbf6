"""ByteTrack-style tracker: assignment, Kalman prediction, ids through crossings and occlusions."""

import numpy as np
import pytest

from boxplan.perception.noise import jitter_boxes
from boxplan.perception.tracker import (
    ByteTracker,
    TrackerConfig,
    TrackWindow,
    iou_matrix,
    match,
    track_sequence,
    tracks_to_rows,
)


def crossing(t_steps=40, speed=6.0, gap=None):
    """Two same-class 40x30 boxes crossing head-on in the mosaic: [2, T, 5] features, [2, T] visible."""
    f = np.zeros((2, t_steps, 5))
    t = np.arange(t_steps)
    f[0, :, 1], f[1, :, 1] = 100 + speed * t, 100 + speed * (t_steps - 1) - speed * t
    f[0, :, 2], f[1, :, 2] = 200.0, 206.0
    f[:, :, 0], f[:, :, 3], f[:, :, 4] = 3, 40.0, 30.0
    vis = np.ones((2, t_steps), bool)
    if gap is not None:
        vis[1, gap[0] : gap[1]] = False
    return f, vis


def assert_one_id_per_object(ids, vis):
    for n in range(ids.shape[0]):
        seen = ids[n][vis[n]]
        assert np.all(seen >= 0), f"object {n} lost its track: {ids[n]}"
        assert np.unique(seen).size == 1, f"object {n} changed id: {ids[n]}"
    firsts = [ids[n][vis[n]][0] for n in range(ids.shape[0])]
    assert len(set(firsts)) == len(firsts)


@pytest.mark.parametrize("seed", range(10))
def test_two_crossing_objects_with_box_noise_keep_their_ids(seed):
    f, vis = crossing()
    noisy = jitter_boxes(f, vis, 2.0, np.random.default_rng(seed))
    ids = track_sequence(noisy, vis)
    assert_one_id_per_object(ids, vis)


@pytest.mark.parametrize("seed", range(5))
def test_ids_survive_a_short_occlusion_while_crossing(seed):
    f, vis = crossing(gap=(17, 23))  # object 1 hidden behind object 0 for 6 frames as they cross
    noisy = jitter_boxes(f, vis, 1.5, np.random.default_rng(seed))
    rows = np.random.default_rng(seed + 100).permutation(2)  # row order carries no identity
    ids = track_sequence(noisy[rows], vis[rows])
    assert_one_id_per_object(ids, vis[rows])


def test_a_track_lost_longer_than_max_age_comes_back_with_a_new_id():
    f, vis = crossing(t_steps=30, speed=0.0)
    f[1, :, 1] = 400.0  # far apart, standing still
    vis[1, 5:15] = False
    ids = track_sequence(f, vis, config=TrackerConfig(max_age=5))
    assert np.unique(ids[1, :5]).size == 1 and np.unique(ids[1, 15:]).size == 1
    assert ids[1, 15] != ids[1, 0]
    ids = track_sequence(f, vis, config=TrackerConfig(max_age=10))
    assert np.unique(ids[1][vis[1]]).size == 1


def test_low_score_detections_keep_a_track_but_never_start_one():
    tr = ByteTracker()
    box = np.array([[100.0, 100.0, 40.0, 30.0]])
    first = tr.update(box, np.array([0.9]), np.array([3]))
    tid = int(first.det_track_id[0])
    assert tid == 0  # first frame: confirmed at once
    for k in range(1, 4):  # partially occluded: score drops below high_score, still matched (stage 2)
        up = tr.update(box + [2.0 * k, 0, 0, 0], np.array([0.3]), np.array([3]))
        assert up.det_track_id.tolist() == [tid]
    lone = tr.update(np.array([[500.0, 500.0, 20.0, 20.0]]), np.array([0.3]), np.array([3]))
    assert lone.det_track_id.tolist() == [-1] and lone.det_tentative_id.tolist() == [-1]
    assert tr.ids.tolist() == [tid]


def test_new_tracks_are_tentative_for_one_frame_and_spurious_ones_die():
    tr = ByteTracker()
    tr.update(np.zeros((0, 4)))
    b = np.array([[10.0, 10.0, 20.0, 20.0]])
    up = tr.update(b)
    assert up.det_track_id.tolist() == [-1] and up.det_tentative_id.tolist() == [0] and up.ids.size == 0
    up = tr.update(b + [1.0, 0, 0, 0])
    assert up.det_track_id.tolist() == [0] and up.ids.tolist() == [0]
    tr.update(np.array([[300.0, 300.0, 20.0, 20.0]]))  # a one-frame ghost elsewhere
    up = tr.update(np.zeros((0, 4)))
    assert 1 not in tr.ids.tolist()
    # track_sequence gives a confirmed track's first, tentative detection its id.
    f = np.zeros((1, 3, 5))
    f[0, :, 1:] = [[10, 10, 20, 20], [11, 10, 20, 20], [12, 10, 20, 20]]
    vis = np.array([[False, True, True]])
    assert track_sequence(f, vis).tolist() == [[-1, 0, 0]]


def test_classes_gate_the_association():
    tr = ByteTracker()
    b = np.array([[10.0, 10.0, 20.0, 20.0]])
    tr.update(b, classes=np.array([3]))
    up = tr.update(b, classes=np.array([6]))  # same place, another class: not the car's track
    assert up.det_track_id.tolist() == [-1]
    tr2 = ByteTracker(TrackerConfig(class_aware=False))
    tr2.update(b, classes=np.array([3]))
    assert tr2.update(b, classes=np.array([6])).det_track_id.tolist() == [0]


def test_kalman_filter_learns_constant_velocity():
    tr = ByteTracker()
    for k in range(15):
        tr.update(np.array([[50.0 + 4.0 * k, 80.0 - 2.0 * k, 30.0, 20.0]]))
    tr._predict()  # one frame ahead, no detection
    np.testing.assert_allclose(tr.predicted_boxes()[0], [50.0 + 4.0 * 15, 80.0 - 2.0 * 15, 30.0, 20.0], atol=0.5)


def test_hungarian_beats_greedy_and_refuses_weak_pairs():
    iou = np.array([[0.9, 0.8], [0.85, 0.1]])
    # Greedy would take (0, 0) and leave row 1 with IoU 0.1 (refused); the optimum matches both.
    assert sorted(map(tuple, match(iou, 0.2).tolist())) == [(0, 1), (1, 0)]
    assert match(iou, 0.2, allowed=np.array([[True, False], [True, True]])).tolist() == [[0, 0]]
    assert match(np.zeros((0, 3)), 0.2).shape == (0, 2)


def test_iou_matrix_known_values():
    a = np.array([[0.0, 0.0, 2.0, 2.0]])
    b = np.array([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    np.testing.assert_allclose(iou_matrix(a, b), [[1 / 7, 1.0, 0.0]])


def test_tracks_to_rows_regroups_by_id():
    f = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    vis = np.array([[True, True, False], [True, True, True]])
    ids = np.array([[7, 9, -1], [9, 7, 7]])
    rows, rvis, rid = tracks_to_rows(f, vis, ids)
    assert rid.tolist() == [7, 9]
    np.testing.assert_array_equal(rvis, [[True, True, True], [True, True, False]])
    np.testing.assert_array_equal(rows[0, 0], f[0, 0])
    np.testing.assert_array_equal(rows[0, 1], f[1, 1])
    np.testing.assert_array_equal(rows[1, 1], f[0, 1])
    assert np.all(rows[1, 2] == 0)


def test_bad_detections_raise():
    with pytest.raises(ValueError, match=r"\[D, 4\]"):
        ByteTracker().update(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="w, h > 0"):
        ByteTracker().update(np.array([[0.0, 0.0, 0.0, 5.0]]))
    with pytest.raises(ValueError, match=r"\[N, T, 5\]"):
        track_sequence(np.zeros((2, 3, 4)), np.ones((2, 3), bool))


def test_a_track_window_remembers_its_last_frames_and_their_ids():
    f, vis = crossing(t_steps=10, gap=(4, 6))
    window = TrackWindow(3)
    for t in range(10):
        window.push(f[vis[:, t], t])
    feats, seen, ids = window.rows()
    # the last three frames (7, 8, 9), both objects in each; the carried tracker kept both ids
    assert feats.shape == (2, 3, 5) and seen.all()
    np.testing.assert_array_equal(feats, f[:, 7:])
    np.testing.assert_array_equal(ids, track_sequence(f, vis)[:, 7:])
    assert window.tracker.frame == 10


def test_a_tentative_first_detection_is_reported_once_confirmed():
    window = TrackWindow(5)
    box = np.array([[0, 10.0, 10.0, 20.0, 20.0]])
    window.push(box)  # frame 1: confirmed at once
    window.push(np.zeros((0, 5)))
    window.push(box + [0, 300.0, 0, 0, 0])  # a new object: tentative
    assert window.rows()[2][0].tolist() == [0, -1, -1]
    window.push(box + [0, 301.0, 0, 0, 0])  # matched: confirmed, and its first box joins the track
    ids = window.rows()[2]
    assert ids[0].tolist() == [0, -1, 1, 1]


def test_a_window_read_as_track_rows_is_its_frames_regrouped() -> None:
    # track_rows is rows() regrouped by track id (tracks_to_rows), without the per-frame layout
    from boxplan.perception.tracker import TrackWindow, tracks_to_rows

    rng = np.random.default_rng(2)
    window = TrackWindow(4)
    objects = rng.uniform(0, 800, (6, 2))
    for _ in range(9):
        objects = objects + rng.normal(size=objects.shape) * 2.0
        seen = rng.random(len(objects)) < 0.8
        boxes = np.column_stack([np.zeros(seen.sum()), objects[seen], np.full((seen.sum(), 2), 40.0)])
        window.push(boxes.astype(np.float32), rng.uniform(0.3, 1.0, seen.sum()))
        features, visible, ids = window.rows()
        expected = tracks_to_rows(features, visible & (ids >= 0), ids)
        for got, want in zip(window.track_rows(), expected):
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want)
