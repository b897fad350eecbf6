"""no_ego_at_fault_collisions: oriented-box collisions of the ego with tracks, classified as nuPlan does.

A track collides at the first step its box overlaps the ego's (touching counts); each track counts
once. The collision is classified at that step, in this order:

1. stopped ego: ego speed <= 0.05 m/s;
2. stopped track: track speed <= 0.05 m/s, or a static object (cone, barrier, static object);
3. active rear: the track centre lies more than 150 deg off the ego heading, seen from the rear axle;
4. active front: the ego's front bumper edge (front-left to front-right corner) meets the track box;
5. active lateral: the rest.

At fault: stopped track and active front always; active lateral when the ego is not within one lane
or its connected lanes at that step (`ego_in_lane`; see `MetricMap.in_lane`, True everywhere when the
map has no lane polygons, and when `ego_in_lane` is not given).

Score: 1 without at-fault collisions; else the product over the classes (vulnerable road users,
vehicles, objects) of max(0, 1 - n / (threshold + 1)) with thresholds 0, 0 and 1: hitting one
static object gives 0.5, one vehicle 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from boxplan.eval.metrics._inputs import agents_batch, check_dt, chunks, poses_batch, series_batch
from boxplan.eval.metrics.geometry import bearing_angle, box_corners, boxes_overlap, segment_intersects_box
from boxplan.kinematics import VehicleParams, rear_axle_from_center, trajectory_derivatives
from boxplan.scene.scenario import STATIC_AGENT_TYPES, VULNERABLE_AGENT_TYPES

STOPPED_SPEED = 0.05
"""m/s: at or below this an ego or a track counts as stopped."""
BEHIND_ANGLE = np.deg2rad(150.0)


class CollisionType(IntEnum):
    """nuPlan's collision types (same numbering as the devkit)."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


class CollisionClass(IntEnum):
    """The track classes the score counts separately."""

    VRU = 0
    VEHICLE = 1
    OBJECT = 2


COLLISION_THRESHOLDS = (0, 0, 1)
"""Allowed at-fault collisions per CollisionClass before that factor reaches 0 (VRU, vehicle, object)."""


@dataclass
class CollisionResult:
    """Collisions of B ego trajectories with N tracks.

    collided: [B, N] the track ever overlaps the ego; step: [B, N] first overlap step (-1 none);
    kind: [B, N] CollisionType at that step (-1 none); at_fault: [B, N]; track_class: [N] CollisionClass;
    counts: [B, 3] at-fault collisions per CollisionClass; in_collision: [B, T] some track overlaps
    the ego at that step; new_at_fault: [B, T] number of at-fault collisions starting at that step;
    score: [B] the multiplier; passed: [B] no at-fault collision.
    """

    collided: np.ndarray
    step: np.ndarray
    kind: np.ndarray
    at_fault: np.ndarray
    track_class: np.ndarray
    counts: np.ndarray
    in_collision: np.ndarray
    new_at_fault: np.ndarray
    score: np.ndarray
    passed: np.ndarray


def track_classes(agents_type: np.ndarray) -> np.ndarray:
    """AgentType [N] -> CollisionClass [N] (unknown types count as vehicles)."""
    kinds = np.asarray(agents_type)
    out = np.full(kinds.shape, int(CollisionClass.VEHICLE), dtype=np.int64)
    out[np.isin(kinds, [int(t) for t in VULNERABLE_AGENT_TYPES])] = int(CollisionClass.VRU)
    out[np.isin(kinds, [int(t) for t in STATIC_AGENT_TYPES])] = int(CollisionClass.OBJECT)
    return out


def is_static(agents_type: np.ndarray) -> np.ndarray:
    """[N] bool: the track is a static object (never moving, always 'stopped')."""
    return np.isin(np.asarray(agents_type), [int(t) for t in STATIC_AGENT_TYPES])


def collision_score(counts: np.ndarray, thresholds: tuple[int, int, int] = COLLISION_THRESHOLDS) -> np.ndarray:
    """[..., 3] at-fault counts per class -> [...] prod max(0, 1 - n / (thr + 1)) (1 with no collision)."""
    thr = np.asarray(thresholds, dtype=np.float64)
    return np.prod(np.maximum(0.0, 1.0 - counts / (thr + 1.0)), axis=-1)


def ego_speed_of(poses: np.ndarray, dt: float, params: VehicleParams, start: np.ndarray | None) -> np.ndarray:
    """Signed speed [B, T] of centre poses [B, T, 3], from the kinematics module."""
    s = None if start is None else np.asarray(start, dtype=np.float64)
    return trajectory_derivatives(poses, dt, params.wheelbase, start=s).speed


def no_ego_at_fault_collisions(
    ego_poses: np.ndarray,
    dt: float,
    agents: np.ndarray,
    agents_valid: np.ndarray,
    agents_size: np.ndarray,
    agents_type: np.ndarray,
    *,
    ego_speed: np.ndarray | None = None,
    start: np.ndarray | None = None,
    ego_in_lane: np.ndarray | None = None,
    params: VehicleParams | None = None,
    stopped_speed: float = STOPPED_SPEED,
) -> CollisionResult:
    """Collisions and the at-fault multiplier.

    ego_poses: [B, T, 3] ego centre poses (or [T, 3]); dt: s; agents: [N, T, 5] or [B, N, T, 5]
    (x, y, yaw, vx, vy) track centres with agents_valid [N, T] or [B, N, T]; agents_size [N, 2];
    agents_type [N] AgentType. ego_speed: [B, T] m/s (default: from the poses, with `start`).
    ego_in_lane: [B, T] bool (default all True).
    """
    dt = check_dt(dt)
    poses = poses_batch(ego_poses, "ego_poses")
    b, t = poses.shape[:2]
    states, valid, size, kinds = agents_batch(b, t, agents, agents_valid, agents_size, agents_type)
    params = params or VehicleParams()
    speed = ego_speed_of(poses, dt, params, start) if ego_speed is None else series_batch(ego_speed, (b, t), "ego_speed")
    in_lane = np.ones((b, t), bool) if ego_in_lane is None else series_batch(ego_in_lane, (b, t), "ego_in_lane", bool)
    n = states.shape[1]
    ego_size = np.array([params.length, params.width])

    overlap = np.zeros((b, t), dtype=bool)
    first = np.full((b, n), -1, dtype=np.int64)
    # boxes whose centres are farther apart than their half diagonals cannot overlap: test the rest only
    reach2 = (0.5 * np.hypot(*ego_size) + 0.5 * np.hypot(size[:, 0], size[:, 1])) ** 2  # [N]
    for part in chunks(b, n * t):
        st, ego = states[part], poses[part]
        dx, dy = st[..., 0] - ego[:, None, :, 0], st[..., 1] - ego[:, None, :, 1]
        bi, ni, ti = np.nonzero(valid[part] & (dx * dx + dy * dy <= reach2[None, :, None]))
        hit = np.zeros(dx.shape, dtype=bool)
        hit[bi, ni, ti] = boxes_overlap(ego[bi, ti], ego_size, st[bi, ni, ti, :3], size[ni])
        overlap[part] = hit.any(axis=1)
        first[part] = np.where(hit.any(axis=-1), hit.argmax(axis=-1), -1)

    collided = first >= 0
    kind = np.full((b, n), -1, dtype=np.int64)
    bi, ni = np.nonzero(collided)
    ti = first[bi, ni]
    kind[bi, ni] = _classify(
        poses[bi, ti], speed[bi, ti], states[bi, ni, ti], size[ni], is_static(kinds)[ni], params, stopped_speed
    )
    at_fault = (kind == CollisionType.STOPPED_TRACK) | (kind == CollisionType.ACTIVE_FRONT)
    lateral = kind == CollisionType.ACTIVE_LATERAL
    at_fault[bi, ni] |= lateral[bi, ni] & ~in_lane[bi, ti]

    classes = track_classes(kinds)
    counts = np.stack([(at_fault & (classes == c)[None]).sum(axis=1) for c in CollisionClass], axis=-1)
    new_at_fault = np.zeros((b, t), dtype=np.int64)
    fb, fn = np.nonzero(at_fault)
    np.add.at(new_at_fault, (fb, first[fb, fn]), 1)
    score = collision_score(counts)
    return CollisionResult(
        collided=collided,
        step=first,
        kind=kind,
        at_fault=at_fault,
        track_class=classes,
        counts=counts,
        in_collision=overlap,
        new_at_fault=new_at_fault,
        score=score,
        passed=counts.sum(axis=-1) == 0,
    )


def _classify(
    ego_pose: np.ndarray,
    ego_speed: np.ndarray,
    track: np.ndarray,
    track_size: np.ndarray,
    static: np.ndarray,
    params: VehicleParams,
    stopped_speed: float,
) -> np.ndarray:
    """CollisionType per collision.  ego_pose [K, 3], ego_speed [K], track [K, 5], size [K, 2], static [K]."""
    ego_stopped = np.abs(ego_speed) <= stopped_speed
    track_stopped = static | (np.hypot(track[:, 3], track[:, 4]) <= stopped_speed)
    rear_axle = rear_axle_from_center(ego_pose, params)
    behind = bearing_angle(rear_axle[:, :2], ego_pose[:, 2], track[:, :2]) > BEHIND_ANGLE
    corners = box_corners(ego_pose, params.length, params.width)
    front = segment_intersects_box(corners[:, 0], corners[:, 3], track[:, :3], track_size)
    return np.select(
        [ego_stopped, track_stopped, behind, front],
        [CollisionType.STOPPED_EGO, CollisionType.STOPPED_TRACK, CollisionType.ACTIVE_REAR, CollisionType.ACTIVE_FRONT],
        default=CollisionType.ACTIVE_LATERAL,
    ).astype(np.int64)
