"""A camera detector's behaviour over projected boxes, then ByteTrack: what a planner without ground truth sees.

Logs without images have perfect projected boxes (`projection`). A detector on the mosaic misses some
objects, places its boxes a little off, reports a few things that are not there and, where an object
lies in the overlap of two cameras, finds it in both cells. `detect` draws all four from the projection;
`track_detections` runs `ByteTracker` over the result, and the track ids, never the objects' own, group
the boxes into the rows the network reads (`tracked_rows`).

Detection probability of a box (one formula, `detection_probability`):

    p = recall_max * range_term(distance) * size_term(min(w, h)) * (1 - occlusion_miss * covered)

- range_term: a logistic falling through 1/2 at range_50 m (width range_width m): contrast and blur
  cost a camera detector recall with distance beyond what pixel size alone explains.
- size_term: a logistic in the box's smaller side in mosaic pixels, 1/2 at size_50_px.
- covered: the largest fraction of the box that one nearer box of the same frame covers.

A detection's confidence is its probability p, so ByteTrack's two score levels mean what they mean on
a detector: confident boxes start tracks, weak ones only continue them. Box corners get noise of
sigma_px + relative_sigma * (w or h) (`noise.jitter_boxes`). False positives: a Poisson number per
frame, each a box of log-uniform size in a random cell with a random class and a low score.

Where the defaults come from is written in the README (section "Detector model"). Every draw comes from
the caller's seeded generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.checks import bool_field, float_field
from boxplan.perception.classes import NUM_CLASSES
from boxplan.perception.mosaic import Mosaic, default_mosaic
from boxplan.perception.noise import jitter_boxes
from boxplan.perception.projection import Projection, _intersection
from boxplan.perception.tracker import TrackerConfig, track_sequence, tracks_to_rows


@dataclass(frozen=True)
class DetectionModelConfig:
    """Knobs of the detector model (see the module docstring); enabled False: perfect projected boxes
    with the objects' own identities (the upper bound)."""

    enabled: bool = True
    recall_max: float = 0.9
    range_50: float = 70.0
    range_width: float = 10.0
    size_50_px: float = 4.0
    size_width_px: float = 1.0
    occlusion_miss: float = 0.8
    sigma_px: float = 0.3
    relative_sigma: float = 0.04
    false_positives: float = 0.2
    """Expected false positives per mosaic frame."""
    false_positive_size_px: tuple[float, float] = (4.0, 40.0)
    false_positive_score: tuple[float, float] = (0.1, 0.6)
    second_view: bool = True
    """Detect an object in both cells where it lies in two cameras' overlap."""

    def __post_init__(self) -> None:
        bool_field(self, "enabled")
        bool_field(self, "second_view")
        for name in ("recall_max", "occlusion_miss"):
            float_field(self, name, low=0.0, high=1.0)
        for name in ("range_50", "sigma_px", "relative_sigma", "false_positives"):
            float_field(self, name, low=0.0)
        for name in ("range_width", "size_width_px", "size_50_px"):
            float_field(self, name, above=0.0)
        _pair(self, "false_positive_size_px", 0.0, np.inf)
        _pair(self, "false_positive_score", 0.0, 1.0)


def _pair(obj: DetectionModelConfig, name: str, low: float, high: float) -> None:
    value = getattr(obj, name)
    if isinstance(value, list):  # from TOML or JSON
        value = tuple(value)
        object.__setattr__(obj, name, value)
    ok = isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok or not (low < value[0] <= value[1] <= high if name.endswith("_px") else low <= value[0] <= value[1] <= high):
        raise ValueError(f"DetectionModelConfig.{name} must be (low, high) with {low} <= low <= high <= {high}, got {value!r}")
    object.__setattr__(obj, name, (float(value[0]), float(value[1])))


@dataclass(frozen=True)
class DetectedBoxes:
    """One detector output per frame, R rows by T steps (a row need not be one object over time).

    features [R, T, 5] float32 (class, x_tl, y_tl, w, h); visible [R, T] bool (detected); scores [R, T]
    float64; source [R] int64: the object a row's boxes are views of (rows 0..N-1 its main view, N..2N-1
    its second view), -1 for false-positive rows; shown [N, T] bool: the main view was in the projection
    (an object a perfect detector would find), detected [N, T] bool: the model found its main view.
    """

    features: np.ndarray
    visible: np.ndarray
    scores: np.ndarray
    source: np.ndarray
    shown: np.ndarray
    detected: np.ndarray


def _logistic(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # 1 / (1 + exp(-x)) without overflow


def detection_probability(
    distance: np.ndarray, min_side_px: np.ndarray, covered: np.ndarray, config: DetectionModelConfig
) -> np.ndarray:
    """p [...] of the module docstring, from distance (m), the box's smaller side (mosaic px) and the
    covered fraction in [0, 1], all [...] (broadcast)."""
    c = config
    rng_term = _logistic((c.range_50 - np.asarray(distance, dtype=np.float64)) / c.range_width)
    size_term = _logistic((np.asarray(min_side_px, dtype=np.float64) - c.size_50_px) / c.size_width_px)
    return c.recall_max * rng_term * size_term * (1.0 - c.occlusion_miss * np.asarray(covered, dtype=np.float64))


def covered_fraction(features: np.ndarray, visible: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """[N, T] largest fraction of each visible box covered by one nearer visible box of the same step.

    features [N, T, 5] mosaic boxes, visible [N, T], distance [N, T] m. Boxes of different cameras lie
    in different cells, so comparing every pair of a step is the same as comparing within cameras.
    """
    corners = np.concatenate([features[..., 1:3], features[..., 1:3] + features[..., 3:5]], axis=-1)
    a = np.moveaxis(corners, 0, 1)  # [T, N, 4]
    inter, area_i, _ = _intersection(a[:, :, None, :], a[:, None, :, :])  # [T, N(i), N(j)]
    d = np.where(visible, distance, np.inf).T  # [T, N]
    vis = visible.T
    nearer = vis[:, None, :] & vis[:, :, None] & (d[:, None, :] < d[:, :, None])
    frac = np.where(nearer, inter / np.maximum(area_i, 1e-9), 0.0)
    return np.clip(frac.max(axis=2, initial=0.0), 0.0, 1.0).T


def detect(
    projection: Projection, rng: np.random.Generator, config: DetectionModelConfig, mosaic: Mosaic | None = None
) -> DetectedBoxes:
    """Draw a detector's output from the projection of N objects over T steps ([N, T] arrays)."""
    features = np.asarray(projection.features, dtype=np.float32)
    shown = np.asarray(projection.visible, dtype=bool)
    n, t = shown.shape
    distance = np.where(shown, projection.distance, np.inf)
    covered = covered_fraction(features, shown, np.nan_to_num(distance, posinf=1e9))
    views = [(features, shown)]
    if config.second_view:
        views.append((np.asarray(projection.second_features, dtype=np.float32), shown & projection.second_visible))
    feats, vis, scores = [], [], []
    for f, v in views:
        p = np.where(v, detection_probability(distance, np.minimum(f[..., 3], f[..., 4]), covered, config), 0.0)
        found = v & (rng.random((n, t)) < p)
        feats.append(jitter_boxes(f, found, config.sigma_px, rng, relative_sigma=config.relative_sigma))
        vis.append(found)
        scores.append(np.where(found, p, 0.0))
    fp_f, fp_v, fp_s = false_positives(t, rng, config, mosaic or default_mosaic())
    source = np.concatenate([np.arange(n), np.arange(n) if config.second_view else np.zeros(0, dtype=np.int64)])
    features_all = np.concatenate(feats + [fp_f])
    visible_all = np.concatenate(vis + [fp_v])
    features_all[~visible_all] = 0.0
    return DetectedBoxes(
        features=features_all,
        visible=visible_all,
        scores=np.concatenate(scores + [fp_s]),
        source=np.concatenate([source.astype(np.int64), np.full(fp_v.shape[0], -1, dtype=np.int64)]),
        shown=shown,
        detected=vis[0],
    )


def false_positives(
    steps: int, rng: np.random.Generator, config: DetectionModelConfig, mosaic: Mosaic
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features [F, T, 5], visible [F, T], scores [F, T]): a Poisson(false_positives) count of boxes per
    step, each inside a random camera's cell, F the largest count."""
    counts = rng.poisson(config.false_positives, size=steps)
    f = int(counts.max(initial=0))
    feats = np.zeros((f, steps, 5), dtype=np.float32)
    scores = np.zeros((f, steps))
    visible = np.arange(f)[:, None] < counts[None, :]
    k = int(visible.sum())
    if k == 0:
        return feats, visible, scores
    cells = mosaic.rect[np.isfinite(mosaic.rect[:, 0])]  # [C, 4] (x0, y0, w, h)
    cell = cells[rng.integers(len(cells), size=k)]
    lo, hi = np.log(config.false_positive_size_px)
    wh = np.minimum(np.exp(rng.uniform(lo, hi, size=(k, 2))), cell[:, 2:4])
    xy = cell[:, :2] + rng.random((k, 2)) * (cell[:, 2:4] - wh)
    cls = rng.integers(NUM_CLASSES, size=k)
    feats[visible] = np.column_stack([cls, xy, wh]).astype(np.float32)
    scores[visible] = rng.uniform(*config.false_positive_score, size=k)
    return feats, visible, scores


def track_detections(detections: DetectedBoxes, config: TrackerConfig | None = None) -> np.ndarray:
    """[R, T] int64 ByteTrack ids of the detections (-1: dropped: too weak, or a track never confirmed)."""
    return track_sequence(detections.features, detections.visible, detections.scores, config)


def tracked_rows(detections: DetectedBoxes, track_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features [K, T, 5], visible [K, T], class [K] int64): one row per track, the detector's boxes
    where the track was matched; class: the track's most recent detected class."""
    return rows_of_tracks(detections.features, detections.visible, track_ids)


def rows_of_tracks(
    features: np.ndarray, visible: np.ndarray, track_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`tracked_rows` of per-step detections features [R, T, 5], visible [R, T], track_ids [R, T] (as
    `TrackWindow.rows` gives them)."""
    feats, vis, _ = tracks_to_rows(features, visible & (track_ids >= 0), track_ids)
    return feats, vis, track_classes(feats, vis)


def track_classes(features: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """[K] int64 each track row's most recent detected class (features [K, T, 5], visible [K, T])."""
    last = np.where(visible.any(axis=1), visible.shape[1] - 1 - np.argmax(visible[:, ::-1], axis=1), 0)
    return features[np.arange(len(features)), last, 0].astype(np.int64)


def identity_switches(track_ids: np.ndarray, objects: int) -> int:
    """Identity switches of the main views (CLEAR MOT's IDSW): the times an object's track id differs
    from the id it had at its previous tracked step. track_ids [R, T]; rows 0..objects-1 are the
    objects' main views (as `detect` lays them out)."""
    ids = np.asarray(track_ids)[:objects]
    total = 0
    for row in ids:
        seen = row[row >= 0]
        total += int(np.count_nonzero(seen[1:] != seen[:-1]))
    return total


DISTANCE_BINS = (0.0, 10.0, 20.0, 30.0, 50.0, 80.0, np.inf)
"""Bin edges (m) of `miss_counts`."""


def miss_counts(distance: np.ndarray, shown: np.ndarray, detected: np.ndarray, bins: tuple[float, ...] = DISTANCE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """(shown [len(bins) - 1], missed [len(bins) - 1]) int64: objects a perfect detector would find, and
    those the model missed, by camera distance. distance, shown, detected: [...] alike."""
    d = np.asarray(distance)[shown]
    miss = ~np.asarray(detected)[shown]
    b = np.clip(np.searchsorted(np.asarray(bins), d, side="right") - 1, 0, len(bins) - 2)
    return np.bincount(b, minlength=len(bins) - 1), np.bincount(b, weights=miss, minlength=len(bins) - 1).astype(np.int64)
