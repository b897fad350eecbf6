"""Boundary checks shared by the metrics: shapes, dtypes, batch broadcasting. Errors name the field."""

from __future__ import annotations

import numpy as np


def poses_batch(poses: np.ndarray, name: str = "poses", min_steps: int = 1) -> np.ndarray:
    """`poses` as float64 [B, T, 3]; a single trajectory [T, 3] becomes B = 1."""
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [B, T, 3] or [T, 3] (x, y, yaw), got {np.shape(poses)}")
    if a.shape[1] < min_steps:
        raise ValueError(f"{name} must have at least {min_steps} steps, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (NaN or inf found)")
    return a


def series_batch(x: np.ndarray, shape: tuple[int, int], name: str, dtype: type = np.float64) -> np.ndarray:
    """A per-step series as `dtype` [B, T], broadcast from [T] or [B, T] to `shape`."""
    a = np.asarray(x, dtype=dtype)
    try:
        return np.broadcast_to(a, shape)
    except ValueError as err:
        raise ValueError(f"{name} must have shape [B, T] = {list(shape)} or [T], got {a.shape}") from err


def check_dt(dt: float) -> float:
    if not (isinstance(dt, (int, float, np.floating)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    return float(dt)


def agents_batch(
    batch: int,
    steps: int,
    agents: np.ndarray,
    agents_valid: np.ndarray,
    agents_size: np.ndarray,
    agents_type: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check and broadcast the tracks to the ego batch.

    agents: [N, T, 5] or [B, N, T, 5] (x, y, yaw, vx, vy) of box centres; agents_valid: [N, T] or
    [B, N, T] bool; agents_size: [N, 2] (length, width); agents_type: [N] AgentType values.
    Returns (states [B, N, T, 5], valid [B, N, T], size [N, 2], type [N]) (broadcast views, no copies).
    """
    a = np.asarray(agents, dtype=np.float64)
    if a.ndim not in (3, 4) or a.shape[-1] != 5 or a.shape[-2] != steps:
        raise ValueError(
            f"agents must have shape [N, T, 5] or [B, N, T, 5] with T = {steps} (x, y, yaw, vx, vy), got {a.shape}"
        )
    n = a.shape[-3]
    v = np.asarray(agents_valid, dtype=bool)
    # finiteness where valid, checked before broadcasting to the batch (no [B, N, T, 5] copy)
    try:
        bad = np.logical_and(~np.isfinite(a).all(axis=-1), v)
    except ValueError as err:
        raise ValueError(f"agents_valid {v.shape} does not match agents {a.shape} ([..., N, T])") from err
    if bad.any():
        raise ValueError("agents must be finite where agents_valid (NaN or inf found)")
    try:
        a = np.broadcast_to(a, (batch, n, steps, 5))
        v = np.broadcast_to(v, (batch, n, steps))
    except ValueError as err:
        raise ValueError(
            f"agents {np.shape(agents)} / agents_valid {np.shape(agents_valid)} do not match "
            f"[B, N, T] = [{batch}, {n}, {steps}]"
        ) from err
    size = np.asarray(agents_size, dtype=np.float64)
    if size.shape != (n, 2) or np.any(size <= 0):
        raise ValueError(f"agents_size must have shape [N, 2] = [{n}, 2] (length, width), positive; got {size.shape}")
    kind = np.asarray(agents_type)
    if kind.shape != (n,) or kind.dtype.kind not in "iu":
        raise ValueError(f"agents_type must be an integer array of shape [N] = [{n}] (AgentType), got {kind.shape}")
    return a, v, size, kind


def chunks(total: int, per_item: int, budget: int = 1_000_000) -> list[slice]:
    """Slices of [0, total) so that each chunk holds about `budget` elements of `per_item` each."""
    size = max(1, budget // max(1, per_item))
    return [slice(i, min(total, i + size)) for i in range(0, total, size)]
