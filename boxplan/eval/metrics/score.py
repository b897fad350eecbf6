"""nuPlan's closed-loop score (CLS) arithmetic, per scenario and over scenarios.

CLS = prod(multipliers: no at-fault collisions, drivable area, making progress, driving direction)
      * (5 progress + 5 TTC + 4 speed limit + 2 comfortable) / 16.
The aggregate over scenarios is the plain mean.
"""

from __future__ import annotations

import numpy as np

MULTIPLIERS = ("no_at_fault_collisions", "drivable_area", "making_progress", "driving_direction")
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}


def closed_loop_score(
    *,
    no_at_fault_collisions: np.ndarray | float,
    drivable_area: np.ndarray | float,
    making_progress: np.ndarray | float,
    driving_direction: np.ndarray | float,
    progress: np.ndarray | float,
    ttc: np.ndarray | float,
    speed_limit: np.ndarray | float,
    comfort: np.ndarray | float,
) -> np.ndarray:
    """Per-scenario CLS from the metric scores (each [B] or a float, in [0, 1]) -> [B]."""
    parts = dict(
        no_at_fault_collisions=no_at_fault_collisions,
        drivable_area=drivable_area,
        making_progress=making_progress,
        driving_direction=driving_direction,
        progress=progress,
        ttc=ttc,
        speed_limit=speed_limit,
        comfort=comfort,
    )
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in parts.items()}
    for name, value in arrays.items():
        if np.any((value < 0) | (value > 1)) or not np.all(np.isfinite(value)):
            raise ValueError(f"score '{name}' must lie in [0, 1], got {value}")
    multiplier = np.prod(np.broadcast_arrays(*[arrays[k] for k in MULTIPLIERS]), axis=0)
    weighted = sum(WEIGHTS[k] * arrays[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    return multiplier * weighted


def mean_score(scores: np.ndarray | list[float]) -> float:
    """The aggregate over scenarios: the plain mean of per-scenario scores [S]."""
    s = np.asarray(scores, dtype=np.float64)
    if s.size == 0:
        raise ValueError("mean_score needs at least one scenario score")
    return float(s.mean())
