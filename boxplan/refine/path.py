"""The raw plan's own path: progress along it, its tangents, and where an iterate meets it (Frenet frame).

The refiner tracks a raw plan along and across this path separately (problem.py's cost): the error of a
refined position p_k is split at its matched point m_k (the path point nearest p_k) into
    across = n(m_k) . (p_k - m_k)                      (distance from the path, to first order)
    along  = s(m_k) + t(m_k) . (p_k - m_k) - s_raw_k   (progress behind or ahead of the raw plan's)
with t, n the path's unit tangent and normal there and s the progress (arc length) along it. Both are
linear in p_k once m_k is fixed, and the pair is |p_k - g_k| measured in the frame (t, n), with the
target g_k = m_k + (s_raw_k - s(m_k)) t(m_k): on the path's tangent line, as far ahead as the raw plan
is. The first SQP pass takes m_k from a predicted progress (`predict_progress`: the raw progress chased
under the longitudinal limits), later passes from the previous solution (`RawPath.match`).

The path is the polyline from the ego's position through the raw positions, forward only: a raw knot
is the next vertex when it is at least SPACING ahead of the last one; one that is not (a stop's
jitter, a plan that backs up) adds no vertex and has the signed progress of its projection onto the
direction the path arrived with, so the geometry never folds back on itself, jitter at a stop adds
no path, and progress along it is monotone. Tangents are least-squares
directions of the vertices within WINDOW metres of path on either side, weighted by a triangle that
falls to zero at the window's edge: they turn smoothly as the window slides, so the centimetre
jitter of a slow raw plan does not become curvature (at walking pace a tangent that jumps by
jitter / WINDOW at every vertex is a curvature of tenths of 1/m, and the stiff cross-track cost
follows it). Where the path has not moved WINDOW_MIN from the ego they are the ego's yaw. Within WINDOW of either end the window is one-sided, and biased on a curve: there the headings
are the least-squares line in arc length through the full-window headings of the END_WINDOW metres
next to it (exact on a circle; on a straight path it averages the jitter, which matters because a car
faster than its raw plan drives past the plan's end along its last tangent). A plan that stops ends
in its own yaw at the stop (where positions give no direction, `STOP_KNOTS`), unless that yaw is far
from where its positions arrive. Before the ego and past the last vertex the path goes on straight
along its end tangents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from boxplan.kinematics.compiled import wrap

WINDOW = 1.0
"""m of path on either side of a vertex whose weighted least-squares direction is its tangent."""
WINDOW_MIN = 0.1
"""m. A chord shorter than this does not define a direction: the tangent before it is held."""
END_WINDOW = 5.0
"""m of path near either end over which the heading is fitted as a line in arc length (`_fit_ends`)."""
SPACING = 0.05
"""m a raw knot must be ahead of the last vertex to be the next one (more than a stop's jitter)."""
LOOKAHEAD = 16
"""Segments searched past the previous knot's match before the search is extended."""
STOP_KNOTS = 5
"""Raw knots within STOP_RADIUS of the path's end (at its stop) from which on the path ends in the raw
plan's own yaw there: their mean, unless they spread by more than STOP_YAW_SPREAD or it is more than
STOP_YAW_TOLERANCE from the fitted end tangent."""
STOP_RADIUS = 0.1
"""m of progress before the path's end within which a raw knot is at the stop (its jitter can add a last
vertex a few centimetres on)."""
STOP_YAW_TOLERANCE = 0.15
"""rad. A raw heading at the stop further than this from the direction its positions arrive in is not
trusted (a network's raw heading can be far from where its positions go)."""
STOP_YAW_SPREAD = 0.05
"""rad. Raw headings at the stop that spread more than this (circular standard deviation) are noise,
not a direction: the path's end keeps its fitted tangent."""


@dataclass
class Tracking:
    """What the cost tracks at knots 1..T: each raw knot's target in the path frame at its matched point."""

    target: np.ndarray
    """[B, T, 2] g_k: the matched point moved along the tangent by the raw plan's lead (module docstring)"""
    heading: np.ndarray
    """[B, T] rad, the path's tangent at the matched point (the frame of the along / across split)"""
    speed: np.ndarray
    """[B, T] m/s, the raw plan's speed along its path (>= 0): the target of the velocity's along part"""
    lead: np.ndarray
    """[B, T] m, how far the raw knot is ahead of the matched point along the path (negative: behind)"""


@dataclass
class RawPath:
    """Raw plans' paths, padded: vertices [B, T+1, 2], their progress [B, T+1] and tangent headings
    [B, T+2] (the first `count` [B] are the path; vertex 0 is the ego's position; heading `count` is
    the direction the path goes on in past its last vertex); each raw knot's signed progress
    `progress` [B, T] and speed along the path `speed` [B, T] (>= 0)."""

    vertices: np.ndarray
    vertex_progress: np.ndarray
    vertex_heading: np.ndarray
    count: np.ndarray
    progress: np.ndarray
    speed: np.ndarray
    dt: float

    @staticmethod
    def of(raw: np.ndarray, ego: np.ndarray, dt: float) -> RawPath:
        """raw [B, T, 3] (x, y, yaw) at dt..T dt; ego [B, 5] (x, y, yaw, speed, lon_accel) at t0. The
        raw yaw is read only at a stop (`STOP_KNOTS`)."""
        B, T, _ = raw.shape
        vertices, vs, vh = np.empty((B, T + 1, 2)), np.empty((B, T + 1)), np.empty((B, T + 2))
        count, progress, speed = np.empty(B, dtype=np.int64), np.empty((B, T)), np.empty((B, T))
        _paths(
            np.ascontiguousarray(raw, dtype=np.float64), np.ascontiguousarray(ego, dtype=np.float64), dt,
            WINDOW, WINDOW_MIN, END_WINDOW, SPACING, vertices, vs, vh, count, progress, speed,
        )
        return RawPath(vertices, vs, vh, count, progress, speed, float(dt))

    def at(self, matched: np.ndarray) -> Tracking:
        """The tracking targets with every knot matched at path progress `matched` [B, T] (m)."""
        B, T = matched.shape
        target, heading = np.empty((B, T, 2)), np.empty((B, T))
        _targets(
            self.vertices, self.vertex_progress, self.vertex_heading, self.count, self.progress,
            np.ascontiguousarray(matched, dtype=np.float64), target, heading,
        )
        return Tracking(target, heading, self.speed, self.progress - matched)

    def match(self, positions: np.ndarray) -> np.ndarray:
        """Path progress [B, T] of the points nearest to positions [B, T, 2] (knots 1..T), searched
        forward from the previous knot's (an iterate drives forward)."""
        out = np.empty(positions.shape[:2])
        _match(
            self.vertices, self.vertex_progress, self.vertex_heading, self.count,
            np.ascontiguousarray(positions, dtype=np.float64), out,
        )
        return out




@njit(cache=True)
def _path(raw, ego, dt, window, window_min, end_window, spacing, vertices, vs, vh, progress, speed) -> int:  # noqa: ANN001
    """One plan's path (`RawPath.of`): raw [T, 3], ego [5] -> the number of vertices."""
    T = raw.shape[0]
    vertices[0, 0], vertices[0, 1], vs[0] = ego[0], ego[1], 0.0
    # Progress is measured from the last vertex along the direction the path arrived at it (the ego's
    # yaw at first): a knot at least `spacing` ahead of it is the next vertex, one that is not (a stop's
    # jitter, a plan that backs up) only projects onto that direction, so jitter adds no path.
    dx, dy = np.cos(ego[2]), np.sin(ego[2])
    n = 1
    for k in range(T):
        ex, ey = raw[k, 0] - vertices[n - 1, 0], raw[k, 1] - vertices[n - 1, 1]
        ahead = ex * dx + ey * dy
        length = np.sqrt(ex * ex + ey * ey)
        if length >= spacing and ahead > 0.0:
            dx, dy = ex / length, ey / length
            vertices[n, 0], vertices[n, 1], vs[n] = raw[k, 0], raw[k, 1], vs[n - 1] + length
            progress[k] = vs[n]
            n += 1
        else:
            progress[k] = vs[n - 1] + ahead
    for k in range(T):  # speed along the path: central differences of progress (s = 0 at t0)
        before = progress[k - 1] if k > 0 else 0.0
        after = progress[k + 1] if k + 1 < T else 2.0 * progress[k] - before
        speed[k] = max((after - before) / (2.0 * dt), 0.0)
    # Tangents: the principal direction of the vertices within `window` of path (further where the
    # neighbours are), weighted by a triangle that falls to 0 at the window's edge, so that the tangent
    # turns smoothly as the window slides over jittered points (two pointers over the monotone progress).
    lo, hi = 0, 0
    held = ego[2]
    for i in range(n):
        reach = window
        if i > 0:
            reach = max(reach, 1.5 * (vs[i] - vs[i - 1]))
        if i + 1 < n:
            reach = max(reach, 1.5 * (vs[i + 1] - vs[i]))
        while vs[i] - vs[lo] > reach:
            lo += 1
        while hi + 1 < n and vs[hi + 1] - vs[i] <= reach:
            hi += 1
        hi = max(hi, i)
        if vs[hi] - vs[lo] >= window_min:
            held = _principal(vertices, vs, lo, hi + 1, vs[i], reach, held)
        vh[i] = held
    _fit_ends(vertices, vs, vh, n, window, window_min, end_window, _stop_heading(raw, progress, vs[n - 1]))
    return n


@njit(cache=True)
def _stop_heading(raw, progress, end) -> float:  # noqa: ANN001
    """The mean raw yaw [T, 3] of the knots whose progress [T] is within STOP_RADIUS of the path's end
    `end`, where at least STOP_KNOTS are (the plan stops there: its positions give no direction, its
    yaw does) and they agree within STOP_YAW_SPREAD; NaN otherwise."""
    c, d, count = 0.0, 0.0, 0
    for k in range(raw.shape[0]):
        if progress[k] >= end - STOP_RADIUS:
            c, d, count = c + np.cos(raw[k, 2]), d + np.sin(raw[k, 2]), count + 1
    if count < STOP_KNOTS:
        return np.nan
    resultant = np.sqrt(c * c + d * d) / count  # 1 when they all agree
    if not resultant >= np.exp(-0.5 * STOP_YAW_SPREAD * STOP_YAW_SPREAD):
        return np.nan
    return np.arctan2(d, c)


@njit(cache=True)
def _principal(vertices, vs, first, stop, centre, reach, fallback) -> float:  # noqa: ANN001
    """The major axis of vertices first..stop-1 weighted by max(0, 1 - |s - centre| / reach) (uniform
    where reach is inf), pointing from the first toward the last; `fallback` if they do not define one."""
    total, mx, my = 0.0, 0.0, 0.0
    for j in range(first, stop):
        w = max(0.0, 1.0 - abs(vs[j] - centre) / reach)
        total, mx, my = total + w, mx + w * vertices[j, 0], my + w * vertices[j, 1]
    if not total > 0.0:
        return fallback
    mx, my = mx / total, my / total
    sxx, sxy, syy = 0.0, 0.0, 0.0
    for j in range(first, stop):
        w = max(0.0, 1.0 - abs(vs[j] - centre) / reach)
        dx, dy = vertices[j, 0] - mx, vertices[j, 1] - my
        sxx, sxy, syy = sxx + w * dx * dx, sxy + w * dx * dy, syy + w * dy * dy
    if not sxx + syy > 0.0:
        return fallback
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    ex, ey = vertices[stop - 1, 0] - vertices[first, 0], vertices[stop - 1, 1] - vertices[first, 1]
    if np.cos(angle) * ex + np.sin(angle) * ey < 0.0:
        angle += np.pi
    return wrap(angle)


@njit(cache=True)
def _heading_line(vs, vh, first, last, anchor, fit) -> tuple[float, float]:  # noqa: ANN001
    """(offset, slope) of the least-squares line h(s) - vh[anchor] ~ offset + slope (s - vs[anchor])
    through the headings of vertices first..last within `fit` metres of the anchor."""
    total = sx = sy = sxx = sxy = 0.0
    for j in range(first, last + 1):
        if abs(vs[j] - vs[anchor]) > fit:
            continue
        x, y = vs[j] - vs[anchor], wrap(vh[j] - vh[anchor])
        total, sx, sy, sxx, sxy = total + 1.0, sx + x, sy + y, sxx + x * x, sxy + x * y
    var = sxx - sx * sx / total
    slope = (sxy - sx * sy / total) / var if var > 1e-9 else 0.0
    return sy / total - slope * sx / total, slope


@njit(cache=True)
def _fit_ends(vertices, vs, vh, n, window, window_min, fit, stop) -> None:  # noqa: ANN001
    """In place: the headings of the vertices within `window` of either end of the path (their windows are
    one-sided, so a curve biases them) <- the least-squares line h(s) through the symmetric-window
    headings within `fit` metres of the end, evaluated there: exact on a circle, and it averages the
    jitter of a straight path over `fit` metres (past the last vertex the path goes on along it). A path
    too short for any symmetric window is one direction: the principal one of all its vertices (a
    curvature fitted to a metre or two of jittered points is noise, and a car that overshoots the
    plan's end drives on along it). Where fewer than `fit` metres of symmetric-window headings back the
    end's line, a path that stops (`stop`: the raw yaw there, NaN where it does not) ends in that yaw
    when it is within STOP_YAW_TOLERANCE of the fit (the last window's headings bent to it linearly in
    arc length, so the tangent turns smoothly), so that a car overshooting a short stop by metres
    drives on in the plan's own direction, not in one fitted to a metre or two of jittered points. A
    path too short for any symmetric window has the stop's yaw as its one direction where it agrees
    with it. vh[n] <- the direction past the last vertex, vh[n - 1]."""
    first, last = 0, n - 1
    while first < n and vs[first] - vs[0] < window:
        first += 1
    while last >= 0 and vs[n - 1] - vs[last] < window:
        last -= 1
    if first > last:
        if n >= 3 and vs[n - 1] - vs[0] >= window_min:
            h = _principal(vertices, vs, 0, n, 0.0, np.inf, vh[0])
            if abs(wrap(stop - h)) <= STOP_YAW_TOLERANCE:  # False for NaN
                h = stop
            for i in range(n):
                vh[i] = h
        vh[n] = vh[n - 1]
        return
    for end in range(2):
        anchor = last if end == 1 else first
        offset, slope = _heading_line(vs, vh, first, last, anchor, fit)
        ref = vh[anchor]
        for i in (range(last + 1, n) if end == 1 else range(0, first)):
            vh[i] = wrap(ref + offset + slope * (vs[i] - vs[anchor]))
    bend = wrap(stop - vh[n - 1])
    short = vs[last] - vs[first] < fit  # fewer than `fit` metres of symmetric-window headings behind the fit
    if short and abs(bend) <= STOP_YAW_TOLERANCE:  # False for NaN
        span = vs[n - 1] - vs[last]
        for i in range(last + 1, n):
            vh[i] = wrap(vh[i] + bend * (vs[i] - vs[last]) / span)
    vh[n] = vh[n - 1]


@njit(cache=True)
def _paths(raw, ego, dt, window, window_min, end_window, spacing, vertices, vs, vh, count, progress, speed) -> None:  # noqa: ANN001
    for p in range(raw.shape[0]):
        count[p] = _path(raw[p], ego[p], dt, window, window_min, end_window, spacing, vertices[p], vs[p], vh[p], progress[p], speed[p])


@njit(cache=True)
def _point_at(vertices, vs, vh, n, s, j) -> tuple[float, float, float, int]:  # noqa: ANN001
    """The path point at progress s: (x, y, tangent heading, segment index), searched from segment j."""
    if n == 1 or s <= 0.0:  # before the ego (or a path that never moves): straight along the first tangent
        c, d = np.cos(vh[0]), np.sin(vh[0])
        return vertices[0, 0] + s * c, vertices[0, 1] + s * d, vh[0], 0
    if s >= vs[n - 1]:  # past the last vertex: straight on, in the direction vh[n]
        e = s - vs[n - 1]
        return vertices[n - 1, 0] + e * np.cos(vh[n]), vertices[n - 1, 1] + e * np.sin(vh[n]), vh[n], n - 2
    j = min(max(j, 0), n - 2)
    while j > 0 and vs[j] > s:
        j -= 1
    while j < n - 2 and vs[j + 1] < s:
        j += 1
    frac = (s - vs[j]) / max(vs[j + 1] - vs[j], 1e-12)
    x = vertices[j, 0] + frac * (vertices[j + 1, 0] - vertices[j, 0])
    y = vertices[j, 1] + frac * (vertices[j + 1, 1] - vertices[j, 1])
    return x, y, vh[j] + frac * wrap(vh[j + 1] - vh[j]), j


@njit(cache=True)
def _targets(vertices, vs, vh, count, progress, matched, target, heading) -> None:  # noqa: ANN001
    """target [B, T, 2], heading [B, T] <- `RawPath.at`."""
    B, T = matched.shape
    for p in range(B):
        j = 0
        for k in range(T):
            x, y, h, j = _point_at(vertices[p], vs[p], vh[p], count[p], matched[p, k], j)
            lead = progress[p, k] - matched[p, k]
            target[p, k, 0], target[p, k, 1] = x + lead * np.cos(h), y + lead * np.sin(h)
            heading[p, k] = h


@njit(cache=True)
def _nearest_on_segment(vertices, vs, vh, n, j, x, y) -> tuple[float, float]:  # noqa: ANN001
    """(squared distance, progress) of the point of segment j nearest (x, y); j = -1 is the ray before
    the ego, j = n - 1 the ray past the last vertex."""
    if j < 0 or j >= n - 1:
        i = 0 if j < 0 else n - 1
        c, d = (np.cos(vh[0]), np.sin(vh[0])) if j < 0 else (np.cos(vh[n]), np.sin(vh[n]))
        t = (x - vertices[i, 0]) * c + (y - vertices[i, 1]) * d
        t = min(t, 0.0) if j < 0 else max(t, 0.0)
        ex, ey = x - vertices[i, 0] - t * c, y - vertices[i, 1] - t * d
        return ex * ex + ey * ey, vs[i] + t
    ax, ay = vertices[j, 0], vertices[j, 1]
    ux, uy = vertices[j + 1, 0] - ax, vertices[j + 1, 1] - ay
    uu = ux * ux + uy * uy
    frac = 0.0 if uu <= 0.0 else min(max(((x - ax) * ux + (y - ay) * uy) / uu, 0.0), 1.0)
    ex, ey = x - ax - frac * ux, y - ay - frac * uy
    return ex * ex + ey * ey, vs[j] + frac * (vs[j + 1] - vs[j])


@njit(cache=True)
def _match(vertices, vs, vh, count, positions, out) -> None:  # noqa: ANN001
    """out [B, T] <- `RawPath.match`: per knot the nearest of the segments from the previous knot's match
    on (LOOKAHEAD at a time, extended while the nearest is the last one looked at)."""
    B, T, _ = positions.shape
    for p in range(B):
        n = count[p]
        vp, sp, hp = vertices[p], vs[p], vh[p]  # once per plan: a slice per segment cost more than the segment
        j0 = -1
        for k in range(T):
            x, y = positions[p, k, 0], positions[p, k, 1]
            best, best_s, best_j = np.inf, 0.0, j0
            j, stop = j0, min(j0 + LOOKAHEAD, n - 1)
            while j <= stop:
                d2, s = _nearest_on_segment(vp, sp, hp, n, j, x, y)
                if d2 < best:
                    best, best_s, best_j = d2, s, j
                if j == stop and best_j == stop and stop < n - 1:
                    stop = min(stop + LOOKAHEAD, n - 1)
                j += 1
            out[p, k] = best_s
            j0 = best_j


def stopping_progress(path: RawPath, ego: np.ndarray, a_min: float, jerk: float, v_max: float) -> np.ndarray:
    """[B, T] the least progress the car can make from its state ego [B, 5]: braking as hard as the
    limits allow (acceleration and jerk), down to rest. The tracking never targets less: a raw plan
    that stays behind it cannot be met, and pulling toward it asks the car to reverse, or, since it
    cannot, to loop back (a car at walking pace circled)."""
    return braking_progress(ego, path.progress.shape[1], path.dt, a_min, jerk, v_max)


def braking_progress(ego: np.ndarray, horizon: int, dt: float, a_min: float, jerk: float, v_max: float) -> np.ndarray:
    """[B, T] the progress (m) of a car braking from its state ego [B, 5] as hard as a_min and jerk
    allow, down to rest, at the T knots dt..T dt."""
    B = len(ego)
    s, v, a = np.empty((B, horizon)), np.empty((B, horizon)), np.empty((B, horizon))
    zero = np.zeros((B, horizon))
    _predict(zero, zero, np.ascontiguousarray(ego, dtype=np.float64), dt, a_min, 0.0, jerk, v_max, 1.0, 0.0, s, v, a)
    return s


def predict_progress(
    path: RawPath, ego: np.ndarray, a_min: float, a_max: float, jerk: float, v_max: float, settle: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the car will be along the path: the raw progress chased from the ego's speed and acceleration
    under the longitudinal limits (a critically damped chase with time constant `settle` s, acceleration
    and jerk clipped, speed in [0, v_max]). ego [B, 5] -> (progress [B, T] m, speed [B, T] m/s,
    acceleration [B, T] m/s^2).

    The first SQP pass linearises its limits and matches its tracking frames there: a plan slower than
    the car is driven ahead of it along the path, not at the raw plan's own positions.
    """
    B, T = path.progress.shape
    s, v, a = np.empty((B, T)), np.empty((B, T)), np.empty((B, T))
    _predict(path.progress, path.speed, np.ascontiguousarray(ego, dtype=np.float64), path.dt, a_min, a_max, jerk, v_max, settle, 0.1, s, v, a)
    return s, v, a


@njit(cache=True)
def _predict(progress, speed, ego, dt, a_min, a_max, jerk, v_max, settle, catch_up, out_s, out_v, out_a) -> None:  # noqa: ANN001
    """A critically damped chase of the raw progress [B, T] and speed [B, T] from the ego's state, its
    position gain `catch_up` times that of critical damping (the QP, soft on progress, does not race
    to catch up either)."""
    B, T = progress.shape
    kp, kv = catch_up / (settle * settle), 2.0 / settle
    for p in range(B):
        s, v = 0.0, min(max(ego[p, 3], 0.0), v_max)
        a = min(max(ego[p, 4], a_min), a_max)
        for k in range(T):
            want = kp * (progress[p, k] - s - v * dt) + kv * (speed[p, k] - v)
            step = min(max(want, a_min), a_max)
            step = min(max(step, a - jerk * dt), a + jerk * dt)
            v_next = v + 0.5 * dt * (a + step)
            if v_next < 0.0 or v_next > v_max:  # stop at rest or at the speed limit (no overshoot)
                v_next = min(max(v_next, 0.0), v_max)
                step = 2.0 * (v_next - v) / dt - a
            s += dt * v + dt * dt / 3.0 * a + dt * dt / 6.0 * step
            v, a = v_next, step
            out_s[p, k], out_v[p, k], out_a[p, k] = s, v, a
