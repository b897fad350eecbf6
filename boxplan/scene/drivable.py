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
    lines = np.array([shapely.LineString(dedup_points(f.polyline[:, :2])) for f in lanes], dtype=object)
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
    lines = [dedup_points(f.polyline[:, :2]) for f in features if f.type in kinds and f.polyline.shape[0] >= 2]
    segments = [np.stack([ln[:-1], ln[1:]], axis=1) for ln in lines if ln.shape[0] >= 2]
    return np.concatenate(segments) if segments else np.zeros((0, 2, 2))


RAY_TOLERANCE = 1e-9
"""Share of a segment or ray: a crossing this close beyond an end still counts (where a ray passes
through the vertex two segments share, rounding must not let it slip between them)."""


def _ray_hits(origins: np.ndarray, ends: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """[R] distance from each ray's origin to its nearest crossing with any segment (inf: none).

    origins, ends: [R, 2] the rays' ends; segments: [S, 2, 2]. Candidate pairs come from an R-tree of
    grid cells both boxes cover (`_box_pairs`); each pair is then solved exactly as two line segments
    (a ray lying along a segment meets it at the overlap's nearest point)."""
    nearest = np.full(origins.shape[0], np.inf)
    if origins.shape[0] == 0 or segments.shape[0] == 0:
        return nearest
    ray, seg = _box_pairs(
        np.minimum(origins, ends), np.maximum(origins, ends), segments.min(axis=1), segments.max(axis=1), BOUNDARY_REACH
    )
    if ray.size == 0:
        return nearest
    p, r = origins[ray], ends[ray] - origins[ray]
    a, s = segments[seg, 0], segments[seg, 1] - segments[seg, 0]
    q = a - p
    denom = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    across = q[:, 0] * r[:, 1] - q[:, 1] * r[:, 0]  # q x r: 0 where a lies on the ray's line
    scale = np.hypot(r[:, 0], r[:, 1]) * np.hypot(s[:, 0], s[:, 1])
    parallel = np.abs(denom) <= 1e-12 * scale
    safe = np.where(parallel, 1.0, denom)
    t = (q[:, 0] * s[:, 1] - q[:, 1] * s[:, 0]) / safe  # along the ray, 0 .. 1
    u = across / safe  # along the segment, 0 .. 1
    lo, hi = -RAY_TOLERANCE, 1.0 + RAY_TOLERANCE
    hit = ~parallel & (t >= lo) & (t <= hi) & (u >= lo) & (u <= hi)
    # collinear: the segment's ends projected onto the ray, overlap clipped to the ray
    length2 = np.maximum((r * r).sum(1), 1e-300)
    ta, tb = (q * r).sum(1) / length2, ((q + s) * r).sum(1) / length2
    first, last = np.maximum(np.minimum(ta, tb), 0.0), np.minimum(np.maximum(ta, tb), 1.0)
    on_line = parallel & (np.abs(across) <= 1e-12 * scale) & (first <= last + RAY_TOLERANCE)
    t = np.where(on_line, first, np.clip(t, 0.0, 1.0))
    keep = hit | on_line
    crossing = t[keep, None] * r[keep]
    np.minimum.at(nearest, ray[keep], np.hypot(crossing[:, 0], crossing[:, 1]))
    return nearest


def _box_cells(lo: np.ndarray, hi: np.ndarray, cell: float, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(box index, cell key) [C] for every grid cell of side `cell` that each box [lo, hi] ([M, 2]) touches."""
    first = np.floor((lo - origin) / cell).astype(np.int64)
    span = np.floor((hi - origin) / cell).astype(np.int64) - first + 1  # [M, 2] cells along x and y
    count = span[:, 0] * span[:, 1]
    box = np.repeat(np.arange(lo.shape[0]), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)  # the cell's rank in its box
    cx, cy = first[box, 0] + k % span[box, 0], first[box, 1] + k // span[box, 0]
    return box, cx * (1 << 31) + cy


def _box_pairs(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b) of boxes [lo, hi] ([A, 2] and [B, 2]) that share a grid cell and overlap
    (every overlapping pair is among them)."""
    origin = np.minimum(lo_a.min(axis=0), lo_b.min(axis=0))
    a, key_a = _box_cells(lo_a, hi_a, cell, origin)
    b, key_b = _box_cells(lo_b, hi_b, cell, origin)
    order = np.argsort(key_b, kind="stable")
    key_b, b = key_b[order], b[order]
    left, right = np.searchsorted(key_b, key_a, "left"), np.searchsorted(key_b, key_a, "right")
    n = right - left
    pa = np.repeat(a, n)
    pb = b[np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + np.repeat(left, n)]
    overlap = np.all((lo_a[pa] <= hi_b[pb]) & (lo_b[pb] <= hi_a[pa]), axis=1)
    return pa[overlap], pb[overlap]


def _boundary_half_widths(lines: list[np.ndarray], segments: np.ndarray) -> list[tuple[float | None, float | None]]:
    """Per centre line [P, 2]: the median distance to the nearest boundary segment on its left and on
    its right, within BOUNDARY_REACH (None for a side with no boundary in reach), clipped. All lines'
    rays are cast in one pass (`_ray_hits`)."""
    points = [dedup_points(line[:, :2]) for line in lines]
    usable = [k for k, pts in enumerate(points) if pts.shape[0] >= 2]
    out: list[tuple[float | None, float | None]] = [(None, None)] * len(lines)
    if not usable or segments.shape[0] == 0:
        return out
    pts = np.concatenate([points[k] for k in usable])
    normal = np.concatenate([_normals(points[k]) for k in usable])
    bounds = np.cumsum([0] + [points[k].shape[0] for k in usable])
    sides = [_ray_hits(pts, pts + side * BOUNDARY_REACH * normal, segments) for side in (1.0, -1.0)]
    for j, k in enumerate(usable):
        out[k] = tuple(_side_width(nearest[bounds[j] : bounds[j + 1]]) for nearest in sides)  # type: ignore[assignment]
    return out


def _side_width(nearest: np.ndarray) -> float | None:
    """The clipped median of one side's crossing distances [P] (inf: none), or None where fewer than
    half of the line's points see a boundary (a side counts as bounded where most of the lane has one)."""
    found = nearest[np.isfinite(nearest) & (nearest > 0.1)]
    return float(np.clip(np.median(found), *HALF_WIDTH_RANGE)) if found.size >= 0.5 * nearest.shape[0] else None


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


def dedup_points(line: np.ndarray) -> np.ndarray:
    """The polyline [P, F] without consecutive repeated points."""
    keep = np.concatenate(([True], np.any(np.abs(np.diff(line, axis=0)) > 1e-9, axis=1)))
    return line[keep]
