"""In-memory data sets for training and benchmarks, and random but plausible Batches.

Training reads any object with `__len__` and `get_batch(indices) -> Batch` (boxplan.scene.cache's
FeatureCache on disk, `BatchDataset` here in memory).
"""

from __future__ import annotations

import numpy as np
import torch

from boxplan.scene.batch import Batch
from boxplan.scene.features import BEV_FEATURES, IMAGE_BOX_FEATURES
from boxplan.scene.scenario import NUM_AGENT_TYPES, NUM_MAP_TYPES


class BatchDataset:
    """A data set held as one Batch: sample i is `batch.index(i)`."""

    def __init__(self, batch: Batch):
        self.batch = batch

    def __len__(self) -> int:
        return len(self.batch)

    def get_batch(self, indices: np.ndarray) -> Batch:
        """The samples at `indices` ([K] int, any order) as one Batch."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1 or len(idx) == 0 or idx.min() < 0 or idx.max() >= len(self):
            raise IndexError(f"indices must be a non-empty 1-D array within [0, {len(self)})")
        return self.batch.index(torch.from_numpy(idx))


def _arc(speed: np.ndarray, yaw_rate: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses on constant-speed, constant-yaw-rate arcs through the origin facing +x.

    speed, yaw_rate: [B]; t: [S] seconds (negative = the past) -> x, y, yaw each [B, S].
    """
    w = yaw_rate[:, None]
    d = speed[:, None] * t[None, :]
    wt = w * t[None, :]
    small = np.abs(w) < 1e-6
    safe = np.where(small, 1.0, w)
    x = np.where(small, d, speed[:, None] * np.sin(wt) / safe)
    y = np.where(small, 0.5 * d * wt, speed[:, None] * (1.0 - np.cos(wt)) / safe)
    return x, y, wt


def random_batch(
    batch_size: int = 4,
    agents: int = 8,
    map_elements: int = 16,
    history: int = 21,
    points: int = 20,
    horizon: int = 80,
    agent_repr: str = "bev",
    dt: float = 0.1,
    seed: int = 0,
) -> Batch:
    """A Batch of synthetic but plausible samples (for tests, benchmarks and smoke runs).

    The ego drives a constant-speed (2-15 m/s), constant-yaw-rate arc through the origin; its history
    and the target (the arc continued for `horizon` steps) lie on it. Agents move at constant velocity
    within 40 m; map elements are straight 40 m polylines. Each sample has a random number of valid
    agents (at least one) and map elements, and agents may miss their first history steps, so the
    padding and masks are exercised. Deterministic for a seed.
    """
    if agent_repr not in ("bev", "image_boxes"):
        raise ValueError(f"agent_repr must be 'bev' or 'image_boxes', got {agent_repr!r}")
    rng = np.random.default_rng(seed)
    b, n, m, h, p, t = batch_size, agents, map_elements, history, points, horizon
    speed = rng.uniform(2.0, 15.0, b)
    yaw_rate = rng.uniform(-0.15, 0.15, b)
    t_hist = (np.arange(h) - (h - 1)) * dt
    hx, hy, hyaw = _arc(speed, yaw_rate, t_hist)
    fx, fy, fyaw = _arc(speed, yaw_rate, np.arange(1, t + 1) * dt)
    ego = np.stack([hx, hy, np.cos(hyaw), np.sin(hyaw), speed[:, None] * np.cos(hyaw),
                    speed[:, None] * np.sin(hyaw)], axis=-1)
    ego_mask = np.ones((b, h), dtype=bool)
    ego_state = np.stack([speed, np.zeros(b), yaw_rate, yaw_rate / speed], axis=-1)

    pos0 = rng.uniform(-40.0, 40.0, (b, n, 2))
    yaw0 = rng.uniform(-np.pi, np.pi, (b, n))
    v = rng.uniform(0.0, 12.0, (b, n))
    vel = np.stack([v * np.cos(yaw0), v * np.sin(yaw0)], axis=-1)
    types = rng.integers(1, NUM_AGENT_TYPES, (b, n))
    size = np.stack([rng.uniform(3.5, 6.0, (b, n)), rng.uniform(1.6, 2.5, (b, n))], axis=-1)
    steps_h = t_hist[None, None, :, None]
    hist_xy = pos0[:, :, None, :] + vel[:, :, None, :] * steps_h
    n_valid = rng.integers(1, n + 1, b)
    agent_valid = np.arange(n)[None, :] < n_valid[:, None]
    first_seen = rng.integers(0, h // 2, (b, n))
    agents_mask = agent_valid[:, :, None] & (np.arange(h)[None, None, :] >= first_seen[:, :, None])
    if agent_repr == "bev":
        onehot = np.eye(NUM_AGENT_TYPES)[types]
        feats = np.concatenate([
            hist_xy, np.cos(yaw0)[..., None, None].repeat(h, 2), np.sin(yaw0)[..., None, None].repeat(h, 2),
            np.broadcast_to(vel[:, :, None, :], (b, n, h, 2)), np.broadcast_to(size[:, :, None, :], (b, n, h, 2)),
            np.broadcast_to(onehot[:, :, None, :], (b, n, h, NUM_AGENT_TYPES)),
        ], axis=-1)
        assert feats.shape[-1] == BEV_FEATURES
    else:
        cls = rng.integers(0, 10, (b, n))
        box = np.concatenate([rng.uniform(0.0, 600.0, (b, n, h, 2)), rng.uniform(5.0, 200.0, (b, n, h, 2))], -1)
        feats = np.concatenate([np.broadcast_to(cls[:, :, None, None], (b, n, h, 1)), box], axis=-1)
        assert feats.shape[-1] == IMAGE_BOX_FEATURES
    feats = np.where(agents_mask[..., None], feats, 0.0)
    fut_t = np.arange(1, t + 1)[None, None, :, None] * dt
    fut_xy = pos0[:, :, None, :] + vel[:, :, None, :] * fut_t
    agents_future = np.concatenate([
        fut_xy, np.broadcast_to(yaw0[:, :, None, None], (b, n, t, 1)),
        np.broadcast_to(size[:, :, None, :], (b, n, t, 2)),
    ], axis=-1)
    agents_future_mask = np.broadcast_to(agent_valid[:, :, None], (b, n, t)).copy()
    agents_future = np.where(agents_future_mask[..., None], agents_future, 0.0)

    start = rng.uniform(-40.0, 40.0, (b, m, 2))
    heading = rng.uniform(-np.pi, np.pi, (b, m))
    tangent = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    s = np.linspace(0.0, 40.0, p)
    map_xy = start[:, :, None, :] + s[None, None, :, None] * tangent[:, :, None, :]
    map_points = np.concatenate([map_xy, np.broadcast_to(tangent[:, :, None, :], (b, m, p, 2))], axis=-1)
    m_valid = rng.integers(1, m + 1, b)
    map_mask = np.broadcast_to((np.arange(m)[None, :] < m_valid[:, None])[:, :, None], (b, m, p)).copy()
    map_points = np.where(map_mask[..., None], map_points, 0.0)
    map_type = np.where(map_mask[:, :, 0], rng.integers(0, NUM_MAP_TYPES, (b, m)), 0)

    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return Batch(
        ego_history=f32(ego),
        ego_history_mask=torch.from_numpy(ego_mask),
        ego_state=f32(ego_state),
        agents=f32(feats),
        agents_mask=torch.from_numpy(agents_mask),
        agents_type=torch.from_numpy(np.where(agent_valid, types, 0).astype(np.int64)),
        agents_future=f32(agents_future),
        agents_future_mask=torch.from_numpy(agents_future_mask),
        map_points=f32(map_points),
        map_mask=torch.from_numpy(map_mask),
        map_type=torch.from_numpy(map_type.astype(np.int64)),
        target=f32(np.stack([fx, fy, fyaw], axis=-1)),
        target_mask=torch.ones(b, t, dtype=torch.bool),
    )
