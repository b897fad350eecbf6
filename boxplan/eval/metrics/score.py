"""nuPlan's closed-loop score (CLS) arithmetic, per scenario and over scenarios.

CLS = prod(multipliers: no at-fault collisions, drivable area, making progress, driving direction)
      * (5 progress + 5 TTC + 4 speed limit + 2 comfortable) / 16.
The aggregate over scenarios is the plain mean. `highway_score` is the same arithmetic over what a
highway-env episode shows.
"""

from __future__ import annotations

import numpy as np

from boxplan.eval.metrics.progress import ego_is_making_progress, progress_ratio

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


def highway_score(
    crashed: np.ndarray | float, off_road: np.ndarray | float, progress_m: np.ndarray | float,
    expert_progress_m: np.ndarray | float, comfortable: np.ndarray | float,
) -> np.ndarray:
    """CLS of highway-env episodes ([B] each, or floats) -> [B]: a crash is an at-fault collision
    (highway-env attributes no fault), leaving the road breaks drivable area, progress is the distance
    driven against the expert's on the same seed (nuPlan's ratio, its making-progress multiplier too);
    time to collision, speed limit and driving direction are not measured there and count as met."""
    ratio = progress_ratio(np.asarray(progress_m, dtype=np.float64), np.asarray(expert_progress_m, dtype=np.float64))
    return closed_loop_score(
        no_at_fault_collisions=1.0 - np.asarray(crashed, dtype=np.float64),
        drivable_area=1.0 - np.asarray(off_road, dtype=np.float64),
        making_progress=ego_is_making_progress(ratio).astype(np.float64),
        driving_direction=1.0,
        progress=ratio,
        ttc=1.0,
        speed_limit=1.0,
        comfort=comfortable,
    )
