"""The yield guard: a raw plan re-timed along its own path so that it stays behind the objects it would meet.

Nothing in imitation makes a network wait for an oncoming car before it turns across its lane, or hold
back behind a slower car: the logs teach where to drive far better than when. The guard checks every plan
against the objects around the ego, each predicted at constant velocity over the horizon (as PDM-Closed
forecasts agents), in the plan's S-T graph (as Apollo's speed planners do): at each step, the stretch of
the plan's path on which the ego's box would overlap the object's box. An object the plan clears ahead of
at every such step passes behind it, and one already level with or behind the ego is left to the driver
behind; for every other object, the plan stays short of that stretch until the object has left it. The
plan's path is kept and only its speed profile gives: it brakes at `decel` where that is early enough,
harder (up to `max_decel`) where it is not, and never drives faster than the raw plan, with two
exceptions, each on along the road ahead past the plan's end where the caller gives that road: where
nothing binds, a plan it slowed may come back up to the car's own recent fastest speed (`resume`: the
network plans the speed the car has, so without it a plan stopped for a crossing car stays stopped);
and behind a lead (`follow`, off by default), a car ahead on the path that drives away faster than the
plan is followed up to its speed.

Objects are `[N, 7]` rows in the ego frame at t0 (ego centre at the origin, facing +x): x, y, yaw, vx, vy,
length, width: what the stack's 3D perception reports. A simulator hands the planner its world's objects
within VIEW of the ego (`objects_in_view`); a caller that gives none gets the network's sample's agents
(`objects_of`, within the sample's agent_radius), which at urban speeds see an oncoming car too late to
wait for it. The constant-velocity forecast is the guard's only model of the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from boxplan.kinematics import Limits
from boxplan.scene.frames import ego_from_world, transform_states
from boxplan.scene.scenario import Scenario

OBJECT_FIELDS = 7
"""x, y, yaw, vx, vy, length, width."""
LEAD_ALIGNMENT = 0.7
"""Share of an object's speed that must be along the path for it to count as a lead (within ~45 deg)."""
VIEW = 100.0
"""m around the ego within which a simulator reports objects to the guard (`objects_in_view`)."""


@dataclass(frozen=True)
class GuardConfig:
    """How close the guard lets a plan come to the objects it yields to, and how it brakes."""

    lateral_margin: float = 0.5
    """m of clearance between the ego's side and an object's side for the two to pass."""
    longitudinal_margin: float = 2.0
    """m the ego stays short of the stretch of path an object occupies."""
    headway: float = 1.0
    """s of the ego's own speed it keeps short of an object's stretch on top of the margin (IDM's time
    headway: the faster the ego, the longer its gap, so that time to collision stays above it)."""
    pass_gap: float = 1.5
    """s by which the plan must have cleared an object's stretch of path before the object reaches it,
    for the guard to let the plan go first."""
    decel: float = 3.0
    """m/s^2 of braking the guard plans with where it starts braking in time."""
    max_decel: float = 6.0
    """m/s^2 of braking it allows where `decel` comes too late."""
    follow: bool = False
    """Go on behind a lead on the path that drives away faster than the plan (up to its speed, a headway
    behind), as a driver follows traffic (the network alone holds its own speed). Off by default: on the
    held-out logs it got the planner going but closer to what it then met (README)."""
    follow_accel: float = 1.0
    """m/s^2 at which the plan speeds up behind a lead, or back to the speed it had (`resume_window`)."""
    first_come: float = 0.0
    """s: where the other road users react to the ego (highway-env's traffic, reactive log replay), an
    object whose stretch of path the plan enters at least this long before the object reaches it is left
    to give way; 0: off (logged traffic does not react, so the plan waits for every object it would meet)."""
    resume_window: float = 10.0
    """s of the car's own speeds a simulator remembers (`boxplan.eval.policies.PlannerPolicy`): where
    nothing binds, the plan may come back up to the fastest of them (the network plans the speed the
    car has, so a plan the guard slowed would stay slow, and one it stopped would stay stopped); 0: off."""

    def __post_init__(self) -> None:
        for name in ("lateral_margin", "longitudinal_margin", "headway", "pass_gap", "first_come", "resume_window"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"GuardConfig.{name}: expected >= 0, got {getattr(self, name)!r}")
        if not self.follow_accel > 0:
            raise ValueError(f"GuardConfig.follow_accel: expected m/s^2 > 0, got {self.follow_accel!r}")
        if not 0 < self.decel <= self.max_decel:
            raise ValueError(f"GuardConfig: expected 0 < decel <= max_decel, got {self.decel!r}, {self.max_decel!r}")


def objects_of(history: np.ndarray, valid: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Object rows [K, 7] of the agents valid at t0: history [N, H, 5] (x, y, yaw, vx, vy in the ego frame,
    the last step t0), valid [N, H], sizes [N, 2] (length, width)."""
    now = valid[:, -1]
    return np.column_stack([history[now, -1, :5], sizes[now, :2]]).astype(np.float64)


def objects_in_view(scenario: Scenario, index: int, radius: float = VIEW) -> np.ndarray:
    """Object rows [K, 7] in the ego frame at step `index` of the agents valid then within `radius` m."""
    x, y, yaw = scenario.ego[index, :3]
    states = scenario.agents[:, index]
    near = scenario.agents_valid[:, index] & (np.hypot(states[:, 0] - x, states[:, 1] - y) <= radius)
    local = transform_states(ego_from_world(x, y, yaw), states[near, :5])
    return np.column_stack([local, scenario.agents_size[near, :2]]).astype(np.float64)


@dataclass(frozen=True)
class GuardPath:
    """The path the guard times a plan along, from the origin: the raw plan's own points (`raw` of them,
    the origin first) and, when the caller gives the road ahead, that road on past the plan's end (where
    a lead the plan should follow drives on). points [P, 2], arc length [P], heading [P] (unwrapped)."""

    points: np.ndarray
    arc: np.ndarray
    heading: np.ndarray
    raw: int

    @staticmethod
    def of(plan: np.ndarray, ahead: np.ndarray | None = None, join: float = 2.0) -> GuardPath:
        """plan [T, 3]; ahead [R, 2] the road ahead from the origin (the route path), used past the plan's
        end when that end lies within `join` m of it."""
        points = np.vstack([np.zeros((1, 2)), plan[:, :2]])
        heading = np.concatenate([[0.0], plan[:, 2]])
        if ahead is not None and len(ahead) >= 2:
            d = np.hypot(*(ahead - points[-1]).T)
            i = int(np.argmin(d))
            if d[i] <= join and i + 1 < len(ahead):
                rest = ahead[i + 1 :]
                seg = np.diff(np.vstack([points[-1:], rest]), axis=0)
                points = np.vstack([points, rest])
                heading = np.concatenate([heading, np.arctan2(seg[:, 1], seg[:, 0])])
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
        return GuardPath(points, arc, np.unwrap(heading), len(plan) + 1)

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Poses [T, 3] at arc lengths s [T] (headings interpolated)."""
        return np.column_stack([np.interp(s, self.arc, self.points[:, 0]), np.interp(s, self.arc, self.points[:, 1]),
                                np.interp(s, self.arc, self.heading)])


def arc_bound(
    path: GuardPath, driven: np.ndarray, objects: np.ndarray, ego_size: tuple[float, float], dt: float,
    config: GuardConfig,
) -> tuple[np.ndarray, float]:
    """([T] the furthest arc length along the path the ego may have reached at each step, inf where
    nothing binds; the speed along the path of the lead the plan may follow, 0 without one). driven [T]:
    the arc length the ego would reach at each step unguarded; objects [N, 7]; ego_size (length, width)."""
    steps = len(driven)
    gap = int(round(config.pass_gap / dt))
    early = np.concatenate([np.zeros(gap), driven])[:steps]  # where the plan is pass_gap earlier
    first = int(round(config.first_come / dt))
    bound, lead, lead_at = np.full(steps, np.inf), 0.0, np.inf
    objects = objects[_may_meet(objects, path.points, ego_size, steps * dt, config)]
    s_lo, s_hi, hit, along = occupied(path, objects, ego_size, dt, config)  # [N, T] each
    for obj, lo, hi, on, speed in zip(objects, s_lo, s_hi, hit, along):
        if not on.any():
            continue
        k0 = int(np.argmax(on))
        if lo[k0] <= 0.0:
            continue  # level with or behind the ego: it is the one to keep clear
        if on[0] and lo[0] < lead_at and speed[0] > LEAD_ALIGNMENT * np.hypot(obj[3], obj[4]):
            lead, lead_at = speed[0], lo[0]  # on the path ahead now, driving along it
        if np.all(early[on] >= hi[on]):
            continue  # the plan has cleared the stretch pass_gap before the object is on it
        if first > 0 and k0 >= first and driven[k0 - first] >= lo[k0]:
            continue  # reactive traffic: the plan is on the stretch `first` s before the object comes
        lows = np.where(on, lo, np.inf)
        bound = np.minimum(bound, np.minimum.accumulate(lows[::-1])[::-1])
    return bound, lead


def _may_meet(
    objects: np.ndarray, points: np.ndarray, ego_size: tuple[float, float], horizon: float, config: GuardConfig
) -> np.ndarray:
    """[N] bool: the object's swept centre line over the horizon comes near enough the path's points
    [P, 2] for the two boxes to meet (a cheap test before the step-by-step one)."""
    start, sweep = objects[:, :2], objects[:, 3:5] * horizon  # [N, 2]
    rel = points[None, :, :] - start[:, None, :]  # [N, P, 2]
    u = np.clip((rel * sweep[:, None, :]).sum(-1) / np.maximum((sweep**2).sum(-1), 1e-12)[:, None], 0.0, 1.0)
    gap = np.hypot(*(rel - u[..., None] * sweep[:, None, :]).transpose(2, 0, 1)).min(axis=1)
    spacing = np.hypot(*np.diff(points, axis=0).T).max(initial=0.0)
    reach = 0.5 * np.hypot(*ego_size) + 0.5 * np.hypot(objects[:, 5], objects[:, 6]) + config.lateral_margin
    return gap < reach + spacing


def occupied(
    path: GuardPath, objects: np.ndarray, ego_size: tuple[float, float], dt: float, config: GuardConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For objects [N, 7] predicted at constant velocity over the plan's steps: the stretch [s_lo, s_hi]
    ([N, T] each) of the path's arc lengths at which the ego's centre would put its box into the
    object's, whether the boxes meet at all ([N, T] bool), measured at the path point nearest the object,
    and the object's speed along the path there ([N, T], >= 0)."""
    t = dt * np.arange(1, path.raw)
    centre = objects[:, None, :2] + objects[:, None, 3:5] * t[None, :, None]  # [N, T, 2]
    j = _nearest(centre, path.points)  # [N, T]
    cos, sin = np.cos(path.heading[j]), np.sin(path.heading[j])
    rel = centre - path.points[j]
    along = rel[..., 0] * cos + rel[..., 1] * sin
    across = rel[..., 1] * cos - rel[..., 0] * sin
    turn = objects[:, 2:3] - path.heading[j]
    half_l, half_w = 0.5 * objects[:, 5:6], 0.5 * objects[:, 6:7]
    extent_along = np.abs(half_l * np.cos(turn)) + np.abs(half_w * np.sin(turn))
    extent_across = np.abs(half_l * np.sin(turn)) + np.abs(half_w * np.cos(turn))
    hit = np.abs(across) < 0.5 * ego_size[1] + extent_across + config.lateral_margin
    reach = extent_along + 0.5 * ego_size[0] + config.longitudinal_margin
    middle = path.arc[j] + along
    speed_along = np.maximum(objects[:, 3:4] * cos + objects[:, 4:5] * sin, 0.0)
    return middle - reach, middle + reach, hit, speed_along


@njit(cache=True)
def _nearest(centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[N, T] index of the point of points [P, 2] nearest each of centre [N, T, 2]."""
    n, t = centre.shape[:2]
    out = np.zeros((n, t), dtype=np.int64)
    for a in range(n):
        for b in range(t):
            best = np.inf
            for p in range(len(points)):
                d = (centre[a, b, 0] - points[p, 0]) ** 2 + (centre[a, b, 1] - points[p, 1]) ** 2
                if d < best:
                    best, out[a, b] = d, p
    return out


def bend_speed(path: GuardPath, limits: Limits, decel: float, window: float = 2.0) -> np.ndarray:
    """[P] the speed the car can take at each path point: at most the limits' lateral acceleration and yaw
    rate on the path's curvature (averaged over `window` m), braking at `decel` ahead of a bend."""
    points, arc = path.points, path.arc
    seg = np.diff(points, axis=0)
    length = np.hypot(*seg.T)
    moving = length > 1e-3
    if moving.sum() < 2:
        return np.full(len(arc), np.inf)
    direction = np.unwrap(np.arctan2(seg[moving, 1], seg[moving, 0]))
    mid = (arc[:-1] + 0.5 * length)[moving]
    back = np.interp(np.maximum(arc - window, 0.0), mid, direction)
    front = np.interp(np.minimum(arc + window, arc[-1]), mid, direction)
    span = np.minimum(arc + window, arc[-1]) - np.maximum(arc - window, 0.0)
    kappa = np.maximum(np.abs(front - back) / np.maximum(span, 1e-3), 1e-9)
    cap = np.minimum(np.sqrt(limits.max_abs_lat_accel / kappa), limits.max_abs_yaw_rate / kappa)
    # Braking ahead of a bend: v_i^2 <= cap_j^2 + 2 decel (s_j - s_i) for every j >= i, a suffix minimum.
    reach = cap**2 + 2 * decel * arc
    return np.sqrt(np.minimum.accumulate(reach[::-1])[::-1] - 2 * decel * arc)


def retime(
    path: GuardPath, speed: float, bound: np.ndarray, dt: float, config: GuardConfig, cap: np.ndarray,
    lead: float = 0.0,
) -> np.ndarray:
    """[T] arc lengths along the path driven from `speed` (m/s, the ego's now), no further than bound [T]
    (inf: no bound): at each step the fastest speed, at most the raw plan's (or, following a lead, the
    lead's speed reached at `follow_accel`) and cap [P] (what the bends allow, `bend_speed`), from which
    braking at `decel` keeps within every later bound; where none does, braking at `max_decel`. Without
    a lead it is never ahead of the raw plan."""
    end = path.arc[-1] if lead > 0 else -1.0
    return _retime(path.arc[: path.raw], path.arc, cap, bound, dt, config.decel, config.max_decel,
                   config.follow_accel, lead, max(float(speed), 0.0), end, config.headway)


@njit(cache=True)
def _retime(
    raw_arc: np.ndarray, arc: np.ndarray, cap: np.ndarray, bound: np.ndarray, dt: float, decel: float,
    max_decel: float, follow_accel: float, lead: float, speed: float, end: float, headway: float,
) -> np.ndarray:
    """`retime`'s steps: raw_arc [T+1] the raw plan's arc lengths, arc / cap [P] the path's arc lengths and
    bend speeds, bound [T] (kept `headway` s of the speed then short of); end < 0: never ahead of the raw
    plan, else the path's end."""
    steps = len(raw_arc) - 1
    out = np.empty(steps)
    s, v, step = 0.0, speed, decel * dt
    for k in range(steps):
        raw_v = (raw_arc[k + 1] - raw_arc[k]) / dt
        low = max(0.0, v - max_decel * dt)
        want = raw_v if lead <= raw_v else max(raw_v, min(lead, v + follow_accel * dt))
        high = max(low, min(want, np.interp(s, arc, cap)))
        best = high
        for m in range(steps - k):
            room = bound[k + m] - s
            if room < np.inf:
                best = min(best, _fastest_within(room, m, dt, step, high, headway))
        v = min(max(best, low), high)
        s = min(s + v * dt, raw_arc[k + 1] if end < 0 else end)
        out[k] = s
    return out


@njit(cache=True)
def _fastest_within(room: float, m: int, dt: float, step: float, top: float, headway: float) -> float:
    """The fastest speed v (at most `top`) for the next step from which braking by `step` m/s a step keeps
    the distance driven over the next m + 1 steps, plus `headway` s of the speed then, within `room`:
    v dt + dt sum_{i=1..m} max(v - i step, 0) + headway max(v - m step, 0) <= room. Exact (piecewise
    linear in v, breakpoints at j step); -inf where room < 0."""
    if room < 0.0:
        return -np.inf
    j = 0
    while (j + 1) * step < top:
        up = j + 1
        n = min(up, m)
        if dt * step * (up + n * up - n * (n + 1) / 2) + headway * step * max(up - m, 0) > room:
            break
        j = up
    n = min(j, m)
    gap = headway if j >= m else 0.0  # the headway term grows with v on this piece
    v = (room + dt * step * n * (n + 1) / 2 + gap * m * step) / (dt * (1 + n) + gap)
    return min(v, (j + 1) * step)


def yield_plan(
    plan: np.ndarray, speed: float, objects: np.ndarray, ego_size: tuple[float, float], dt: float,
    config: GuardConfig = GuardConfig(), limits: Limits = Limits(), ahead: np.ndarray | None = None,
    resume: float = 0.0,
) -> tuple[np.ndarray, bool]:
    """(plan [T, 3] re-timed to stay behind `objects` [N, 7] and, with `follow`, to go on behind a lead
    that drives away faster than the plan; whether it changed): the raw plan itself where nothing binds.
    speed: the ego's speed now (m/s); limits: those its bends are taken within (the timing the guard
    judges who goes first by); ahead [R, 2]: the road on past the plan's end (`GuardPath.of`); resume:
    a speed (m/s, the car's recent fastest) the plan may come back up to where nothing binds."""
    if len(plan) == 0 or (len(objects) == 0 and resume <= 0):
        return plan, False
    path = GuardPath.of(plan, ahead if (config.follow or resume > 0) else None)
    cap = bend_speed(path, limits, config.decel)
    # Who goes first is judged on the timing the plan would be driven with where nothing binds: with
    # resume, a stopped plan starts up, so a stream of crossing traffic leaves it gaps to take.
    driven = retime(path, speed, np.full(len(plan), np.inf), dt, config, cap, resume)
    bound, lead = arc_bound(path, driven, objects, ego_size, dt, config)
    lead = max(lead if config.follow else 0.0, resume)
    raw_speed = np.diff(path.arc[: path.raw]) / dt
    if np.all(driven <= bound) and not np.any(lead > raw_speed + 1e-6):
        return plan, False
    if lead == resume and np.isinf(bound).all():
        return path.poses(driven), True  # nothing binds: driven is that re-timing already
    return path.poses(retime(path, speed, bound, dt, config, cap, lead)), True
