"""Helpers shared by the model tests (and the DDP worker script)."""

from __future__ import annotations

from dataclasses import fields

import torch

from boxplan.model import ModelConfig
from boxplan.scene.batch import Batch


def tiny_config(**overrides) -> ModelConfig:
    """A narrow network over a 2 s horizon on `bev` agents (the synthetic batches'): fast enough for
    training tests."""
    values = dict(hidden=32, context=16, heads=2, horizon=20, agent_repr="bev", agent_features=20)
    values.update(overrides)
    return ModelConfig(**values)


def _garbage(shape, dtype, gen: torch.Generator, value: float) -> torch.Tensor:
    if dtype == torch.bool:
        return torch.zeros(shape, dtype=torch.bool)
    if dtype == torch.int64:
        return torch.randint(-1000, 1000, shape, generator=gen)
    if value != value:  # NaN
        return torch.full(shape, float("nan"))
    return (torch.rand(shape, generator=gen) * 2 - 1) * value


def _widen(t: torch.Tensor, dim: int, front: int, back: int, gen, value) -> torch.Tensor:
    """Insert `front` and append `back` garbage slices along `dim`."""
    parts = []
    for n in (front, back):
        shape = list(t.shape)
        shape[dim] = n
        parts.append(_garbage(shape, t.dtype, gen, value))
    return torch.cat([parts[0], t, parts[1]], dim=dim)


def pad_with_garbage(batch: Batch, value: float = 1e30, seed: int = 0) -> Batch:
    """The same samples with more padding, and garbage (never zeros) wherever a mask is False.

    One invalid agent and one invalid map element are inserted before the valid ones and two more
    appended; three invalid history steps are appended (to ego and agents); four invalid points per map
    element are appended. Valid entries keep their values.
    """
    gen = torch.Generator().manual_seed(seed)
    f = {fld.name: getattr(batch, fld.name) for fld in fields(batch)}
    for name in ("agents", "agents_mask", "agents_type", "agents_future", "agents_future_mask"):
        f[name] = _widen(f[name], 1, 1, 2, gen, value)
    for name in ("map_points", "map_mask", "map_type"):
        f[name] = _widen(f[name], 1, 1, 2, gen, value)
    for name in ("map_points", "map_mask"):
        f[name] = _widen(f[name], 2, 0, 4, gen, value)
    for name in ("agents", "agents_mask"):
        f[name] = _widen(f[name], 2, 0, 3, gen, value)
    for name in ("ego_history", "ego_history_mask"):
        f[name] = _widen(f[name], 1, 0, 3, gen, value)
    # Garbage at every invalid position, including those inside the original padding.
    for data, mask in (("ego_history", "ego_history_mask"), ("agents", "agents_mask"), ("map_points", "map_mask")):
        noise = _garbage(f[data].shape, f[data].dtype, gen, value)
        f[data] = torch.where(f[mask].unsqueeze(-1), f[data], noise)
    for types, mask in (("agents_type", "agents_mask"), ("map_type", "map_mask")):
        noise = _garbage(f[types].shape, f[types].dtype, gen, value)
        f[types] = torch.where(f[mask].any(-1), f[types], noise)
    return Batch(**f)


def training_case(epochs: int = 2, **train_overrides):
    """A tiny training run: (TrainConfig, BatchDataset of 24 synthetic samples)."""
    from boxplan.losses import LossWeights
    from boxplan.model import BatchDataset, TrainConfig, random_batch

    data = BatchDataset(random_batch(24, agents=4, map_elements=5, history=6, points=5, horizon=20, seed=5))
    values = dict(
        epochs=epochs, batch_size=4, lr=3e-3, seed=3, val_fraction=0.25, device="cpu",
        model=tiny_config(), loss=LossWeights(imitation=1.0),
    )
    values.update(train_overrides)
    return TrainConfig(**values), data
