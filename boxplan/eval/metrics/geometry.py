"""Oriented-box geometry, vectorised with numpy broadcasting (no shapely in the hot path).

A box is a centre pose (x, y, yaw) and a size (length, width). Corners come in nuPlan's order
front-left, rear-left, rear-right, front-right, so corners 0 and 3 span the front bumper.

Overlap is the separating-axis test on the four box axes; touching boxes overlap (as shapely's
`intersects`, which nuPlan's `in_collision` uses). `first_overlap_step` solves the same test in closed
form for two boxes moving at constant velocity: along every axis the projected centre distance is
linear in the step k, so each axis allows an interval of k and the boxes overlap on the intersection
of the four intervals.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-9


def box_corners(poses: np.ndarray, length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """Corners of oriented boxes.  poses [..., 3], length/width broadcastable to [...] -> [..., 4, 2]."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    hl, hw = 0.5 * np.asarray(length)[..., None], 0.5 * np.asarray(width)[..., None]
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # FL, RL, RR, FR
    lon, lat = signs[:, 0] * hl, signs[:, 1] * hw
    x = poses[..., 0, None] + lon * c[..., None] - lat * s[..., None]
    y = poses[..., 1, None] + lon * s[..., None] + lat * c[..., None]
    return np.stack((x, y), axis=-1)


def _axis_radii(dyaw: np.ndarray, la: np.ndarray, wa: np.ndarray, lb: np.ndarray, wb: np.ndarray):
    """Half extents of both boxes on the four axes (a's x, a's y, b's x, b's y): 4 pairs of [...]."""
    ac, as_ = np.abs(np.cos(dyaw)), np.abs(np.sin(dyaw))
    return (
        (la, lb * ac + wb * as_),
        (wa, lb * as_ + wb * ac),
        (la * ac + wa * as_, lb),
        (la * as_ + wa * ac, wb),
    )


def _axes(yaw_a: np.ndarray, yaw_b: np.ndarray):
    ca, sa, cb, sb = np.cos(yaw_a), np.sin(yaw_a), np.cos(yaw_b), np.sin(yaw_b)
    return ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb))


def boxes_overlap(
    pose_a: np.ndarray, size_a: np.ndarray, pose_b: np.ndarray, size_b: np.ndarray
) -> np.ndarray:
    """Whether oriented boxes overlap (touching counts).  poses [..., 3], sizes [..., 2] -> bool [...]."""
    dx, dy = pose_b[..., 0] - pose_a[..., 0], pose_b[..., 1] - pose_a[..., 1]
    half_a, half_b = 0.5 * np.asarray(size_a), 0.5 * np.asarray(size_b)
    radii = _axis_radii(pose_b[..., 2] - pose_a[..., 2], half_a[..., 0], half_a[..., 1], half_b[..., 0], half_b[..., 1])
    out = None
    for (ux, uy), (ra, rb) in zip(_axes(pose_a[..., 2], pose_b[..., 2]), radii):
        ok = np.abs(dx * ux + dy * uy) <= ra + rb + EPS
        out = ok if out is None else out & ok
    return out


def first_overlap_step(
    pose_a: np.ndarray,
    size_a: np.ndarray,
    step_a: np.ndarray,
    pose_b: np.ndarray,
    size_b: np.ndarray,
    step_b: np.ndarray,
    max_steps: int,
) -> np.ndarray:
    """First k in 1..max_steps at which box a moved by k * step_a overlaps box b moved by k * step_b.

    poses [..., 3], sizes [..., 2], steps [..., 2] (displacement per step, world frame), all broadcast
    together; yaws stay fixed. Returns int [...], 0 where they do not overlap for any such k.
    """
    px, py = pose_b[..., 0] - pose_a[..., 0], pose_b[..., 1] - pose_a[..., 1]
    qx, qy = step_b[..., 0] - step_a[..., 0], step_b[..., 1] - step_a[..., 1]
    half_a, half_b = 0.5 * np.asarray(size_a), 0.5 * np.asarray(size_b)
    radii = _axis_radii(pose_b[..., 2] - pose_a[..., 2], half_a[..., 0], half_a[..., 1], half_b[..., 0], half_b[..., 1])
    lo = np.full(np.broadcast(px, qx, radii[0][0], radii[0][1]).shape, 1.0)
    hi = np.full_like(lo, float(max_steps))
    for (ux, uy), (ra, rb) in zip(_axes(pose_a[..., 2], pose_b[..., 2]), radii):
        p = px * ux + py * uy  # projected offset at k = 0
        q = qx * ux + qy * uy  # its change per step
        r = ra + rb + EPS
        moving = np.abs(q) > 1e-12
        safe_q = np.where(moving, q, 1.0)
        k1, k2 = (-r - p) / safe_q, (r - p) / safe_q
        axis_lo = np.where(moving, np.minimum(k1, k2), np.where(np.abs(p) <= r, -np.inf, np.inf))
        axis_hi = np.where(moving, np.maximum(k1, k2), np.where(np.abs(p) <= r, np.inf, -np.inf))
        lo, hi = np.maximum(lo, axis_lo), np.minimum(hi, axis_hi)
    k = np.ceil(lo - 1e-9)
    return np.where(k <= hi + 1e-9, k, 0).astype(np.int64)


def segment_intersects_box(
    p0: np.ndarray, p1: np.ndarray, pose: np.ndarray, size: np.ndarray
) -> np.ndarray:
    """Whether the segment p0-p1 meets the oriented box (touching counts).

    p0, p1 [..., 2]; pose [..., 3]; size [..., 2] -> bool [...]. Liang-Barsky clipping in the box frame.
    """
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    ax, ay = p0[..., 0] - pose[..., 0], p0[..., 1] - pose[..., 1]
    bx, by = p1[..., 0] - pose[..., 0], p1[..., 1] - pose[..., 1]
    start = (ax * c + ay * s, -ax * s + ay * c)
    end = (bx * c + by * s, -bx * s + by * c)
    half = 0.5 * np.asarray(size)
    t_lo = np.zeros(np.broadcast(start[0], half[..., 0]).shape)
    t_hi = np.ones_like(t_lo)
    for axis in range(2):
        h = half[..., axis] + EPS
        u, d = start[axis], end[axis] - start[axis]
        moving = np.abs(d) > 1e-12
        safe_d = np.where(moving, d, 1.0)
        t1, t2 = (-h - u) / safe_d, (h - u) / safe_d
        inside = np.abs(u) <= h
        t_lo = np.maximum(t_lo, np.where(moving, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf)))
        t_hi = np.minimum(t_hi, np.where(moving, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf)))
    return t_lo <= t_hi


def bearing_cos(origin: np.ndarray, heading: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Cosine of the angle between a heading and the direction from `origin` to `target`.

    origin, target [..., 2]; heading [...]. Coincident points give 1 (straight ahead). Comparing
    cosines avoids an arccos per pair in the hot loops (the angle is monotone in it).
    """
    vx, vy = target[..., 0] - origin[..., 0], target[..., 1] - origin[..., 1]
    norm = np.hypot(vx, vy)
    cos = (vx * np.cos(heading) + vy * np.sin(heading)) / np.where(norm > 0, norm, 1.0)
    return np.where(norm > 0, np.clip(cos, -1.0, 1.0), 1.0)


def bearing_angle(origin: np.ndarray, heading: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, pi]) between a heading and the direction from `origin` to `target`.

    origin, target [..., 2]; heading [...]. nuPlan's `get_agent_relative_angle`; coincident points
    give 0 (ahead) instead of its division by zero.
    """
    return np.arccos(bearing_cos(origin, heading, target))
