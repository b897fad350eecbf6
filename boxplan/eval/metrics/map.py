"""The map as the metrics see it: lane centre lines (and optional lane polygons), drivable area, limits.

`MetricMap` is built once per scene from plain arrays (or from a Scenario's map features) and then
answers vectorised queries for many points at once:

- `nearest_lane(points, headings)`: each point's lane, with its station (arc length of its
  projection) along that lane's centre line. Candidates are the lanes whose polygon contains the
  point (nuPlan's "lanes or lane connectors containing the point"), or, on maps with centre lines
  only, those within `lane_match_distance` of it; among them the nearest centre line wins, with a
  penalty for lanes pointing across or against the given heading (where connectors overlap in an
  intersection the nearest centre line is often a crossing one; nuPlan's route logic picks the
  connector the vehicle follows).
- `in_lane(corners)`: whether all four corners of a box lie in one lane or in lanes connected to it
  (nuPlan's "ego within one lane or its connected lanes"); needs lane polygons, and is True
  everywhere when the map has none (a documented simplification: without polygons we cannot tell a
  lane change from lane keeping, so lateral collisions are then never at fault).
- `drivable_distance(points)`: distance to the union of the drivable polygons (0 inside). A map built
  `near` some points (`from_scenario`) holds only the drivable area around them, and answers exactly
  all the same: a point whose answer could depend on what lies beyond is asked of an area built
  around it, then, if need be, of the whole map's.
- `in_intersection(points)`.

The hot loops are over lanes (tens), never over points or time steps: each lane first keeps the
points inside its bounding box, then numpy (centre lines) or `shapely.contains_xy` (polygons) does
the rest for all of them at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from boxplan.scene.drivable import dedup_lines, dedup_points, drivable_area
from boxplan.scene.scenario import MapType, Scenario

_POINT_CHUNK = 16384
DRIVABLE_REACH = 10.0
"""m: how far around the `near` points of `MetricMap.from_scenario` the drivable area is built."""
REGION_TRIES = 2
"""Areas built around the points a `near` map cannot answer, before the whole map's is built."""


@dataclass(frozen=True)
class _Lane:
    points: np.ndarray  # [S + 1, 2] the centre line without repeated points
    stations: np.ndarray  # [S + 1] arc length at each point
    start: np.ndarray  # [S, 2] segment start points
    delta: np.ndarray  # [S, 2] segment vectors
    length2: np.ndarray  # [S] squared segment lengths (> 0)
    lo: np.ndarray  # [2] bounding box
    hi: np.ndarray  # [2]

    def point_at(self, station: float) -> np.ndarray:
        """The centre-line point [2] at `station` (clipped to the line)."""
        j = int(np.clip(np.searchsorted(self.stations, station, side="right") - 1, 0, self.start.shape[0] - 1))
        t = np.clip((station - self.stations[j]) / np.sqrt(self.length2[j]), 0.0, 1.0)
        return self.start[j] + t * self.delta[j]


def _lane_geometry(line: np.ndarray, deduped: bool = False) -> _Lane:
    """The lane's segments; `deduped`: `line` [P, 2] has no repeated consecutive points already."""
    pts = line if deduped else dedup_points(line)
    if pts.shape[0] == 1:  # a degenerate lane: one tiny segment
        pts = np.vstack([pts, pts + 1e-6])
    delta = np.diff(pts, axis=0)
    seg = np.hypot(delta[:, 0], delta[:, 1])
    stations = np.concatenate(([0.0], np.cumsum(seg)))
    return _Lane(pts, stations, pts[:-1], delta, seg**2, pts.min(axis=0), pts.max(axis=0))


def _as_polyline(a: object, name: str, min_points: int) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < min_points or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite array of shape [P >= {min_points}, 2], got {np.shape(a)}")
    return arr


def _union(polygons: tuple[np.ndarray, ...], holes: tuple[np.ndarray, ...] = ()) -> shapely.Geometry | None:
    """The union of the outlines less the union of the holes, prepared for fast queries."""
    if not polygons:
        return None
    geom = shapely.union_all(shapely.make_valid(np.array([shapely.Polygon(p) for p in polygons], dtype=object)))
    if holes:
        cut = shapely.union_all(shapely.make_valid(np.array([shapely.Polygon(p) for p in holes], dtype=object)))
        geom = shapely.difference(geom, cut)
    shapely.prepare(geom)
    return geom


@dataclass(frozen=True)
class MetricMap:
    """Lanes, drivable area and intersections of one scene, world frame, metres.

    lane_centerlines: L arrays [P_i, 2], each in its driving direction.
    lane_polygons: None, or L arrays [Q_i, 2] (each lane's surface outline).
    lane_speed_limits: [L] m/s, NaN where a lane has none.
    lane_connections: [L, L] bool, True where lane j follows or precedes lane i (symmetric; the
        diagonal is True).
    drivable_polygons: outlines [Q, 2] whose union is the drivable area...
    drivable_holes: ...less the union of these outlines [Q, 2] (islands that are not drivable).
    intersection_polygons: outlines [Q, 2] of intersections (may be empty).
    lane_match_distance: m, the farthest a point may be from a centre line to belong to its lane
        (maps without lane polygons).
    lane_heading_weight: m, what a lane pointing across (twice that: against) the heading costs in
        `nearest_lane` when headings are given.
    """

    lane_centerlines: tuple[np.ndarray, ...]
    lane_polygons: tuple[np.ndarray, ...] | None
    lane_speed_limits: np.ndarray
    lane_connections: np.ndarray
    drivable_polygons: tuple[np.ndarray, ...]
    intersection_polygons: tuple[np.ndarray, ...] = ()
    lane_match_distance: float = 2.0
    lane_heading_weight: float = 2.0
    drivable_holes: tuple[np.ndarray, ...] = ()
    _lanes: tuple[_Lane, ...] = field(init=False, repr=False, compare=False)
    _lane_shapes: tuple = field(init=False, repr=False, compare=False)
    _drivable: object = field(init=False, repr=False, compare=False)
    _intersections: object = field(init=False, repr=False, compare=False)
    _region: tuple[np.ndarray, np.ndarray] | None = field(init=False, repr=False, compare=False)
    _whole: list = field(init=False, repr=False, compare=False)  # [scenario, its whole map once built]

    def __post_init__(self) -> None:
        object.__setattr__(self, "_region", None)
        object.__setattr__(self, "_whole", [])
        n = len(self.lane_centerlines)
        lines = tuple(_as_polyline(c, f"lane_centerlines[{i}]", 1) for i, c in enumerate(self.lane_centerlines))
        object.__setattr__(self, "lane_centerlines", lines)
        if self.lane_polygons is not None:
            if len(self.lane_polygons) != n:
                raise ValueError(f"lane_polygons must hold one polygon per lane ({n}), got {len(self.lane_polygons)}")
            polys = tuple(_as_polyline(p, f"lane_polygons[{i}]", 3) for i, p in enumerate(self.lane_polygons))
            object.__setattr__(self, "lane_polygons", polys)
        limits = np.asarray(self.lane_speed_limits, dtype=np.float64)
        if limits.shape != (n,):
            raise ValueError(f"lane_speed_limits must have shape [L] = [{n}] (NaN for none), got {limits.shape}")
        conn = np.asarray(self.lane_connections, dtype=bool)
        if conn.shape != (n, n):
            raise ValueError(f"lane_connections must have shape [L, L] = [{n}, {n}], got {conn.shape}")
        conn = conn | conn.T | np.eye(n, dtype=bool)
        object.__setattr__(self, "lane_speed_limits", limits)
        object.__setattr__(self, "lane_connections", conn)
        drivable = tuple(_as_polyline(p, f"drivable_polygons[{i}]", 3) for i, p in enumerate(self.drivable_polygons))
        inter = tuple(
            _as_polyline(p, f"intersection_polygons[{i}]", 3) for i, p in enumerate(self.intersection_polygons)
        )
        holes = tuple(_as_polyline(p, f"drivable_holes[{i}]", 3) for i, p in enumerate(self.drivable_holes))
        object.__setattr__(self, "drivable_polygons", drivable)
        object.__setattr__(self, "drivable_holes", holes)
        object.__setattr__(self, "intersection_polygons", inter)
        if not self.lane_match_distance > 0:
            raise ValueError(f"lane_match_distance must be positive metres, got {self.lane_match_distance}")
        object.__setattr__(self, "_lanes", tuple(_lane_geometry(c, deduped=True) for c in dedup_lines(list(lines))))
        shapes: tuple = ()
        if self.lane_polygons is not None:
            shapes = tuple(shapely.make_valid(shapely.Polygon(p)) for p in self.lane_polygons)
            for s in shapes:
                shapely.prepare(s)
        object.__setattr__(self, "_lane_shapes", shapes)
        object.__setattr__(self, "_drivable", _union(drivable, holes))
        object.__setattr__(self, "_intersections", _union(inter))

    # ----------------------------------------------------------------- construction
    @classmethod
    def build(
        cls,
        lane_centerlines: list[np.ndarray] | tuple[np.ndarray, ...] = (),
        *,
        lane_polygons: list[np.ndarray] | None = None,
        lane_speed_limits: np.ndarray | list[float | None] | None = None,
        connections: list[tuple[int, int]] = (),
        drivable_polygons: list[np.ndarray] | tuple[np.ndarray, ...] = (),
        intersection_polygons: list[np.ndarray] | tuple[np.ndarray, ...] = (),
        lane_match_distance: float = 2.0,
        lane_heading_weight: float = 2.0,
        drivable_includes_lanes: bool = True,
        drivable_holes: list[np.ndarray] | tuple[np.ndarray, ...] = (),
    ) -> MetricMap:
        """A map from plain arrays. `connections` are (i, j) lane index pairs, lane j following lane i.

        With `drivable_includes_lanes` the lane polygons are added to the drivable area (nuPlan counts
        lanes, lane connectors and drivable polygons).
        """
        n = len(lane_centerlines)
        limits = np.full(n, np.nan) if lane_speed_limits is None else np.array(
            [np.nan if v is None else float(v) for v in lane_speed_limits], dtype=np.float64
        )
        conn = np.zeros((n, n), dtype=bool)
        for i, j in connections:
            conn[i, j] = True
        drivable = tuple(drivable_polygons)
        if drivable_includes_lanes and lane_polygons is not None:
            drivable = drivable + tuple(lane_polygons)
        return cls(
            lane_centerlines=tuple(lane_centerlines),
            lane_polygons=None if lane_polygons is None else tuple(lane_polygons),
            lane_speed_limits=limits,
            lane_connections=conn,
            drivable_polygons=drivable,
            intersection_polygons=tuple(intersection_polygons),
            lane_match_distance=lane_match_distance,
            lane_heading_weight=lane_heading_weight,
            drivable_holes=tuple(drivable_holes),
        )

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, lane_match_distance: float = 2.0, near: np.ndarray | None = None,
        reach: float = DRIVABLE_REACH,
    ) -> MetricMap:
        """Lanes (MapType.LANE centre lines, their polygons when every lane has one, speed limits and
        entry/exit links) and the drivable area of a Scenario (`boxplan.scene.drivable`: drivable
        polygons, the outline rings some converters draw, lane polygons, centre-line-only lanes at
        their measured widths, and junctions).

        near: points [..., 2] the drivable area will be asked about (a run's ego track): it is then
        built only within `reach` m of their bounding box, which is most of the cost of a map, and
        `drivable_distance` still answers every point exactly (see there)."""
        lanes = [f for f in scenario.map_features if f.type == MapType.LANE and f.polyline.shape[0] >= 1]
        index = {f.id: i for i, f in enumerate(lanes)}
        pairs = [(index[e], i) for i, f in enumerate(lanes) for e in f.entry_lanes if e in index]
        pairs += [(i, index[x]) for i, f in enumerate(lanes) for x in f.exit_lanes if x in index]
        polygons = [f.polygon for f in lanes] if lanes and all(f.polygon is not None for f in lanes) else None
        region = None
        if near is not None and np.size(near):
            flat = np.asarray(near, dtype=np.float64).reshape(-1, 2)
            region = (flat.min(axis=0) - reach, flat.max(axis=0) + reach)
        area = drivable_area(scenario, within=region)
        if region is not None and not area.polygons:
            region, area = None, drivable_area(scenario)  # nothing near: the whole map says how far the road is
        built = cls.build(
            [f.polyline for f in lanes],
            lane_polygons=polygons,
            lane_speed_limits=[f.speed_limit for f in lanes],
            connections=pairs,
            drivable_polygons=area.polygons,
            drivable_holes=area.holes,
            lane_match_distance=lane_match_distance,
            drivable_includes_lanes=False,
        )
        if region is not None:
            object.__setattr__(built, "_region", region)
            object.__setattr__(built, "_whole", [scenario])
        return built

    # ----------------------------------------------------------------- queries
    @property
    def num_lanes(self) -> int:
        return len(self.lane_centerlines)

    @property
    def has_lane_polygons(self) -> bool:
        return self.lane_polygons is not None

    @property
    def has_drivable_area(self) -> bool:
        return self._drivable is not None

    def nearest_lane(
        self, points: np.ndarray, headings: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each point's lane, station along it and distance to its centre line.

        points [..., 2]; headings: optional [...] rad of whatever stands at the points.
        Candidates: lanes whose polygon contains the point (maps with lane polygons), else lanes whose
        centre line lies within `lane_match_distance`. The chosen one minimises the distance to its
        centre line plus, when headings are given, `lane_heading_weight` * (1 - cos(heading - lane
        direction)): where lanes overlap (intersections, merges) the one the vehicle drives along
        wins over a crossing or opposing one; a lane that is the only candidate is chosen whatever
        its direction (so driving against the flow is still seen).
        Returns (lane int64 [...] with -1 where none, station [...] m (NaN where none), distance
        [...] m (inf where none)).
        """
        flat = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        m = flat.shape[0]
        yaw = None if headings is None else np.broadcast_to(np.asarray(headings, np.float64), np.shape(points)[:-1])
        yaw = None if yaw is None else yaw.reshape(-1)
        best_cost = np.full(m, np.inf)
        best_d = np.full(m, np.inf)
        best_lane = np.full(m, -1, dtype=np.int64)
        best_station = np.full(m, np.nan)
        reach = self.lane_match_distance
        sorted_points = _SortedPoints(flat)
        for index, lane in enumerate(self._lanes):
            if self._lane_shapes:
                sel = self._contained(self._lane_shapes[index], flat, sorted_points)
            else:
                sel = sorted_points.inside(lane.lo - reach, lane.hi + reach)
            for part in range(0, sel.size, _POINT_CHUNK):
                rows = sel[part : part + _POINT_CHUNK]
                d2, station, seg = _project(flat[rows], lane, with_segment=True)
                d = np.sqrt(d2)
                cost = d.copy()
                if yaw is not None:
                    direction = np.arctan2(lane.delta[seg, 1], lane.delta[seg, 0])
                    cost += self.lane_heading_weight * (1.0 - np.cos(yaw[rows] - direction))
                better = cost < best_cost[rows]
                if not self._lane_shapes:
                    better &= d <= reach
                rows = rows[better]
                best_cost[rows], best_d[rows] = cost[better], d[better]
                best_lane[rows], best_station[rows] = index, station[better]
        shape = np.shape(points)[:-1]
        return best_lane.reshape(shape), best_station.reshape(shape), best_d.reshape(shape)

    def in_lane(self, corners: np.ndarray) -> np.ndarray:
        """Whether there is a lane such that each of the four corners lies in it or in a lane connected
        to it (one lane, or across the joint to its successor or predecessor).

        corners [..., 4, 2] -> bool [...]. True everywhere when the map has no lane polygons.
        """
        corners = np.asarray(corners, dtype=np.float64)
        shape = corners.shape[:-2]
        if not self._lane_shapes:
            return np.ones(shape, dtype=bool)
        flat = corners.reshape(-1, 2)
        sorted_points = _SortedPoints(flat)
        hits = [self._contained(shape_, flat, sorted_points) for shape_ in self._lane_shapes]  # corners per lane
        m = flat.shape[0] // 4
        result = np.zeros(m, dtype=bool)
        covered = np.zeros(m * 4, dtype=bool)
        for lane in range(self.num_lanes):
            group = np.flatnonzero(self.lane_connections[lane])
            if not any(hits[j].size for j in group):
                continue
            covered[:] = False
            for j in group:
                covered[hits[j]] = True
            result |= covered.reshape(m, 4).all(axis=1)
        return result.reshape(shape)

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        """points [..., 2] -> bool [...]: inside an intersection polygon."""
        points = np.asarray(points, dtype=np.float64)
        if self._intersections is None:
            return np.zeros(points.shape[:-1], dtype=bool)
        return shapely.contains_xy(self._intersections, points[..., 0], points[..., 1])

    def drivable_distance(self, points: np.ndarray) -> np.ndarray:
        """points [..., 2] -> distance [...] (m) to the drivable area, 0 inside. Needs drivable polygons.

        On a map built `near` some points, the area is the whole map's inside its region; a point
        whose answer d leaves a square of half-side d around it inside the region is answered there
        (the nearest road point lies in it); the others from an area built around their own squares
        (`_answer_near`, the same test), and what that cannot answer from the whole map's area."""
        if self._drivable is None:
            raise ValueError("the map has no drivable_polygons (nor lane polygons): drivable area is undefined")
        points = np.asarray(points, dtype=np.float64)
        flat = points.reshape(-1, 2)
        out = self._distance_to(self._drivable, flat)
        if self._region is not None:
            beyond = np.flatnonzero(~_answered_in(self._region, flat, out))
            for _ in range(REGION_TRIES):  # the area around those points' own squares, grown if need be
                if not beyond.size:
                    break
                beyond = self._answer_near(flat, out, beyond)
            if beyond.size:
                out[beyond] = self._whole_map().drivable_distance(flat[beyond])
        return out.reshape(points.shape[:-1])

    def _answer_near(self, flat: np.ndarray, out: np.ndarray, beyond: np.ndarray) -> np.ndarray:
        """Answer the points `beyond` [K] (indices into flat [M, 2]; out [M] their distances so far)
        from the drivable area built within the box of their squares of half-side out (far cheaper
        than the whole map when a run leaves the road by a few metres); the indices of those still
        not answered exactly, their out grown to the larger of the two answers."""
        pts, reach = flat[beyond], out[beyond]
        region = ((pts - reach[:, None]).min(axis=0), (pts + reach[:, None]).max(axis=0))
        area = drivable_area(self._whole[0], within=region)
        if not area.polygons:
            return beyond
        found = self._distance_to(_union(area.polygons, area.holes), pts)
        exact = _answered_in(region, pts, found)
        out[beyond] = np.where(exact, found, np.maximum(found, reach))
        return beyond[~exact]

    @staticmethod
    def _distance_to(area: shapely.Geometry, flat: np.ndarray) -> np.ndarray:
        out = np.zeros(flat.shape[0])
        outside = np.flatnonzero(~shapely.contains_xy(area, flat[:, 0], flat[:, 1]))
        if outside.size:
            out[outside] = shapely.distance(area, shapely.points(flat[outside]))
        return out

    def _whole_map(self) -> MetricMap:
        """The map of the whole scenario (a map built `near` points), built on first use."""
        if len(self._whole) == 1:
            self._whole.append(MetricMap.from_scenario(self._whole[0], self.lane_match_distance))
        return self._whole[1]

    def route_line(self, lanes: np.ndarray) -> np.ndarray | None:
        """The centre lines of `lanes` (indices in visiting order) chained into one polyline [P, 2].

        Each next lane joins where the route so far ends (projected onto it), so a lane change onto a
        parallel lane continues along that lane instead of doubling back to its start. None when
        `lanes` is empty.
        """
        if len(lanes) == 0:
            return None
        coords = [self._lanes[int(lanes[0])].points]
        for lane in lanes[1:]:
            geom = self._lanes[int(lane)]
            s0 = float(_project(coords[-1][-1:], geom)[1][0])
            rest = geom.points[geom.stations > s0 + 1e-6]
            if rest.shape[0]:
                coords.append(np.vstack([geom.point_at(s0)[None], rest]))
        return dedup_points(np.vstack(coords))

    @staticmethod
    def _contained(shape: shapely.Geometry, flat: np.ndarray, sorted_points: _SortedPoints) -> np.ndarray:
        """Indices of the points of `flat` [M, 2] inside `shape`."""
        bounds = shapely.bounds(shape)
        rows = sorted_points.inside(bounds[:2], bounds[2:])
        if not rows.size:
            return rows
        return rows[shapely.contains_xy(shape, flat[rows, 0], flat[rows, 1])]


def _answered_in(region: tuple[np.ndarray, np.ndarray], flat: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """[M] bool: the square of half-side distance [M] around each point [M, 2] lies in `region` (lo,
    hi), so the nearest drivable point is inside it: an area that is the whole map's there answers
    exactly."""
    lo, hi = region
    return np.all((flat - distance[:, None] >= lo) & (flat + distance[:, None] <= hi), axis=1)


class _SortedPoints:
    """Points [M, 2] sorted by x once, so that each lane finds the points in its bounding box by
    bisection instead of scanning all M."""

    def __init__(self, flat: np.ndarray) -> None:
        self.order = np.argsort(flat[:, 0], kind="stable")
        self.xs = flat[self.order, 0]
        self.ys = flat[self.order, 1]

    def inside(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (into the unsorted points) of the points with lo <= (x, y) <= hi."""
        i = int(np.searchsorted(self.xs, lo[0], side="left"))
        j = int(np.searchsorted(self.xs, hi[0], side="right"))
        ys = self.ys[i:j]
        return self.order[i:j][(ys >= lo[1]) & (ys <= hi[1])]


def _project(points: np.ndarray, lane: _Lane, with_segment: bool = False):
    """Squared distance to a centre line and station of the nearest point.  [M, 2] -> ([M], [M])
    (and the nearest segment's index [M] with `with_segment`)."""
    rel = points[:, None, :] - lane.start[None]  # [M, S, 2]
    t = np.clip((rel * lane.delta[None]).sum(-1) / lane.length2[None], 0.0, 1.0)  # [M, S]
    off = rel - t[..., None] * lane.delta[None]
    d2 = (off * off).sum(-1)
    j = np.argmin(d2, axis=1)
    rows = np.arange(points.shape[0])
    station = lane.stations[j] + t[rows, j] * np.sqrt(lane.length2[j])
    if with_segment:
        return d2[rows, j], station, j
    return d2[rows, j], station


def polyline_station(line: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Station (arc length of the nearest point) of points along one polyline.  [P, 2], [..., 2] -> [...]."""
    lane = _lane_geometry(np.asarray(line, dtype=np.float64))
    flat = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.empty(flat.shape[0])
    for part in range(0, flat.shape[0], _POINT_CHUNK):
        out[part : part + _POINT_CHUNK] = _project(flat[part : part + _POINT_CHUNK], lane)[1]
    return out.reshape(np.shape(points)[:-1])
