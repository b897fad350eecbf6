"""time_to_collision_within_bound: constant-velocity projection of the ego and the tracks, as nuPlan.

At every step the ego box moves along its heading at its signed speed (nuPlan takes the speed's
magnitude, so it projects a reversing ego forwards), and each track along its heading at its speed
(the norm of its velocity; static objects do not move), in `step` = 0.1 s increments
k = 1, 2, ... while k * step < horizon (nuPlan's `np.arange(0.1, 3.0, 0.1)`: 29 projections, the last
at 2.9 s). TTC is k * step for the first k at which the boxes overlap; inf when none does, when
the ego is stopped (|speed| <= 5e-3 m/s) or when no track is considered; 0 at a step where an
at-fault collision starts.

Tracks considered at a step: valid ones that have not collided with the ego at or before it, and
that are ahead (bearing from the rear axle within 30 deg of the heading), or, when the ego is not
within one lane (or its connected lanes) or is in an intersection, not behind (bearing over 150 deg).

The projection is solved in closed form (`geometry.first_overlap_step`), not step by step: each
(trajectory, step, track) triple that could meet within the horizon costs one separating-axis test;
it equals nuPlan's loop (and its elongated-box pre-filter, a superset of the projected boxes) up to
float rounding at exact contact.

Score: 1 if TTC > 0.95 s at every step, else 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import agents_batch, check_dt, chunks, poses_batch, series_batch
from boxplan.eval.metrics.collisions import (
    CollisionResult,
    ego_speed_of,
    is_static,
    no_ego_at_fault_collisions,
)
from boxplan.eval.metrics.geometry import bearing_cos, first_overlap_step
from boxplan.kinematics import VehicleParams, rear_axle_from_center

TTC_STEP = 0.1
TTC_HORIZON = 3.0
LEAST_MIN_TTC = 0.95
STOPPED_SPEED = 5e-3
AHEAD_COS = np.cos(np.deg2rad(30.0))
"""Ahead: bearing within 30 deg of the heading (cosine above this)."""
BEHIND_COS = np.cos(np.deg2rad(150.0))
"""Behind: bearing more than 150 deg off the heading (cosine below this)."""


@dataclass
class TTCResult:
    """ttc: [B, T] seconds (inf: no projected collision); min_ttc: [B]; within: [B, T] ttc > bound;
    passed: [B] within at every step; score: [B] 1.0 / 0.0."""

    ttc: np.ndarray
    min_ttc: np.ndarray
    within: np.ndarray
    passed: np.ndarray
    score: np.ndarray


def projection_steps(step: float = TTC_STEP, horizon: float = TTC_HORIZON) -> int:
    """How many projections nuPlan makes: len(np.arange(step, horizon, step))."""
    return len(np.arange(step, horizon, step))


def time_to_collision_within_bound(
    ego_poses: np.ndarray,
    dt: float,
    agents: np.ndarray,
    agents_valid: np.ndarray,
    agents_size: np.ndarray,
    agents_type: np.ndarray,
    *,
    collisions: CollisionResult | None = None,
    ego_speed: np.ndarray | None = None,
    start: np.ndarray | None = None,
    ego_in_lane: np.ndarray | None = None,
    ego_in_intersection: np.ndarray | None = None,
    params: VehicleParams | None = None,
    step: float = TTC_STEP,
    horizon: float = TTC_HORIZON,
    least_min_ttc: float = LEAST_MIN_TTC,
    stopped_speed: float = STOPPED_SPEED,
) -> TTCResult:
    """TTC per step and the within-bound score.

    Inputs as `no_ego_at_fault_collisions` (whose result it reuses when given as `collisions`);
    ego_in_intersection: [B, T] bool (default all False).
    """
    dt = check_dt(dt)
    if not 0 < step < horizon:
        raise ValueError(f"need 0 < step < horizon, got step={step}, horizon={horizon}")
    poses = poses_batch(ego_poses, "ego_poses")
    b, t = poses.shape[:2]
    states, valid, size, kinds = agents_batch(b, t, agents, agents_valid, agents_size, agents_type)
    params = params or VehicleParams()
    speed = ego_speed_of(poses, dt, params, start) if ego_speed is None else series_batch(ego_speed, (b, t), "ego_speed")
    in_lane = np.ones((b, t), bool) if ego_in_lane is None else series_batch(ego_in_lane, (b, t), "ego_in_lane", bool)
    crossing = (
        np.zeros((b, t), bool) if ego_in_intersection is None else series_batch(ego_in_intersection, (b, t), "ego_in_intersection", bool)
    )
    if collisions is None:
        collisions = no_ego_at_fault_collisions(
            poses, dt, agents, agents_valid, agents_size, agents_type, ego_speed=speed, ego_in_lane=in_lane, params=params
        )
    n = states.shape[1]
    times = np.arange(step, horizon, step)  # nuPlan's projection times
    k_max = len(times)
    rear = rear_axle_from_center(poses, params)[..., :2]  # [B, T, 2]
    ego_size = np.array([params.length, params.width])
    ego_step = (speed * step)[..., None] * np.stack((np.cos(poses[..., 2]), np.sin(poses[..., 2])), axis=-1)
    track_speed = np.where(is_static(kinds)[None, :, None], 0.0, np.hypot(states[..., 3], states[..., 4]))  # [B, N, T]
    steps_index = np.arange(t)
    # tracks that collided at or before a step leave the analysis (nuPlan removes them once collided)
    gone = collisions.collided[..., None] & (steps_index[None, None] >= collisions.step[..., None])  # [B, N, T]
    wide = ~in_lane | crossing  # [B, T]

    # pairs farther apart than their half diagonals plus both travels over the horizon cannot meet
    radius = 0.5 * np.hypot(*ego_size) + 0.5 * np.hypot(size[:, 0], size[:, 1])  # [N]
    ttc = np.full((b, t), np.inf)
    for part in chunks(b, n * t):
        st, ego = states[part], poses[part]  # [b, N, T, 5], [b, T, 3]
        cos = bearing_cos(rear[part, None], ego[:, None, :, 2], st[..., :2])
        considered = valid[part] & ~gone[part] & ((cos > AHEAD_COS) | (wide[part, None] & ~(cos < BEHIND_COS)))
        reach = radius[None, :, None] + k_max * step * (np.abs(speed[part])[:, None] + track_speed[part])
        dx, dy = st[..., 0] - ego[:, None, :, 0], st[..., 1] - ego[:, None, :, 1]
        bi, ni, ti = np.nonzero(considered & (dx * dx + dy * dy <= reach * reach))
        track = st[bi, ni, ti]
        track_step = (track_speed[part][bi, ni, ti] * step)[:, None] * np.stack(
            (np.cos(track[:, 2]), np.sin(track[:, 2])), axis=-1
        )
        k = first_overlap_step(ego[bi, ti], ego_size, ego_step[part][bi, ti], track[:, :3], size[ni], track_step, k_max)
        pair = np.full(dx.shape, np.inf)
        pair[bi, ni, ti] = np.where(k > 0, times[np.maximum(k - 1, 0)], np.inf)
        ttc[part] = pair.min(axis=1, initial=np.inf)  # no tracks: no collision to come
    ttc[np.abs(speed) <= stopped_speed] = np.inf
    ttc[collisions.new_at_fault > 0] = 0.0
    within = ttc > least_min_ttc
    passed = within.all(axis=-1)
    return TTCResult(ttc=ttc, min_ttc=ttc.min(axis=-1), within=within, passed=passed, score=passed.astype(np.float64))
