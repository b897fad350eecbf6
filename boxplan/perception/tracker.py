"""ByteTrack-style multi-object tracking over 2D boxes (Zhang et al., "ByteTrack", ECCV 2022).

Why our own code: the maintained ByteTrack implementations ship inside detector frameworks
(ultralytics, yolox, supervision) that pull torchvision-and-more stacks or their own trackers' configs,
and the small standalone pip packages are unmaintained forks; the algorithm itself is a page of numpy
plus `scipy.optimize.linear_sum_assignment`, both already our dependencies.

Per frame (`ByteTracker.update`):
1. Predict every track with a constant-velocity Kalman filter on (cx, cy, w, h) (noise scaled by the
   box's size, as in BoT-SORT's xywh filter; a lost track's size velocity is zeroed, as in ByteTrack).
2. Split detections by score: high (>= high_score) and low (low_score <= s < high_score).
3. First association: tracked and lost tracks against high detections, cost 1 - IoU, Hungarian
   assignment; pairs with IoU <= match_iou (or of different classes, when class_aware) are refused.
4. Second association: still-unmatched tracked tracks against the low detections (IoU > low_match_iou),
   which keeps a track alive through a partial occlusion that lowers its detector score.
5. Tentative tracks (born last frame) against the remaining high detections (IoU > tentative_match_iou);
   matched ones are confirmed, unmatched ones die.
6. Unmatched tracked tracks become lost; a track lost for more than max_age frames dies; a lost track
   matched again keeps its id (short occlusions do not change ids).
7. Remaining high detections with score >= new_track_score start tentative tracks (confirmed at once on
   the first frame).

Boxes are (x_tl, y_tl, w, h) in pixels, as in the mosaic feature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

from boxplan.checks import bool_field, float_field, int_field

TENTATIVE, TRACKED, LOST = 0, 1, 2

_F = np.eye(8)
_F[:4, 4:] = np.eye(4)  # constant velocity, one frame per step
_H = np.eye(4, 8)


@dataclass(frozen=True)
class TrackerConfig:
    """ByteTrack's thresholds (its defaults, with IoU thresholds written as IoU rather than 1 - IoU)."""

    high_score: float = 0.5
    low_score: float = 0.1
    new_track_score: float = 0.6
    match_iou: float = 0.2
    low_match_iou: float = 0.5
    tentative_match_iou: float = 0.3
    max_age: int = 30
    class_aware: bool = True
    std_weight_position: float = 1.0 / 20.0
    std_weight_velocity: float = 1.0 / 160.0

    def __post_init__(self) -> None:
        for name in ("high_score", "low_score", "new_track_score", "match_iou", "low_match_iou", "tentative_match_iou"):
            float_field(self, name, low=0.0, high=1.0)
        for name in ("std_weight_position", "std_weight_velocity"):
            float_field(self, name, above=0.0)
        int_field(self, "max_age", low=0)
        bool_field(self, "class_aware")
        if not 0.0 <= self.low_score <= self.high_score <= 1.0:
            raise ValueError(f"TrackerConfig: need 0 <= low_score <= high_score <= 1, got {self.low_score}, {self.high_score}")
        if self.max_age < 0:
            raise ValueError(f"TrackerConfig.max_age must be >= 0, got {self.max_age}")


@dataclass(frozen=True)
class TrackUpdate:
    """One frame's tracking result.

    det_track_id: [D] int64 confirmed track id of each input detection, -1 where it joined none (too low
        a score, or it started a tentative track).
    det_tentative_id: [D] int64 id of the tentative track a detection started, -1 otherwise; the id
        becomes a confirmed one if the track is matched next frame.
    ids: [K] int64 confirmed tracks updated this frame, in detection order; boxes [K, 4] float64 their
        filtered (x_tl, y_tl, w, h); classes [K] int64; scores [K] float64 of their detections.
    """

    det_track_id: np.ndarray
    det_tentative_id: np.ndarray
    ids: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray


def xywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    """[..., 4] (x_tl, y_tl, w, h) -> [..., 4] (x0, y0, x1, y1)."""
    return np.concatenate([b[..., :2], b[..., :2] + b[..., 2:4]], axis=-1)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every pair: a [A, 4], b [B, 4] corner boxes (x0, y0, x1, y1) -> [A, B] float64 (0 where
    the union is empty). One compiled pass: a frame's ~100 tracks by ~60 detections, three times a
    frame, were a dozen broadcast temporaries each in numpy."""
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 4)
    out = np.empty((a.shape[0], b.shape[0]))
    _iou_pairs(a, b, out)
    return out


@njit(cache=True)
def _iou_pairs(a, b, out):
    """out[i, j] = IoU(a[i], b[j]), IEEE float64 in a fixed order (no fastmath)."""
    for i in range(a.shape[0]):
        area_a = (a[i, 2] - a[i, 0]) * (a[i, 3] - a[i, 1])
        for j in range(b.shape[0]):
            iw = max(min(a[i, 2], b[j, 2]) - max(a[i, 0], b[j, 0]), 0.0)
            ih = max(min(a[i, 3], b[j, 3]) - max(a[i, 1], b[j, 1]), 0.0)
            inter = iw * ih
            union = area_a + (b[j, 2] - b[j, 0]) * (b[j, 3] - b[j, 1]) - inter
            out[i, j] = inter / union if union > 0 else 0.0


def match(iou: np.ndarray, min_iou: float, allowed: np.ndarray | None = None) -> np.ndarray:
    """Hungarian assignment maximising IoU. iou [A, B]; allowed [A, B] bool or None.

    Returns [M, 2] int64 (row, col) pairs with IoU > min_iou (and allowed).
    """
    if iou.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    ok = iou > min_iou
    if allowed is not None:
        ok &= allowed
    cost = np.where(ok, 1.0 - iou, 1e6)  # refused pairs: far costlier than any real match
    rows, cols = linear_sum_assignment(cost)
    keep = ok[rows, cols]
    return np.stack([rows[keep], cols[keep]], axis=1).astype(np.int64)


class ByteTracker:
    """Tracks 2D boxes frame by frame; call `update` once per frame (also with no detections).

    State, one row per live track, ids ascending: ids [K], mean [K, 8] (cx, cy, w, h and their
    velocities per frame), cov [K, 8, 8], cls [K], state [K] (TENTATIVE, TRACKED, LOST), lost_for [K].
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        """Forget all tracks; ids start again at 0."""
        self.frame = 0
        self.next_id = 0
        self.ids = np.zeros(0, dtype=np.int64)
        self.mean = np.zeros((0, 8))
        self.cov = np.zeros((0, 8, 8))
        self.cls = np.zeros(0, dtype=np.int64)
        self.state = np.zeros(0, dtype=np.int64)
        self.lost_for = np.zeros(0, dtype=np.int64)

    # Kalman filter, vectorised over tracks.
    def _size_std(self, wh: np.ndarray) -> np.ndarray:
        """[K, 4] (w, h, w, h) scale of the noise of (cx, cy, w, h)."""
        return np.concatenate([wh, wh], axis=1)

    def _initiate(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = _to_cxcywh(boxes)
        mean = np.concatenate([z, np.zeros_like(z)], axis=1)
        s = self._size_std(z[:, 2:])
        std = np.concatenate([2 * self.config.std_weight_position * s, 10 * self.config.std_weight_velocity * s], axis=1)
        return mean, _diag(std**2)

    def _predict(self) -> None:
        lost = self.state == LOST
        self.mean[lost, 6:] = 0.0
        s = self._size_std(self.mean[:, 2:4])
        std = np.concatenate([self.config.std_weight_position * s, self.config.std_weight_velocity * s], axis=1)
        self.mean = self.mean @ _F.T
        self.cov = _F @ self.cov @ _F.T + _diag(std**2)
        self.mean[:, 2:4] = np.maximum(self.mean[:, 2:4], 1e-3)

    def _kalman_update(self, t: np.ndarray, boxes: np.ndarray) -> None:
        z = _to_cxcywh(boxes)
        mean, cov = self.mean[t], self.cov[t]
        r = _diag((self.config.std_weight_position * self._size_std(mean[:, 2:4])) ** 2)
        s = _H @ cov @ _H.T + r  # [M, 4, 4]
        gain = np.linalg.solve(s, (cov @ _H.T).transpose(0, 2, 1)).transpose(0, 2, 1)  # [M, 8, 4]
        innov = z - mean[:, :4]
        self.mean[t] = mean + np.einsum("mij,mj->mi", gain, innov)
        self.cov[t] = cov - gain @ s @ gain.transpose(0, 2, 1)

    def predicted_boxes(self) -> np.ndarray:
        """[K, 4] (x_tl, y_tl, w, h) of the current track states."""
        return _to_xywh(self.mean[:, :4])

    def update(self, boxes: np.ndarray, scores: np.ndarray | None = None, classes: np.ndarray | None = None) -> TrackUpdate:
        """Advance one frame.

        boxes: [D, 4] float (x_tl, y_tl, w, h), w and h > 0. scores: [D] in [0, 1] (default 1: projected
        ground truth). classes: [D] int (default 0).
        """
        boxes, scores, classes = _check_detections(boxes, scores, classes)
        cfg = self.config
        self.frame += 1
        self._predict()
        d = boxes.shape[0]
        det_to_track = np.full(d, -1, dtype=np.int64)  # row into the track arrays
        track_matched = np.zeros(self.ids.shape[0], dtype=bool)
        det_xyxy = xywh_to_xyxy(boxes)
        trk_xyxy = xywh_to_xyxy(self.predicted_boxes())

        def associate(trk: np.ndarray, det: np.ndarray, min_iou: float) -> np.ndarray:
            """Match track rows `trk` to detections `det`; returns the detections left over."""
            iou = iou_matrix(trk_xyxy[trk], det_xyxy[det])
            allowed = self.cls[trk][:, None] == classes[det][None, :] if cfg.class_aware else None
            pairs = match(iou, min_iou, allowed)
            det_to_track[det[pairs[:, 1]]] = trk[pairs[:, 0]]
            track_matched[trk[pairs[:, 0]]] = True
            return np.delete(det, pairs[:, 1])

        high = np.flatnonzero(scores >= cfg.high_score)
        low = np.flatnonzero((scores >= cfg.low_score) & (scores < cfg.high_score))
        high_left = associate(np.flatnonzero(self.state != TENTATIVE), high, cfg.match_iou)
        associate(np.flatnonzero((self.state == TRACKED) & ~track_matched), low, cfg.low_match_iou)
        high_left = associate(np.flatnonzero(self.state == TENTATIVE), high_left, cfg.tentative_match_iou)

        det_track = np.full(d, -1, dtype=np.int64)
        matched_det = np.flatnonzero(det_to_track >= 0)
        t = det_to_track[matched_det]
        if t.size:
            self._kalman_update(t, boxes[matched_det])
            self.state[t] = TRACKED
            self.lost_for[t] = 0
            det_track[matched_det] = self.ids[t]
        # Unmatched: tracked -> lost; tentative or lost too long -> dead.
        unmatched = ~track_matched
        self.state[unmatched & (self.state == TRACKED)] = LOST
        self.lost_for[unmatched] += 1
        self._keep(~(unmatched & ((self.state == TENTATIVE) | (self.lost_for > cfg.max_age))))

        born = high_left[scores[high_left] >= cfg.new_track_score]
        new_ids = self._birth(boxes[born], classes[born], confirmed=self.frame == 1)
        det_tentative = np.full(d, -1, dtype=np.int64)
        if self.frame == 1:
            det_track[born] = new_ids
        else:
            det_tentative[born] = new_ids

        shown = np.flatnonzero(det_track >= 0)
        rows = np.searchsorted(self.ids, det_track[shown])  # ids are kept in ascending order
        return TrackUpdate(
            det_track_id=det_track,
            det_tentative_id=det_tentative,
            ids=det_track[shown],
            boxes=_to_xywh(self.mean[rows, :4]),
            classes=self.cls[rows],
            scores=scores[shown],
        )

    def _keep(self, keep: np.ndarray) -> None:
        for name in ("ids", "mean", "cov", "cls", "state", "lost_for"):
            setattr(self, name, getattr(self, name)[keep])

    def _birth(self, boxes: np.ndarray, classes: np.ndarray, confirmed: bool) -> np.ndarray:
        """Start tracks for `boxes` [n, 4]; returns their ids [n]."""
        n = boxes.shape[0]
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        if n == 0:
            return ids
        mean, cov = self._initiate(boxes)
        self.ids = np.concatenate([self.ids, ids])
        self.next_id += n
        self.mean = np.concatenate([self.mean, mean])
        self.cov = np.concatenate([self.cov, cov])
        self.cls = np.concatenate([self.cls, classes])
        self.state = np.concatenate([self.state, np.full(n, TRACKED if confirmed else TENTATIVE, dtype=np.int64)])
        self.lost_for = np.concatenate([self.lost_for, np.zeros(n, dtype=np.int64)])
        return ids


class TrackWindow:
    """A ByteTracker fed one frame at a time that remembers the last `frames` frames' detections and
    the ids they were given, so the window's tracks can be read at every step (a closed loop reads them
    each step; `track_sequence` reads a whole recorded sequence once).

    A track's first detection, made while the track was still tentative, is reported with the id the
    track was confirmed with one frame later.
    """

    def __init__(self, frames: int, config: TrackerConfig | None = None) -> None:
        if frames < 1:
            raise ValueError(f"TrackWindow: frames must be >= 1, got {frames}")
        self.frames = frames
        self.tracker = ByteTracker(config)
        self._features: list[np.ndarray] = []  # per frame [D, 5]
        self._ids: list[np.ndarray] = []  # per frame [D] confirmed id or -1
        self._tentative: list[np.ndarray] = []  # per frame [D] tentative id or -1

    def push(self, features: np.ndarray, scores: np.ndarray | None = None) -> TrackUpdate:
        """Track one frame's detections: features [D, 5] (class, x_tl, y_tl, w, h), scores [D] or None (1)."""
        features = np.asarray(features)
        if features.size == 0:
            features = features.reshape(0, 5)
        if features.ndim != 2 or features.shape[1] != 5:
            raise ValueError(f"TrackWindow.push: features must be [D, 5] (class, x_tl, y_tl, w, h), got {features.shape}")
        up = self.tracker.update(features[:, 1:5], scores, features[:, 0].astype(np.int64))
        self._features.append(features)
        self._ids.append(up.det_track_id)
        self._tentative.append(up.det_tentative_id)
        if len(self._features) > self.frames:
            del self._features[0], self._ids[0], self._tentative[0]
        return up

    def _window_ids(self) -> np.ndarray:
        """[sum D] int64 track id of every remembered detection, frame after frame (-1: none)."""
        empty = [np.zeros(0, dtype=np.int64)]
        ids, tentative = np.concatenate(self._ids + empty), np.concatenate(self._tentative + empty)
        late = (tentative >= 0) & np.isin(tentative, ids[ids >= 0])  # one isin over the window, not per frame
        return np.where(late, tentative, ids)

    def frame_ids(self) -> list[np.ndarray]:
        """Per remembered frame, oldest first, [D] int64 track id of each detection (-1: none)."""
        if not self._ids:
            return []
        return np.split(self._window_ids(), np.cumsum([len(f) for f in self._ids])[:-1])

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The window as per-step detections, (features [D, F, 5], visible [D, F], ids [D, F]) with F the
        frames remembered and D the most detections of one frame: `track_sequence`'s layout."""
        counts = np.array([len(f) for f in self._features], dtype=np.int64)
        d, f = int(counts.max(initial=0)), len(self._features)
        dtype = self._features[0].dtype if self._features else np.float64
        features = np.zeros((d, f, 5), dtype=dtype)
        visible = np.zeros((d, f), dtype=bool)
        ids = np.full((d, f), -1, dtype=np.int64)
        if d:  # every detection at (its rank in its frame, its frame)
            frame = np.repeat(np.arange(f), counts)
            rank = np.arange(frame.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
            features[rank, frame] = np.concatenate(self._features)
            visible[rank, frame] = True
            ids[rank, frame] = self._window_ids()
        return features, visible, ids

    def track_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`tracks_to_rows(*rows())` with the detections that have a track, without the per-frame
        layout in between: (features [K, F, 5], visible [K, F], ids [K]) for the K track ids of the
        window, ascending; a row is zero where its track was not seen. A frame holds each id once."""
        counts = np.array([len(f) for f in self._features], dtype=np.int64)
        f = len(self._features)
        dtype = self._features[0].dtype if self._features else np.float64
        ids = self._window_ids() if f else np.zeros(0, dtype=np.int64)
        use = ids >= 0
        unique, inverse = np.unique(ids[use], return_inverse=True)
        features = np.zeros((unique.size, f, 5), dtype=dtype)
        visible = np.zeros((unique.size, f), dtype=bool)
        if unique.size:
            frame = np.repeat(np.arange(f), counts)[use]
            features[inverse, frame] = np.concatenate(self._features)[use]
            visible[inverse, frame] = True
        return features, visible, unique


def track_sequence(
    features: np.ndarray, visible: np.ndarray, scores: np.ndarray | None = None, config: TrackerConfig | None = None
) -> np.ndarray:
    """Track mosaic boxes over time and return the track id of every (object, step).

    features: [N, T, 5] (class, x_tl, y_tl, w, h); visible: [N, T] bool; scores: [N, T] or None (1).
    Row n at step t is one detection of that frame; rows need not be the same object over time.
    Returns [N, T] int64 track ids, -1 where not visible or never part of a confirmed track (a track's
    first, tentative detection gets its id once the track is confirmed).
    """
    features, visible = np.asarray(features), np.asarray(visible)
    if features.ndim != 3 or features.shape[-1] != 5 or visible.shape != features.shape[:2]:
        raise ValueError(f"track_sequence: features must be [N, T, 5] and visible [N, T], got {features.shape}, {visible.shape}")
    window = TrackWindow(max(visible.shape[1], 1), config)
    rows = [np.flatnonzero(visible[:, t]) for t in range(visible.shape[1])]
    for t, r in enumerate(rows):
        window.push(features[r, t], None if scores is None else np.asarray(scores)[r, t])
    out = np.full(visible.shape, -1, dtype=np.int64)
    for t, (r, ids) in enumerate(zip(rows, window.frame_ids())):
        out[r, t] = ids
    return out


def tracks_to_rows(
    features: np.ndarray, visible: np.ndarray, track_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regroup per-step boxes into one row per track id (what the network's agent tensor wants).

    features [N, T, F], visible [N, T], track_ids [N, T] int (-1: dropped). Returns (features [K, T, F],
    visible [K, T], ids [K]) for the K distinct ids, ascending; a row is zero where its track was not seen.
    Two entries of one step with the same id: the later row wins.
    """
    features, visible, track_ids = np.asarray(features), np.asarray(visible), np.asarray(track_ids)
    if track_ids.shape != visible.shape or features.shape[:2] != visible.shape:
        raise ValueError(
            f"tracks_to_rows: features [N, T, F], visible and track_ids [N, T] must agree, got "
            f"{features.shape}, {visible.shape}, {track_ids.shape}"
        )
    use = visible & (track_ids >= 0)
    ids, inv = np.unique(track_ids[use], return_inverse=True)
    n, t = visible.shape
    steps = np.broadcast_to(np.arange(t), (n, t))[use]
    out = np.zeros((ids.size, t, features.shape[2]), dtype=features.dtype)
    vis = np.zeros((ids.size, t), dtype=bool)
    out[inv, steps] = features[use]
    vis[inv, steps] = True
    return out, vis, ids


def _check_detections(
    boxes: np.ndarray, scores: np.ndarray | None, classes: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 4)  # no detections, in whatever empty shape
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"ByteTracker.update: boxes must be [D, 4] (x_tl, y_tl, w, h), got {boxes.shape}")
    d = boxes.shape[0]
    if not np.all(np.isfinite(boxes)) or np.any(boxes[:, 2:] <= 0):
        raise ValueError("ByteTracker.update: boxes must be finite with w, h > 0")
    scores = np.ones(d) if scores is None else np.asarray(scores, dtype=np.float64)
    classes = np.zeros(d, dtype=np.int64) if classes is None else np.asarray(classes).astype(np.int64)
    if scores.shape != (d,) or classes.shape != (d,):
        raise ValueError(f"ByteTracker.update: scores and classes must be [{d}], got {scores.shape}, {classes.shape}")
    return boxes, scores, classes


def _to_cxcywh(b: np.ndarray) -> np.ndarray:
    return np.concatenate([b[:, :2] + 0.5 * b[:, 2:4], b[:, 2:4]], axis=1)


def _to_xywh(z: np.ndarray) -> np.ndarray:
    return np.concatenate([z[:, :2] - 0.5 * z[:, 2:4], z[:, 2:4]], axis=1)


def _diag(v: np.ndarray) -> np.ndarray:
    """[K, n] -> [K, n, n] diagonal matrices."""
    out = np.zeros(v.shape + (v.shape[-1],))
    idx = np.arange(v.shape[-1])
    out[:, idx, idx] = v
    return out
