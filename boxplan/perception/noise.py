"""Ablation knobs that make projected ground-truth boxes look like a detector's and a tracker's output.

- box noise: Gaussian noise of `box_sigma_px` mosaic pixels on each box corner (x0, y0, x1, y1),
  independently per object and step (detector jitter); boxes keep w, h >= min_size_px.
- detection drop: each visible box is dropped with probability `drop_rate` (missed detections).
- id switch: at each visible step after an object's first, with probability `id_switch_rate` the object
  continues under a fresh track id (a tracker's identity switch). `tracks_to_rows` in `tracker` turns
  the ids into one row per track, so a switch splits an object's history in two rows.

Every function takes a seeded `numpy.random.Generator`, so an ablation run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.checks import float_field


@dataclass(frozen=True)
class NoiseConfig:
    """box_sigma_px >= 0; drop_rate and id_switch_rate in [0, 1]; all zero: no noise."""

    box_sigma_px: float = 0.0
    drop_rate: float = 0.0
    id_switch_rate: float = 0.0
    min_size_px: float = 1.0

    def __post_init__(self) -> None:
        float_field(self, "box_sigma_px", low=0.0)
        for name in ("drop_rate", "id_switch_rate"):
            float_field(self, name, low=0.0, high=1.0)
        float_field(self, "min_size_px", above=0.0)


@dataclass(frozen=True)
class NoisyBoxes:
    """features [N, T, 5] float32 (class, x_tl, y_tl, w, h), zero where not visible; visible [N, T];
    track_ids [N, T] int64, -1 where not visible."""

    features: np.ndarray
    visible: np.ndarray
    track_ids: np.ndarray


def jitter_boxes(
    features: np.ndarray,
    visible: np.ndarray,
    sigma_px: float,
    rng: np.random.Generator,
    min_size_px: float = 1.0,
    relative_sigma: float = 0.0,
) -> np.ndarray:
    """Gaussian noise on the corners of visible boxes.

    features: [..., 5] (class, x_tl, y_tl, w, h); visible: [...] bool. Each corner coordinate gets noise
    of standard deviation sigma_px + relative_sigma * (the box's w for x, h for y): a detector's error
    grows with the object's size in the image. Returns a float32 copy; the class and invisible entries
    are unchanged; each box keeps w, h >= min_size_px (about its noisy centre).
    """
    out = np.array(features, dtype=np.float32, copy=True)
    if sigma_px == 0 and relative_sigma == 0:
        return out
    vis = np.asarray(visible, dtype=bool)
    b = out[vis].astype(np.float64)
    x0, y0 = b[:, 1], b[:, 2]
    x1, y1 = x0 + b[:, 3], y0 + b[:, 4]
    sx, sy = sigma_px + relative_sigma * b[:, 3], sigma_px + relative_sigma * b[:, 4]
    n = rng.standard_normal(size=(b.shape[0], 4)) * np.stack([sx, sy, sx, sy], axis=1)
    x0, y0, x1, y1 = x0 + n[:, 0], y0 + n[:, 1], x1 + n[:, 2], y1 + n[:, 3]
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    w = np.maximum(np.abs(x1 - x0), min_size_px)
    h = np.maximum(np.abs(y1 - y0), min_size_px)
    b[:, 1], b[:, 2], b[:, 3], b[:, 4] = cx - 0.5 * w, cy - 0.5 * h, w, h
    out[vis] = b.astype(np.float32)
    return out


def drop_detections(visible: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """visible [...] bool -> a copy with each true entry turned false with probability `rate`."""
    vis = np.asarray(visible, dtype=bool)
    if rate == 0:
        return vis.copy()
    return vis & (rng.random(vis.shape) >= rate)


def switch_ids(
    track_ids: np.ndarray, visible: np.ndarray, rate: float, rng: np.random.Generator, next_id: int | None = None
) -> np.ndarray:
    """Identity switches along time.

    track_ids: [N, T] int64 (an object's id per step); visible: [N, T] bool. At each visible step after
    an object's first visible step, with probability `rate`, that step and all later ones of the row
    get a fresh id (from next_id, default max id + 1, counting up). Returns [N, T] int64, -1 where not
    visible.
    """
    ids = np.where(visible, np.asarray(track_ids, dtype=np.int64), -1)
    if rate == 0 or ids.size == 0:
        return ids
    seen_before = np.cumsum(visible, axis=1) > 1  # not the first visible step
    switch = visible & seen_before & (rng.random(ids.shape) < rate)
    n_switch = int(switch.sum())
    if n_switch == 0:
        return ids
    start = int(ids.max()) + 1 if next_id is None else int(next_id)
    # Fresh id of the latest switch at or before each step (0 = none yet), row by row.
    fresh = np.zeros(ids.shape, dtype=np.int64)
    fresh[switch] = np.arange(1, n_switch + 1)
    latest = np.maximum.accumulate(fresh, axis=1)
    out = np.where(latest > 0, start + latest - 1, ids)
    return np.where(visible, out, -1)


def apply_noise(
    features: np.ndarray, visible: np.ndarray, config: NoiseConfig, rng: np.random.Generator
) -> NoisyBoxes:
    """Drop, jitter and switch ids of projected boxes: features [N, T, 5], visible [N, T] (row n is
    object n; its id starts as n)."""
    features, visible = np.asarray(features), np.asarray(visible, dtype=bool)
    if features.ndim != 3 or features.shape[-1] != 5 or visible.shape != features.shape[:2]:
        raise ValueError(f"apply_noise: features must be [N, T, 5] and visible [N, T], got {features.shape}, {visible.shape}")
    vis = drop_detections(visible, config.drop_rate, rng)
    feats = jitter_boxes(features, vis, config.box_sigma_px, rng, config.min_size_px)
    feats[~vis] = 0.0
    base = np.broadcast_to(np.arange(visible.shape[0])[:, None], visible.shape)
    ids = switch_ids(base, vis, config.id_switch_rate, rng, next_id=visible.shape[0])
    return NoisyBoxes(features=feats, visible=vis, track_ids=ids)
