"""(Scenario, t0) -> PlanningSample: one planning problem in the ego frame at t0 (numpy)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numba import njit

from boxplan.checks import float_field, int_field
from boxplan.scene.frames import ego_from_world, transform_points, transform_states
from boxplan.scene.scenario import MapType, Scenario, ScenarioError


@dataclass(frozen=True)
class SampleConfig:
    """What one sample holds. Every field is part of the feature cache's identity."""

    history_steps: int = 20
    """Past steps before t0 (t0 itself is added: H = history_steps + 1)."""
    future_steps: int = 80
    dt: float = 0.1
    agent_radius: float = 50.0
    max_agents: int = 64
    map_radius: float = 60.0
    max_map_elements: int = 128
    map_points: int = 20
    window_stride: int = 1
    """Steps between consecutive t0 of the sliding windows."""
    map_types: tuple[int, ...] = (
        MapType.LANE,
        MapType.LANE_BOUNDARY,
        MapType.ROAD_LINE,
        MapType.ROAD_EDGE,
        MapType.CROSSWALK,
        MapType.STOP_LINE,
        MapType.SPEED_BUMP,
    )

    def __post_init__(self) -> None:
        for name, low in (("history_steps", 1), ("future_steps", 1), ("max_agents", 1),
                          ("max_map_elements", 1), ("map_points", 2), ("window_stride", 1)):
            int_field(self, name, low)
        for name in ("dt", "agent_radius", "map_radius"):
            float_field(self, name, above=0.0)
        types = self.map_types
        if not isinstance(types, (tuple, list)) or not all(
            isinstance(t, int) and not isinstance(t, bool) and t in _MAP_TYPE_VALUES for t in types
        ):
            raise ValueError(f"SampleConfig.map_types must be a list of MapType values {sorted(_MAP_TYPE_VALUES)}, "
                             f"got {types!r}")
        object.__setattr__(self, "map_types", tuple(types))

    @property
    def window(self) -> int:
        return self.history_steps + 1 + self.future_steps


_MAP_TYPE_VALUES = frozenset(int(t) for t in MapType)


@dataclass(frozen=True)
class PlanningSample:
    """One scenario at t0 in the ego frame at t0 (ego centre at the origin, facing +x).

    H = history_steps + 1 (the last is t0), T = future_steps (0 from `build_sample(futures=False)`),
    N agents (nearest first), M map elements, P points per element.
    """

    scenario_id: str
    t0_index: int
    t0: float
    ego_from_world: np.ndarray
    """[3, 3] float64."""
    ego_history: np.ndarray
    """[H, 5] float64 (x, y, yaw, vx, vy)."""
    ego_history_valid: np.ndarray
    """[H] bool."""
    ego_size: np.ndarray
    """[2] float64 (length, width)."""
    agents_history: np.ndarray
    """[N, H, 5] float64."""
    agents_history_valid: np.ndarray
    """[N, H] bool."""
    agents_future: np.ndarray
    """[N, T, 5] float64: the agents' logged futures."""
    agents_future_valid: np.ndarray
    """[N, T] bool."""
    agents_size: np.ndarray
    """[N, 2] float64."""
    agents_type: np.ndarray
    """[N] int64 of AgentType."""
    agent_ids: tuple[str, ...]
    map_polylines: np.ndarray
    """[M, P, 2] float64, resampled by arc length."""
    map_valid: np.ndarray
    """[M, P] bool."""
    map_types: np.ndarray
    """[M] int64 of MapType."""
    expert_future: np.ndarray
    """[T, 3] float64 (x, y, yaw): the imitation target."""
    expert_future_valid: np.ndarray
    """[T] bool."""
    map_on_route: np.ndarray | None = None
    """[M] bool: the element is a lane of the scenario's route (Scenario.route); None: all False."""


@dataclass(frozen=True)
class MapIndex:
    """A scenario's map elements flattened once, densified to at most `spacing` metres between points.

    points: [K, 2]; element: [K] element index of each point; arc: [K] arc length from the element's
    first point; starts: [E] first point of each element; types: [E] MapType; centers [E, 2] and
    radii [E]: a circle around each element, to skip the far ones without touching their points;
    on_route: [E] bool, the element is a lane of Scenario.route.
    """

    points: np.ndarray
    element: np.ndarray
    arc: np.ndarray
    starts: np.ndarray
    types: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    on_route: np.ndarray

    @staticmethod
    def build(scenario: Scenario, types: tuple[int, ...], spacing: float = 2.0) -> MapIndex:
        polylines, kinds, on_route = [], [], []
        wanted = set(int(t) for t in types)
        route = set(scenario.route or ())
        for feature in scenario.map_features:
            if int(feature.type) in wanted:
                line = feature.polyline
                if feature.type == MapType.CROSSWALK and feature.polygon is not None:
                    line = np.vstack([feature.polygon, feature.polygon[:1]])
                polylines.append(line)
                kinds.append(int(feature.type))
                on_route.append(feature.type == MapType.LANE and feature.id in route)
        polylines = densify_lines(polylines, spacing)
        if not polylines:
            empty = np.zeros(0, dtype=np.int64)
            return MapIndex(np.zeros((0, 2)), empty, np.zeros(0), empty, empty, np.zeros((0, 2)), np.zeros(0),
                            np.zeros(0, dtype=bool))
        counts = np.array([len(p) for p in polylines])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        element = np.repeat(np.arange(len(polylines)), counts)
        points = np.vstack(polylines)
        step = np.concatenate([[0.0], np.hypot(*np.diff(points, axis=0).T)])
        step[starts] = 0.0
        arc = np.cumsum(step)
        arc -= np.repeat(arc[starts], counts)
        centers = np.add.reduceat(points, starts) / counts[:, None]
        radii = np.maximum.reduceat(np.hypot(*(points - centers[element]).T), starts)
        return MapIndex(points, element, arc, starts, np.array(kinds, dtype=np.int64), centers, radii,
                        np.array(on_route, dtype=bool))


def densify(line: np.ndarray, spacing: float) -> np.ndarray:
    """Insert points so consecutive points of `line` [P, 2] are at most `spacing` apart."""
    if len(line) < 2:
        return line.astype(np.float64)
    seg = np.diff(line, axis=0)
    pieces = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / spacing).astype(np.int64))
    idx = np.repeat(np.arange(len(seg)), pieces)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    frac = (np.arange(len(idx)) - first) / pieces[idx]
    return np.vstack([line[idx] + seg[idx] * frac[:, None], line[-1:]])


def densify_lines(lines: list[np.ndarray], spacing: float) -> list[np.ndarray]:
    """`densify(line, spacing)` of every line [P_i, 2] in one pass (the same points, bit for bit)."""
    out: list[np.ndarray | None] = [None] * len(lines)
    long = [k for k, line in enumerate(lines) if len(line) >= 2]
    for k in range(len(lines)):
        if len(lines[k]) < 2:
            out[k] = lines[k].astype(np.float64)
    if long:
        counts = np.array([len(lines[k]) for k in long])
        flat = np.concatenate([lines[k] for k in long])
        last = np.cumsum(counts) - 1  # each line's last point, which starts no segment
        begin = np.delete(np.arange(len(flat) - 1), last[:-1])
        seg = flat[begin + 1] - flat[begin]
        pieces = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / spacing).astype(np.int64))
        idx = np.repeat(np.arange(len(seg)), pieces)
        first = np.repeat(np.cumsum(pieces) - pieces, pieces)
        frac = (np.arange(len(idx)) - first) / pieces[idx]
        # a line's output: its segments' pieces, then its last point as it is
        line_pieces = np.add.reduceat(pieces, np.cumsum(counts - 1) - (counts - 1))
        sizes = line_pieces + 1
        ends = np.cumsum(sizes) - 1
        dense = np.empty((int(sizes.sum()), flat.shape[1]), dtype=np.result_type(flat, frac))
        at_piece = np.ones(len(dense), dtype=bool)
        at_piece[ends] = False
        dense[at_piece] = flat[begin][idx] + seg[idx] * frac[:, None]
        dense[ends] = flat[last]
        for k, part in zip(long, np.split(dense, ends[:-1] + 1)):
            out[k] = part
    return out  # type: ignore[return-value]


def resample(line: np.ndarray, n: int) -> np.ndarray:
    """`line` [P, 2] resampled to `n` points equally spaced by arc length ([n, 2]); P == 1 repeats it."""
    if len(line) == 1:
        return np.repeat(line, n, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    if s[-1] <= 0:
        return np.repeat(line[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])], axis=-1)


def valid_t0_indices(scenario: Scenario, config: SampleConfig) -> np.ndarray:
    """Every t0 whose whole window (history, t0, future) has a valid ego, every `window_stride` steps."""
    h, f = config.history_steps, config.future_steps
    if scenario.num_steps < config.window:
        return np.zeros(0, dtype=np.int64)
    valid = scenario.ego_valid.astype(np.int64)
    run = np.convolve(valid, np.ones(config.window, dtype=np.int64), mode="valid")
    t0 = np.nonzero(run == config.window)[0] + h
    t0 = t0[t0 + f < scenario.num_steps]
    return t0[:: config.window_stride] if len(t0) else t0


def check_dt(scenario: Scenario, config: SampleConfig) -> None:
    if abs(scenario.dt - config.dt) > 1e-3:
        raise ScenarioError(
            f"scenario {scenario.scenario_id!r} (from {scenario.source}): step {scenario.dt:.4f} s, "
            f"but the sample config expects dt = {config.dt} s; resample the log first"
        )


def build_sample(
    scenario: Scenario,
    t0_index: int,
    config: SampleConfig = SampleConfig(),
    map_index: MapIndex | None = None,
    futures: bool = True,
) -> PlanningSample:
    """The planning sample of `scenario` at step `t0_index` (needs a valid ego there).

    futures=False leaves the logged futures (the agents' and the expert's) empty, T = 0: planning
    needs only the past, and a closed loop builds a sample every step.
    """
    check_dt(scenario, config)
    h, f = config.history_steps, (config.future_steps if futures else 0)
    if not (0 <= t0_index < scenario.num_steps) or not scenario.ego_valid[t0_index]:
        raise ScenarioError(
            f"scenario {scenario.scenario_id!r}: t0 index {t0_index} is outside [0, {scenario.num_steps}) "
            "or has no valid ego state"
        )
    x, y, yaw = scenario.ego[t0_index, :3]
    e_from_w = ego_from_world(x, y, yaw)
    hist = _window(t0_index - h, t0_index + 1, scenario.num_steps)
    fut = _window(t0_index + 1, t0_index + 1 + f, scenario.num_steps)

    ego_hist, ego_hist_valid = _take(scenario.ego[None], scenario.ego_valid[None], hist)
    ego_fut, ego_fut_valid = _take(scenario.ego[None], scenario.ego_valid[None], fut)
    ego_hist = transform_states(e_from_w, ego_hist[0])
    ego_fut = transform_states(e_from_w, ego_fut[0])

    chosen = _nearest_agents(scenario, t0_index, config)
    ag_hist, ag_hist_valid = _take(scenario.agents[chosen], scenario.agents_valid[chosen], hist)
    ag_fut, ag_fut_valid = _take(scenario.agents[chosen], scenario.agents_valid[chosen], fut)

    if map_index is None:
        map_index = MapIndex.build(scenario, config.map_types)
    polylines, map_valid, map_types, on_route = _nearest_map(map_index, e_from_w, config)
    return PlanningSample(
        scenario_id=scenario.scenario_id,
        t0_index=int(t0_index),
        t0=float(scenario.timestamps[t0_index]),
        ego_from_world=e_from_w,
        ego_history=np.where(ego_hist_valid[0, :, None], ego_hist, 0.0),
        ego_history_valid=ego_hist_valid[0],
        ego_size=scenario.ego_size.copy(),
        agents_history=np.where(ag_hist_valid[..., None], transform_states(e_from_w, ag_hist), 0.0),
        agents_history_valid=ag_hist_valid,
        agents_future=np.where(ag_fut_valid[..., None], transform_states(e_from_w, ag_fut), 0.0),
        agents_future_valid=ag_fut_valid,
        agents_size=scenario.agents_size[chosen],
        agents_type=scenario.agents_type[chosen].astype(np.int64),
        agent_ids=tuple(scenario.agent_ids[i] for i in chosen),
        map_polylines=polylines,
        map_valid=map_valid,
        map_types=map_types,
        expert_future=np.where(ego_fut_valid[0, :, None], ego_fut[:, :3], 0.0),
        expert_future_valid=ego_fut_valid[0],
        map_on_route=on_route,
    )


@njit(cache=True)
def _reach(d, begins, radius):  # noqa: ANN001, ANN202
    """Per element (its points d[begins[e]:begins[e + 1]], the last to the end): the nearest point's
    distance, and the first and last point within `radius` (len(d) and -1 where none is)."""
    count = begins.shape[0]
    nearest = np.empty(count)
    first = np.full(count, d.shape[0], dtype=np.int64)
    last = np.full(count, -1, dtype=np.int64)
    for e in range(count):
        stop = begins[e + 1] if e + 1 < count else d.shape[0]
        best = d[begins[e]]
        for k in range(begins[e], stop):
            best = min(best, d[k])
            if d[k] <= radius:
                if first[e] == d.shape[0]:
                    first[e] = k
                last[e] = k
        nearest[e] = best
    return nearest, first, last


@njit(cache=True)
def _crop(local, arc, begins, chosen, first, last, frac, offset):  # noqa: ANN001, ANN202
    """[C, P, 2] the chosen elements' stretches from point `first` to point `last` resampled at arc
    fractions `frac` [P]. Each query is found on one increasing key over all points (arc + element
    rank * offset) as np.searchsorted(side="right") finds it, and every value is numpy's IEEE float64
    arithmetic in numpy's order (no fastmath): the points equal the vectorised code's bit for bit."""
    n = arc.shape[0]
    key = np.empty(n)
    rank = 0
    for k in range(n):
        while rank + 1 < begins.shape[0] and k >= begins[rank + 1]:
            rank += 1
        key[k] = arc[k] + float(rank) * offset
    out = np.empty((chosen.shape[0], frac.shape[0], 2))
    for c in range(chosen.shape[0]):
        a0, a1 = arc[first[c]], arc[last[c]]
        shift = float(chosen[c]) * offset
        top = max(last[c] - 1, first[c])
        for j in range(frac.shape[0]):
            q = a0 + frac[j] * (a1 - a0)
            value = q + shift
            lo = np.searchsorted(key, value, side="right")  # the first key above value
            seg = min(max(lo - 1, first[c]), top)
            nxt = min(seg + 1, last[c])
            span = arc[nxt] - arc[seg]
            t = (q - arc[seg]) / span if span > 1e-12 else 0.0
            for x in range(2):
                out[c, j, x] = local[seg, x] + (local[nxt, x] - local[seg, x]) * t
    return out


def iter_samples(scenario: Scenario, config: SampleConfig = SampleConfig()) -> Iterator[PlanningSample]:
    """Sliding-window samples over every valid t0 of `scenario` (the map is indexed once)."""
    check_dt(scenario, config)
    map_index = MapIndex.build(scenario, config.map_types)
    for t0 in valid_t0_indices(scenario, config):
        yield build_sample(scenario, int(t0), config, map_index)


def _window(start: int, stop: int, num_steps: int) -> np.ndarray:
    """Step indices [start, stop) and -1 where they fall outside the scenario."""
    idx = np.arange(start, stop)
    return np.where((idx >= 0) & (idx < num_steps), idx, -1)


def _take(states: np.ndarray, valid: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """states [N, S, 5], valid [N, S] at step indices idx [W] (-1 = outside) -> [N, W, 5], [N, W]."""
    safe = np.maximum(idx, 0)
    return states[:, safe], valid[:, safe] & (idx >= 0)[None]


def _nearest_agents(scenario: Scenario, t0: int, config: SampleConfig) -> np.ndarray:
    """Indices of the agents valid at t0 within agent_radius of the ego, nearest first, at most max_agents."""
    if scenario.num_agents == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.hypot(*(scenario.agents[:, t0, :2] - scenario.ego[t0, :2]).T)
    ok = np.nonzero(scenario.agents_valid[:, t0] & (d <= config.agent_radius))[0]
    return ok[np.argsort(d[ok], kind="stable")][: config.max_agents]


def _nearest_map(
    index: MapIndex, e_from_w: np.ndarray, config: SampleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The nearest map elements within map_radius, each cropped to the stretch from its first to its last
    point inside the radius and resampled by arc length: [M, P, 2], [M, P], [M] types, [M] on the route."""
    p = config.map_points
    empty = np.zeros((0, p, 2)), np.zeros((0, p), dtype=bool), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
    if len(index.points) == 0:
        return empty
    # Only elements whose circle reaches the radius can have a point inside it: work on their points
    # alone, one after another (a third of a nuScenes map's points or fewer).
    ego_xy = -e_from_w[:2, :2].T @ e_from_w[:2, 2]
    near = np.flatnonzero(np.hypot(*(index.centers - ego_xy).T) - index.radii <= config.map_radius)
    if not len(near):
        return empty
    counts = np.diff(np.append(index.starts, len(index.points)))[near]
    ends = np.cumsum(counts)
    begins = ends - counts
    pts = np.repeat(index.starts[near] - begins, counts) + np.arange(ends[-1])
    local = transform_points(e_from_w, index.points[pts])
    d = np.hypot(local[:, 0], local[:, 1])
    nearest, first, last = _reach(d, begins, float(config.map_radius))
    ok = np.nonzero(nearest <= config.map_radius)[0]
    chosen = ok[np.argsort(nearest[ok], kind="stable")][: config.max_map_elements]  # among `near`
    if len(chosen) == 0:
        return empty
    first, last = first[chosen], last[chosen]
    # Query arc lengths along each cropped stretch; locate them on the flat, per-element arc axis.
    arc = index.arc[pts]
    offset = arc.max() + 1.0  # elements one after another on one increasing key
    polylines = _crop(local, arc, begins, chosen, first, last, np.linspace(0.0, 1.0, p), offset)
    valid = np.ones((len(chosen), p), dtype=bool)
    valid[last == first, 1:] = False  # a single point (a stop sign) is one valid point
    return polylines, valid, index.types[near[chosen]], index.on_route[near[chosen]]
