"""Random raw plans for the refiner's tests and benchmark (numpy; nothing learned).

`random_plans` draws plans the way a learned planner gets them wrong: speed and turn profiles that
ask for more acceleration, jerk and curvature than the limits allow, plus per-step position and
heading jitter. With `harsh=True` (the benchmark's set) the raw plans break the limits by more, so
that limits are active in the refined plan, most of them longitudinal jerk, with a tail of
stop-and-go plans where many are.
"""

from __future__ import annotations

import numpy as np


def _unicycle(speed: np.ndarray, yaw_rate: np.ndarray, dt: float, substeps: int) -> np.ndarray:
    """Integrate (speed, yaw rate) [B, T*substeps] at dt/substeps from the origin -> poses [B, T, 3]."""
    h = dt / substeps
    yaw = np.cumsum(yaw_rate * h, axis=1)
    mid_yaw = yaw - 0.5 * yaw_rate * h
    x = np.cumsum(speed * np.cos(mid_yaw) * h, axis=1)
    y = np.cumsum(speed * np.sin(mid_yaw) * h, axis=1)
    poses = np.stack((x, y, yaw), axis=-1)
    return poses[:, substeps - 1 :: substeps]


def random_plans(
    rng: np.random.Generator, batch: int, horizon: int, dt: float = 0.1, harsh: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Raw plans and the ego states they start from.

    Returns raw [B, T, 3] (x, y, yaw at dt..T*dt, ego frame, ego at the origin facing +x) and
    ego_state [B, 5] (x, y, yaw, speed, lon_accel) at t0.
    """
    sub = 10
    n = horizon * sub
    seg = max(1, int(round(1.0 / (dt / sub))))  # profile segments of about 1 s
    n_seg = n // seg + 1
    v0 = rng.uniform(3.0 if harsh else 0.0, 20.0, size=(batch, 1))
    if harsh:
        acc_seg = rng.uniform(-5.0, 3.2, size=(batch, n_seg))
        lat_seg = rng.uniform(-5.5, 5.5, size=(batch, n_seg))
        pos_noise, yaw_noise = 0.01, 0.01
    else:
        acc_seg = rng.uniform(-1.5, 1.0, size=(batch, n_seg))
        lat_seg = rng.uniform(-1.0, 1.0, size=(batch, n_seg))
        pos_noise, yaw_noise = 0.002, 0.002
    acc = np.repeat(acc_seg, seg, axis=1)[:, :n]
    speed = np.maximum(v0 + np.cumsum(acc * dt / sub, axis=1), 0.0)
    lat = np.repeat(lat_seg, seg, axis=1)[:, :n]
    kappa = np.clip(lat / np.maximum(speed, 1.0) ** 2, -0.7, 0.7)
    raw = _unicycle(speed, kappa * speed, dt, sub)
    raw[..., :2] += rng.normal(0.0, pos_noise, size=raw[..., :2].shape)
    raw[..., 2] += rng.normal(0.0, yaw_noise, size=raw[..., 2].shape)
    raw[..., 2] = np.angle(np.exp(1j * raw[..., 2]))
    a0 = np.where(speed[:, 0] > 0.0, acc[:, 0], 0.0)
    ego = np.zeros((batch, 5))
    ego[:, 3] = v0[:, 0]
    ego[:, 4] = np.clip(a0, -3.0, 2.0)
    return raw, ego
