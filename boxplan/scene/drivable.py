"""The drivable area of a Scenario, from what its map really has.

Maps describe the road surface in different ways, and a metric that asks "is the car on the road?"
needs all of them:

- explicit drivable polygons (`Scenario.drivable_areas`: Argoverse 2's `drivable_areas`, lane
  surfaces a reader already knows);
- the outline of the drivable area drawn as closed road lines: ScenarioNet's nuScenes and nuPlan
  converters write the boundary of the map's drivable-area layer as closed solid lines. The rings do
  not cross, so the surface is their even-odd fill: a ring inside an outer one is a hole (a block
  enclosed by roads, a roundabout's island), a ring inside that hole is road again;
- closed road edges with no lane inside (Waymo's kerbed medians and islands) are cut out;
- lane polygons, and driveways and other area features a vehicle may enter;
- lanes with a centre line only (lane connectors, Waymo's lanes): each gets a surface of its own
  width, taken from the lanes it joins (the mean width of their polygons), else from the distance
  to the boundary lines beside it (the median over its points, so a crossing line does not narrow
  it), else from the widths measured on the rest of the map;
- junctions: where several centre-line-only lanes cross each other (an intersection's connectors),
  the convex hull of their surfaces, as the junction area they span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numba import njit

from boxplan.scene.scenario import MapFeature, MapType, Scenario

RING_CLOSURE = 0.05
"""m: a road line whose ends are this close is a closed ring."""
MIN_RING_AREA = 1.0
"""m^2: smaller rings are drawing artefacts, not surfaces."""
DEFAULT_HALF_WIDTH = 1.75
"""m: half a lane's width where the map measures none (a 3.5 m lane)."""
HALF_WIDTH_RANGE = (1.2, 3.0)
"""m: half-widths measured outside this range are not a lane's own (a kerb across a junction, a
line two lanes away) and are clipped into it."""
BOUNDARY_REACH = 4.0
"""m: how far beside a centre line a boundary line is looked for."""
JUNCTION_CROSSING_ANGLE = np.deg2rad(20.0)
"""rad: centre lines meeting at less than this merge or split, they do not cross."""
JUNCTION_MAX_LANE_LENGTH = 80.0
"""m: longer lanes that cross are roads passing over each other, not a junction's connectors."""

AREA_TYPES = frozenset({MapType.DRIVEWAY})
"""Area features a vehicle may drive on (crosswalks and speed bumps lie on lanes already)."""


@dataclass(frozen=True)
class DrivableArea:
    """The drivable surface as outlines: drivable = union(polygons) - union(holes).

    polygons: outlines [Q, 2] (world frame, m), none with a hole; holes: outlines [Q, 2] of kerbed
    islands that are not drivable.
    """

    polygons: tuple[np.ndarray, ...]
    holes: tuple[np.ndarray, ...]


Box = tuple[np.ndarray, np.ndarray]
"""A box (lo [2], hi [2]) in the world frame, m."""


def drivable_area(scenario: Scenario, within: Box | None = None) -> DrivableArea:
    """The drivable area of `scenario`'s map (see the module doc).

    within: a box; only the outlines that reach into it are built and returned, so that inside the
    box the area is exactly the whole map's (outside it, it is not). A metric that asks about a
    run's surroundings pays for those, not for the whole map."""
    features = scenario.map_features
    near = _Near(within)
    lanes = [f for f in features if f.type == MapType.LANE and f.polyline.shape[0] >= 1]
    outline = [r for f in features if f.type == MapType.ROAD_LINE for r in [_ring(f.polyline)] if r is not None and near(r)]
    kerbs = [r for f in features if f.type == MapType.ROAD_EDGE for r in [_ring(f.polyline)] if r is not None and near(r)]
    polygons = [p for p in scenario.drivable_areas if near(p)] + _even_odd(outline)
    polygons += [f.polygon for f in lanes if f.polygon is not None and near(f.polygon)]
    polygons += [f.polygon for f in features if f.type in AREA_TYPES and f.polygon is not None and near(f.polygon)]
    surfaces = _LaneSurfaces(features)
    wanted = [i for i in surfaces.bare if near(lanes[i].polyline, MAX_HALF_WIDTH)]
    polygons += [s for s in surfaces.many(wanted) if s is not None and near(s)]
    polygons += junction_areas(lanes, surfaces, near)
    return DrivableArea(tuple(polygons), tuple(_islands(kerbs, lanes)))


MAX_HALF_WIDTH = max(HALF_WIDTH_RANGE[1], DEFAULT_HALF_WIDTH)
"""m: the widest a centre-line-only lane's surface reaches beside its centre line."""


class _Near:
    """Whether an outline [P, 2], widened by `margin` m, can reach into the box (always, without one)."""

    def __init__(self, box: Box | None) -> None:
        self.box = box

    def __call__(self, points: np.ndarray, margin: float = 0.0) -> bool:
        if self.box is None:
            return True
        lo, hi = self.box
        xy = points[:, :2]
        return bool(np.all(xy.min(axis=0) - margin <= hi) and np.all(xy.max(axis=0) + margin >= lo))


def lane_surfaces(features: tuple[MapFeature, ...] | list[MapFeature]) -> list[np.ndarray | None]:
    """One surface outline [Q, 2] per LANE feature without a polygon (None for lanes with one),
    in the order of the lanes among `features`."""
    surfaces = _LaneSurfaces(features)
    built = dict(zip(surfaces.bare, surfaces.many(surfaces.bare)))
    return [built.get(i) for i in range(len(surfaces.lanes))]


class _LaneSurfaces:
    """The surfaces of a map's centre-line-only lanes, each built when first asked for: a lane takes
    the mean half-width of the lane polygons it joins, else the widths measured to the boundary lines
    beside it, else (a side with none in reach) the median of every width the map has."""

    def __init__(self, features: tuple[MapFeature, ...] | list[MapFeature]) -> None:
        self.features = features
        self.lanes = [f for f in features if f.type == MapType.LANE and f.polyline.shape[0] >= 1]
        self.own = {f.id: _polygon_half_width(f) for f in self.lanes if f.polygon is not None}
        self.bare = [i for i, f in enumerate(self.lanes) if f.polygon is None]
        self._segments: np.ndarray | None = None
        self._measured: dict[int, tuple[float | None, float | None]] = {}
        self._fallback: float | None = None
        self._built: dict[int, np.ndarray | None] = {}

    def _joined(self, i: int) -> list[float]:
        f = self.lanes[i]
        return [self.own[j] for j in (*f.entry_lanes, *f.exit_lanes) if j in self.own]

    def _measure(self, indices: list[int]) -> None:
        todo = [i for i in indices if i not in self._measured]
        if not todo:
            return
        if self._segments is None:
            self._segments = _boundary_segments(self.features)
        widths = _boundary_half_widths([self.lanes[i].polyline for i in todo], self._segments)
        self._measured.update(zip(todo, widths))

    def fallback(self) -> float:
        """The median half-width over the lane polygons and every measured side of the whole map."""
        if self._fallback is None:
            self._measure(self.bare)
            known = list(self.own.values()) + [w for i in self.bare for w in self._measured[i] if w is not None]
            self._fallback = float(np.median(known)) if known else DEFAULT_HALF_WIDTH
        return self._fallback

    def many(self, indices: list[int]) -> list[np.ndarray | None]:
        """The surfaces [Q, 2] (None where a lane's outline is degenerate) of lanes `indices`, the
        widths of those that join no lane polygon measured in one pass."""
        self._measure([i for i in indices if i not in self._built and not self._joined(i)])
        return [self.surface(i) for i in indices]

    def surface(self, i: int) -> np.ndarray | None:
        if i not in self._built:
            joined = self._joined(i)
            if joined:
                left = right = float(np.mean(joined))
            else:
                self._measure([i])
                left, right = (self.fallback() if w is None else w for w in self._measured[i])
            self._built[i] = _offset_surface(self.lanes[i].polyline, left, right)
        return self._built[i]


def junction_areas(lanes: list[MapFeature], surfaces: _LaneSurfaces, near: _Near = _Near(None)) -> list[np.ndarray]:
    """Convex hulls [Q, 2] of the groups of centre-line-only lanes that cross each other; with a box
    in `near`, those that can reach into it (a group's hull lies within its lanes' widened extent)."""
    candidates = [
        i for i in surfaces.bare
        if lanes[i].polyline.shape[0] >= 2 and _length(lanes[i].polyline) <= JUNCTION_MAX_LANE_LENGTH
    ]  # fmt: skip
    # a lane whose surface is degenerate takes no part; for the whole map that is known up front
    short = candidates if near.box is not None else [i for i, o in zip(candidates, surfaces.many(candidates)) if o is not None]
    groups = [
        members for members in _crossing_groups([lanes[i] for i in short], near)
        if near(np.concatenate([lanes[short[k]].polyline[:, :2] for k in members]), MAX_HALF_WIDTH)
    ]  # fmt: skip
    wanted = sorted({short[k] for g in groups for k in g})
    built = dict(zip(wanted, surfaces.many(wanted)))
    if any(o is None for o in built.values()):  # such a lane would have split its group: group the whole map
        return [h for h in junction_areas(lanes, surfaces) if near(h)]
    hulls = []
    for members in groups:
        hull = shapely.convex_hull(shapely.multipoints(np.concatenate([built[short[k]] for k in members])))
        if hull.geom_type == "Polygon":
            hulls.append(np.asarray(hull.exterior.coords)[:, :2])
    return hulls


def _crossing_groups(lanes: list[MapFeature], near: _Near = _Near(None)) -> list[list[int]]:
    """The groups (indices into `lanes`, ascending) of two or more centre lines joined by crossings
    at JUNCTION_CROSSING_ANGLE or more; with a box in `near`, the groups that may reach into it
    (the crossing angles are measured only within the lanes that cross anything near it)."""
    if len(lanes) < 2:
        return []
    lines = np.array([shapely.LineString(p) for p in dedup_lines([f.polyline[:, :2] for f in lanes])], dtype=object)
    pairs = shapely.STRtree(lines).query(lines, predicate="crosses")
    pairs = pairs[:, pairs[0] < pairs[1]]
    if near.box is not None:  # a group lies within a component of all the crossings, whatever their angle
        touching = [c for c in _components(len(lanes), pairs) if near(np.concatenate([lanes[k].polyline[:, :2] for k in c]), MAX_HALF_WIDTH)]
        inside = np.zeros(len(lanes), dtype=bool)
        inside[[k for c in touching for k in c]] = True
        pairs = pairs[:, inside[pairs[0]]]
    steep = [_crossing_angle(lines[a], lines[b]) >= JUNCTION_CROSSING_ANGLE for a, b in pairs.T]
    return [g for g in _components(len(lanes), pairs[:, np.array(steep, dtype=bool)]) if len(g) >= 2]


def _components(count: int, pairs: np.ndarray) -> list[list[int]]:
    """The connected components (ascending indices) of `count` nodes joined by `pairs` [2, E]."""
    parent = list(range(count))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for a, b in pairs.T:
        parent[root(a)] = root(b)
    groups: dict[int, list[int]] = {}
    for k in range(count):
        groups.setdefault(root(k), []).append(k)
    return list(groups.values())


# ----------------------------------------------------------------------------- rings
def _ring(line: np.ndarray) -> np.ndarray | None:
    """The line [P, 2] as a closed ring, or None when it is open or encloses (almost) nothing."""
    if line.shape[0] < 4 or np.hypot(*(line[0, :2] - line[-1, :2])) > RING_CLOSURE:
        return None
    polygon = shapely.Polygon(line[:, :2])
    return line[:, :2] if abs(polygon.area) >= MIN_RING_AREA else None


def _even_odd(rings: list[np.ndarray]) -> list[np.ndarray]:
    """Non-crossing rings -> hole-free outlines of their even-odd fill (a ring inside an odd number
    of others bounds a hole, inside an even number road again)."""
    if not rings:
        return []
    area = shapely.Polygon()
    for ring in rings:
        area = shapely.symmetric_difference(area, shapely.make_valid(shapely.Polygon(ring)))
    return [np.asarray(p.exterior.coords)[:, :2] for p in _hole_free(area)]


def _hole_free(geom: shapely.Geometry) -> list[shapely.Polygon]:
    """Polygons without holes whose union is `geom`: a polygon with a hole is cut in two along the
    vertical line through the hole's centre, until no piece has one."""
    out, todo = [], [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and not g.is_empty]
    while todo:
        polygon = todo.pop()
        if not polygon.interiors:
            out.append(polygon)
            continue
        x = shapely.Polygon(polygon.interiors[0]).centroid.x
        _, y0, _, y1 = polygon.bounds
        halves = shapely.box(polygon.bounds[0] - 1, y0 - 1, x, y1 + 1), shapely.box(x, y0 - 1, polygon.bounds[2] + 1, y1 + 1)
        for half in halves:
            piece = shapely.intersection(polygon, half)
            todo += [g for g in getattr(piece, "geoms", [piece]) if g.geom_type == "Polygon" and g.area > 1e-9]
    return out


def _islands(rings: list[np.ndarray], lanes: list[MapFeature]) -> list[np.ndarray]:
    """The closed road-edge rings with no lane centre line point inside: kerbed islands."""
    if not rings or not lanes:
        return rings
    points = np.concatenate([f.polyline[:, :2] for f in lanes])
    return [r for r in rings if not shapely.contains_xy(shapely.Polygon(r), points[:, 0], points[:, 1]).any()]


# ----------------------------------------------------------------------------- lane widths
def _polygon_half_width(lane: MapFeature) -> float:
    """Half a lane polygon's mean width (area / centre-line length / 2), clipped to HALF_WIDTH_RANGE."""
    area = shapely.make_valid(shapely.Polygon(lane.polygon)).area
    length = max(_length(lane.polyline), 1e-6)
    return float(np.clip(area / length / 2.0, *HALF_WIDTH_RANGE))


def _boundary_segments(features) -> np.ndarray:
    """[S, 2, 2] every segment (start, end) of the map's boundary lines (road edges, road lines, lane
    boundaries), repeated points dropped."""
    kinds = (MapType.ROAD_EDGE, MapType.ROAD_LINE, MapType.LANE_BOUNDARY)
    lines = [ln for ln in dedup_lines([f.polyline[:, :2] for f in features if f.type in kinds and f.polyline.shape[0] >= 2])
             if ln.shape[0] >= 2]
    if not lines:
        return np.zeros((0, 2, 2))
    points = np.concatenate(lines)
    last = np.cumsum([ln.shape[0] for ln in lines]) - 1  # a line's last point starts no segment
    start = np.delete(np.arange(points.shape[0] - 1), last[:-1])
    return np.stack([points[start], points[start + 1]], axis=1)


RAY_TOLERANCE = 1e-9
"""Share of a segment or ray: a crossing this close beyond an end still counts (where a ray passes
through the vertex two segments share, rounding must not let it slip between them)."""


def _ray_hits(origins: np.ndarray, ends: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """[R] distance from each ray's origin to its nearest crossing with any segment (inf: none).

    origins, ends: [R, 2] the rays' ends; segments: [S, 2, 2]. Every ray-segment pair whose boxes
    overlap is solved exactly as two line segments (a ray lying along a segment meets it at the
    overlap's nearest point); the pairs are found through a grid of BOUNDARY_REACH cells that both
    boxes cover (`_ray_hits_grid`)."""
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    ends = np.ascontiguousarray(ends, dtype=np.float64)
    segments = np.ascontiguousarray(segments, dtype=np.float64)
    if origins.shape[0] == 0 or segments.shape[0] == 0:
        return np.full(origins.shape[0], np.inf)
    return _ray_hits_grid(origins, ends, segments, BOUNDARY_REACH, RAY_TOLERANCE)


@njit(cache=True)
def _ray_hits_grid(origins, ends, segments, cell, tolerance):  # noqa: ANN001, ANN202
    """`_ray_hits` for R >= 1 rays and S >= 1 segments: the segments' boxes binned into grid cells of
    side `cell` (one key per covered cell, sorted), each ray's box looked up cell by cell, every pair
    whose boxes overlap (closed intervals) solved. A pair met in several cells is solved again alike,
    and the nearest crossing does not depend on the order, so this is every overlapping pair's answer.

    No fastmath: each pair's arithmetic is IEEE float64 in numpy's order (the distances do not depend
    on how the loop was compiled)."""
    r_count, s_count = origins.shape[0], segments.shape[0]
    nearest = np.full(r_count, np.inf)
    s_lo, s_hi = np.empty((s_count, 2)), np.empty((s_count, 2))
    for j in range(s_count):
        for k in range(2):
            s_lo[j, k] = min(segments[j, 0, k], segments[j, 1, k])
            s_hi[j, k] = max(segments[j, 0, k], segments[j, 1, k])
    ox, oy = s_lo[:, 0].min(), s_lo[:, 1].min()
    for i in range(r_count):
        ox, oy = min(ox, origins[i, 0], ends[i, 0]), min(oy, origins[i, 1], ends[i, 1])
    first = np.empty((s_count, 2), dtype=np.int64)
    span = np.empty((s_count, 2), dtype=np.int64)
    total = 0
    for j in range(s_count):
        first[j, 0], first[j, 1] = int(np.floor((s_lo[j, 0] - ox) / cell)), int(np.floor((s_lo[j, 1] - oy) / cell))
        span[j, 0] = int(np.floor((s_hi[j, 0] - ox) / cell)) - first[j, 0] + 1
        span[j, 1] = int(np.floor((s_hi[j, 1] - oy) / cell)) - first[j, 1] + 1
        total += span[j, 0] * span[j, 1]
    keys = np.empty(total, dtype=np.int64)
    owner = np.empty(total, dtype=np.int64)
    n = 0
    for j in range(s_count):
        for a in range(span[j, 0]):
            for b in range(span[j, 1]):
                keys[n] = (first[j, 0] + a) * (1 << 31) + first[j, 1] + b
                owner[n] = j
                n += 1
    order = np.argsort(keys)
    keys, owner = keys[order], owner[order]
    lo, hi = -tolerance, 1.0 + tolerance
    for i in range(r_count):
        px, py = origins[i, 0], origins[i, 1]
        r0, r1 = ends[i, 0] - px, ends[i, 1] - py
        lx, ly = min(px, ends[i, 0]), min(py, ends[i, 1])
        hx, hy = max(px, ends[i, 0]), max(py, ends[i, 1])
        cx0, cy0 = int(np.floor((lx - ox) / cell)), int(np.floor((ly - oy) / cell))
        cx1, cy1 = int(np.floor((hx - ox) / cell)), int(np.floor((hy - oy) / cell))
        length2 = max(r0 * r0 + r1 * r1, 1e-300)
        r_norm = np.hypot(r0, r1)
        for cx in range(cx0, cx1 + 1):
            for cy in range(cy0, cy1 + 1):
                key = cx * (1 << 31) + cy
                m = np.searchsorted(keys, key)
                while m < total and keys[m] == key:
                    j = owner[m]
                    m += 1
                    if not (lx <= s_hi[j, 0] and ly <= s_hi[j, 1] and s_lo[j, 0] <= hx and s_lo[j, 1] <= hy):
                        continue
                    ax, ay = segments[j, 0, 0], segments[j, 0, 1]
                    s0, s1 = segments[j, 1, 0] - ax, segments[j, 1, 1] - ay
                    q0, q1 = ax - px, ay - py
                    denom = r0 * s1 - r1 * s0
                    across = q0 * r1 - q1 * r0  # q x r: 0 where a lies on the ray's line
                    scale = r_norm * np.hypot(s0, s1)
                    parallel = abs(denom) <= 1e-12 * scale
                    safe = 1.0 if parallel else denom
                    t = (q0 * s1 - q1 * s0) / safe  # along the ray, 0 .. 1
                    u = across / safe  # along the segment, 0 .. 1
                    hit = (not parallel) and t >= lo and t <= hi and u >= lo and u <= hi
                    # collinear: the segment's ends projected onto the ray, overlap clipped to the ray
                    ta = (q0 * r0 + q1 * r1) / length2
                    tb = ((q0 + s0) * r0 + (q1 + s1) * r1) / length2
                    start, stop = max(min(ta, tb), 0.0), min(max(ta, tb), 1.0)
                    on_line = parallel and abs(across) <= 1e-12 * scale and start <= stop + tolerance
                    if not (hit or on_line):
                        continue
                    t = start if on_line else min(max(t, 0.0), 1.0)
                    d = np.hypot(t * r0, t * r1)
                    if d < nearest[i]:
                        nearest[i] = d
    return nearest


def _boundary_half_widths(lines: list[np.ndarray], segments: np.ndarray) -> list[tuple[float | None, float | None]]:
    """Per centre line [P, 2]: the median distance to the nearest boundary segment on its left and on
    its right, within BOUNDARY_REACH (None for a side with no boundary in reach), clipped. All lines'
    rays are cast in one pass (`_ray_hits`)."""
    points = dedup_lines([line[:, :2] for line in lines])
    usable = [k for k, pts in enumerate(points) if pts.shape[0] >= 2]
    out: list[tuple[float | None, float | None]] = [(None, None)] * len(lines)
    if not usable or segments.shape[0] == 0:
        return out
    pts = np.concatenate([points[k] for k in usable])
    bounds = np.cumsum([0] + [points[k].shape[0] for k in usable])
    normal = _normals_of_lines(pts, bounds)
    # both sides' rays in one pass (one grid of the segments); a ray's answer is its own either way
    ends = np.concatenate([pts + side * BOUNDARY_REACH * normal for side in (1.0, -1.0)])
    hits = _ray_hits(np.concatenate([pts, pts]), ends, segments)
    sides = [hits[: len(pts)], hits[len(pts) :]]
    widths = [_side_widths(nearest, bounds) for nearest in sides]
    for j, k in enumerate(usable):
        out[k] = (widths[0][j], widths[1][j])
    return out


def _side_width(nearest: np.ndarray) -> float | None:
    """The clipped median of one side's crossing distances [P] (inf: none), or None where fewer than
    half of the line's points see a boundary (a side counts as bounded where most of the lane has one)."""
    found = nearest[np.isfinite(nearest) & (nearest > 0.1)]
    return float(np.clip(np.median(found), *HALF_WIDTH_RANGE)) if found.size >= 0.5 * nearest.shape[0] else None


def _side_widths(nearest: np.ndarray, bounds: np.ndarray) -> list[float | None]:
    """`_side_width` of every line at once: nearest [P] the crossing distances of all lines' points,
    line j's at bounds[j]:bounds[j + 1]. The median of each line's found distances is taken as
    np.median takes it (the middle one, or the mean of the middle two), so the widths are the same."""
    counts = np.diff(bounds)
    line = np.repeat(np.arange(counts.shape[0]), counts)
    found = np.isfinite(nearest) & (nearest > 0.1)
    values, owner = nearest[found], line[found]
    order = np.lexsort((values, owner))  # by line, then by distance
    values = values[order]
    n = np.bincount(owner, minlength=counts.shape[0])
    first = np.cumsum(n) - n
    out: list[float | None] = []
    for j in range(counts.shape[0]):
        if n[j] == 0 or not n[j] >= 0.5 * counts[j]:
            out.append(None)
            continue
        mid = first[j] + n[j] // 2
        median = values[mid] if n[j] % 2 else np.mean(values[mid - 1 : mid + 1])
        out.append(float(np.clip(median, *HALF_WIDTH_RANGE)))
    return out


def _offset_surface(line: np.ndarray, left: float, right: float) -> np.ndarray | None:
    """The centre line [P, 2] widened by `left` m on its left and `right` m on its right, as an outline."""
    pts = dedup_points(line[:, :2])
    if pts.shape[0] < 2:
        circle = shapely.Point(pts[0]).buffer(max(left, right))
        return np.asarray(circle.exterior.coords)[:, :2]
    centre = shapely.LineString(pts)
    if abs(left - right) < 1e-9:
        surface = centre.buffer(left, cap_style="flat")
    else:
        normal = _normals(pts)
        outline = np.vstack([pts + left * normal, (pts - right * normal)[::-1]])
        surface = shapely.make_valid(shapely.Polygon(outline))
    parts = [g for g in getattr(surface, "geoms", [surface]) if g.geom_type == "Polygon" and not g.is_empty]
    if not parts:
        return None
    return np.asarray(max(parts, key=lambda g: g.area).exterior.coords)[:, :2]


def _normals(pts: np.ndarray) -> np.ndarray:
    """Unit left normals [P, 2] of a polyline [P, 2] (central differences, one-sided at the ends)."""
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return np.column_stack([-tangent[:, 1], tangent[:, 0]])


def _normals_of_lines(points: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """`_normals` of several polylines at once: points [P, 2] of the lines one after another, line j's
    at bounds[j]:bounds[j + 1], each of 2 or more points; the same arithmetic as np.gradient's
    (central differences / 2, one-sided at a line's ends)."""
    tangent = np.empty_like(points)
    tangent[1:-1] = (points[2:] - points[:-2]) / 2.0
    first, last = bounds[:-1], bounds[1:] - 1
    tangent[first] = points[first + 1] - points[first]
    tangent[last] = points[last] - points[last - 1]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return np.column_stack([-tangent[:, 1], tangent[:, 0]])


def _crossing_angle(a: shapely.LineString, b: shapely.LineString) -> float:
    """The angle (rad, in [0, pi/2]) between two lines' directions where they cross."""
    where = shapely.intersection(a, b)
    point = shapely.get_coordinates(where)[0]
    angles = []
    for line in (a, b):
        s = line.project(shapely.Point(point))
        p0 = np.asarray(line.interpolate(max(s - 0.5, 0.0)).coords[0])
        p1 = np.asarray(line.interpolate(min(s + 0.5, line.length)).coords[0])
        angles.append(np.arctan2(p1[1] - p0[1], p1[0] - p0[0]))
    diff = abs((angles[0] - angles[1] + np.pi) % (2 * np.pi) - np.pi)
    return float(min(diff, np.pi - diff))


def _length(line: np.ndarray) -> float:
    return float(np.hypot(*np.diff(line[:, :2], axis=0).T).sum()) if line.shape[0] > 1 else 0.0


def dedup_lines(lines: list[np.ndarray]) -> list[np.ndarray]:
    """`dedup_points` of every polyline [P_i, F] (P_i >= 1) in one pass."""
    if not lines:
        return []
    counts = np.array([line.shape[0] for line in lines])
    flat = np.concatenate(lines)
    keep = np.concatenate(([True], np.any(np.abs(np.diff(flat, axis=0)) > 1e-9, axis=1)))
    keep[np.cumsum(counts)[:-1]] = True  # each line's first point
    kept = np.add.reduceat(keep.astype(np.int64), np.cumsum(counts) - counts)
    return np.split(flat[keep], np.cumsum(kept)[:-1])


def dedup_points(line: np.ndarray) -> np.ndarray:
    """The polyline [P, F] without consecutive repeated points."""
    keep = np.concatenate(([True], np.any(np.abs(np.diff(line, axis=0)) > 1e-9, axis=1)))
    return line[keep]
