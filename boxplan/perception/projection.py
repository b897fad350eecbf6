"""3D boxes in the ego frame -> the paper's 2D mosaic boxes (class, x_tl, y_tl, w, h).

This is how logs without images feed the model: every agent box goes through every camera of the rig
(pinhole), is clipped to the image, and is kept in the one camera where it shows largest; its box is
then mapped into that camera's mosaic cell (after the cell's rotation). Where two objects overlap
heavily in the mosaic the nearer one hides the farther one.

Per box and camera:
1. The box is clipped by the camera's near plane z = near. The clipped solid's vertices are the corners
   in front of the plane plus the points where the box's edges cross it, so a box straddling the camera
   keeps its true extent and a box wholly behind the camera shows nothing. Cameras are level, so the
   near plane is vertical and this is a 2D clip of the box's footprint (the clipped solid is a prism).
2. The image box is the bounding rectangle of the clipped solid's projection, intersected with the image
   [0, W] x [0, H]. (The exact region is the projected hull intersected with the image; its bounding box
   can be smaller when the hull cuts an image corner diagonally. The approximation only ever grows a box.)
3. Area is compared in mosaic pixels, so cameras of different resolution compete fairly.

A cheap sphere-against-frustum test first drops the (camera, box) pairs that cannot be seen, so the
clipping runs on about 1.6 pairs per box instead of eight.

The cameras ride on the ego: boxes at a history step must be in the ego frame *of that step*, with z the
box centre's height above the ground (see `rig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.checks import float_field
from boxplan.perception.classes import NO_CLASS, agent_type_to_class
from boxplan.perception.mosaic import Mosaic, default_mosaic

BOX_FIELDS = ("x", "y", "z", "yaw", "length", "width", "height", "agent_type")
FEATURE_FIELDS = ("class", "x_tl", "y_tl", "w", "h")

# Footprint corners in polygon order, in +-1 half-extents (x forward, y left).
_FOOT_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


@dataclass(frozen=True)
class ProjectionConfig:
    """How boxes become visible.

    near: near-plane distance, m.
    min_size_px: a box narrower or shorter than this in the mosaic is not visible.
    occlusion_iou: two visible boxes with mosaic IoU above this -> the farther one is hidden.
    occlusion_cover: a nearer box covering at least this fraction of a farther box's mosaic area hides
        it too (IoU alone misses a small object wholly behind a big one: a car 10 m behind another car
        of the same size has IoU about 0.4 with it yet cannot be seen); None turns the rule off.
    """

    near: float = 0.1
    min_size_px: float = 2.0
    occlusion_iou: float = 0.6
    occlusion_cover: float | None = 0.9

    def __post_init__(self) -> None:
        float_field(self, "near", above=0.0)
        float_field(self, "min_size_px", low=0.0)
        float_field(self, "occlusion_iou", above=0.0, high=1.0)
        if self.occlusion_cover is not None:
            float_field(self, "occlusion_cover", above=0.0, high=1.0)
        if self.near <= 0:
            raise ValueError(f"ProjectionConfig.near must be > 0, got {self.near}")
        if not 0.0 < self.occlusion_iou <= 1.0:
            raise ValueError(f"ProjectionConfig.occlusion_iou must be in (0, 1], got {self.occlusion_iou}")
        if self.occlusion_cover is not None and not 0.0 < self.occlusion_cover <= 1.0:
            raise ValueError(f"ProjectionConfig.occlusion_cover must be in (0, 1] or None, got {self.occlusion_cover}")


@dataclass(frozen=True)
class Projection:
    """Projected boxes, shapes as the input's leading dims [...].

    features: [..., 5] float32 (class, x_tl, y_tl, w, h) in mosaic pixels; zeros where not visible.
    visible:  [...] bool.
    camera:   [...] int64 rig camera index the box was taken from, -1 where not visible.
    distance: [...] float32 distance from that camera to the box centre, m; NaN where not visible.
    occluded: [...] bool, true where the box was seen but hidden by a nearer one.
    second_features: [..., 5] float32, the box in the camera where it shows second largest (an object
        in the overlap of two cameras appears in both cells of the mosaic); zeros where none.
    second_visible: [...] bool, true where that second view is at least min_size_px (and the main view
        is visible).
    """

    features: np.ndarray
    visible: np.ndarray
    camera: np.ndarray
    distance: np.ndarray
    occluded: np.ndarray
    second_features: np.ndarray
    second_visible: np.ndarray


def project_boxes(
    boxes: np.ndarray,
    valid: np.ndarray,
    mosaic: Mosaic | None = None,
    config: ProjectionConfig | None = None,
    object_axis: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame 3D boxes into the mosaic; see `project_boxes_detailed`.

    Returns (features [..., 5] float32 (class, x_tl, y_tl, w, h) in mosaic pixels, visible [...] bool).
    """
    p = project_boxes_detailed(boxes, valid, mosaic, config, object_axis)
    return p.features, p.visible


def project_boxes_detailed(
    boxes: np.ndarray,
    valid: np.ndarray,
    mosaic: Mosaic | None = None,
    config: ProjectionConfig | None = None,
    object_axis: int = 0,
) -> Projection:
    """Project ego-frame 3D boxes through the rig into the mosaic.

    boxes: [..., 8] float (x, y, z, yaw, length, width, height, agent_type) in the ego frame (z: centre
        height above ground), e.g. [N, T, 8] for N agents over T steps; arbitrary where not valid.
    valid: [...] bool.
    mosaic: the rig and its mosaic (default: `default_mosaic()`).
    object_axis: the axis of `valid` along which objects compete for occlusion; the other axes index
        independent frames (for [N, T] agents x steps, 0: agents occlude each other within a step).
    Agent types without a detector class (UNKNOWN, STATIC_OBJECT) are never visible.
    """
    mosaic = mosaic or default_mosaic()
    config = config or ProjectionConfig()
    boxes, valid = _check_inputs(boxes, valid)
    lead = valid.shape
    # Frames x objects layout for the occlusion step.
    if valid.ndim == 0:
        v2, b2 = valid.reshape(1, 1), boxes.reshape(1, 1, 8)
    else:
        if not -valid.ndim <= object_axis < valid.ndim:
            raise ValueError(f"project_boxes: object_axis {object_axis} is out of range for valid of shape {list(lead)}")
        axis = object_axis % valid.ndim
        n_frames = int(np.prod([d for i, d in enumerate(lead) if i != axis]))
        v2 = np.moveaxis(valid, axis, -1).reshape(n_frames, lead[axis])
        b2 = np.moveaxis(boxes, axis, -2).reshape(n_frames, lead[axis], 8)
    n_frames, n_obj = v2.shape

    flat_valid = v2.reshape(-1)
    sel = np.flatnonzero(flat_valid)
    sel_boxes = b2.reshape(-1, 8)[sel]
    cls = agent_type_to_class(sel_boxes[:, 7])
    keep = cls != NO_CLASS
    sel, sel_boxes, cls = sel[keep], sel_boxes[keep], cls[keep]

    rect, cam, dist, rect2, cam2, _ = _best_camera_rects(sel_boxes, mosaic, config)
    w, h = rect[:, 2] - rect[:, 0], rect[:, 3] - rect[:, 1]
    seen = (cam >= 0) & (w >= config.min_size_px) & (h >= config.min_size_px)
    w2, h2 = rect2[:, 2] - rect2[:, 0], rect2[:, 3] - rect2[:, 1]
    seen2 = seen & (cam2 >= 0) & (w2 >= config.min_size_px) & (h2 >= config.min_size_px)

    # Scatter back to [frames * objects] and resolve occlusion per frame.
    m = n_frames * n_obj
    rect_all = np.zeros((m, 4))
    cam_all = np.full(m, -1, dtype=np.int64)
    dist_all = np.full(m, np.nan)
    seen_all = np.zeros(m, dtype=bool)
    cls_all = np.zeros(m, dtype=np.int64)
    rect_all[sel], cam_all[sel], dist_all[sel], seen_all[sel], cls_all[sel] = rect, cam, dist, seen, cls
    frame = np.arange(m) // max(n_obj, 1)
    group = frame * len(mosaic.rig.cameras) + cam_all
    hidden = _occluded(rect_all, dist_all, seen_all, group, config.occlusion_iou, config.occlusion_cover)
    visible = seen_all & ~hidden

    feats = np.zeros((m, 5), dtype=np.float32)
    feats[:, 0] = cls_all
    feats[:, 1:3] = rect_all[:, :2]
    feats[:, 3:5] = rect_all[:, 2:] - rect_all[:, :2]
    feats[~visible] = 0.0
    cam_all[~visible] = -1
    dist_all[~visible] = np.nan
    # The other view of a box in two cameras' overlap: shown where the main view is (its occlusion is
    # the main view's), so a detector on the mosaic can find the object in both cells.
    feats2 = np.zeros((m, 5), dtype=np.float32)
    vis2 = np.zeros(m, dtype=bool)
    vis2[sel] = seen2
    vis2 &= visible
    feats2[sel, 0] = cls
    feats2[sel, 1:3] = rect2[:, :2]
    feats2[sel, 3:5] = rect2[:, 2:] - rect2[:, :2]
    feats2[~vis2] = 0.0

    def back(a: np.ndarray, tail: tuple[int, ...] = ()) -> np.ndarray:
        if valid.ndim == 0:
            return a.reshape(tail)
        moved = list(lead)
        moved.append(moved.pop(axis))
        return np.moveaxis(a.reshape(*moved, *tail), valid.ndim - 1, axis)

    return Projection(
        features=back(feats, (5,)),
        visible=back(visible),
        camera=back(cam_all),
        distance=back(dist_all.astype(np.float32)),
        occluded=back(seen_all & hidden),
        second_features=back(feats2, (5,)),
        second_visible=back(vis2),
    )


def _check_inputs(boxes: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.asarray(boxes)
    valid = np.asarray(valid)
    if boxes.ndim < 1 or boxes.shape[-1] != 8 or boxes.dtype.kind not in "fiu":
        raise ValueError(f"project_boxes: boxes must be a [..., 8] float array {BOX_FIELDS}, got {boxes.shape} {boxes.dtype}")
    if valid.dtype != np.bool_ or valid.shape != boxes.shape[:-1]:
        raise ValueError(f"project_boxes: valid must be a bool array of shape {list(boxes.shape[:-1])}, got {list(valid.shape)} {valid.dtype}")
    b = boxes[valid]
    if not np.all(np.isfinite(b)):
        raise ValueError("project_boxes: boxes must be finite where valid")
    if np.any(b[:, 4:7] <= 0):
        raise ValueError("project_boxes: boxes' length, width and height must be > 0 where valid")
    return boxes.astype(np.float64, copy=False), valid


def _best_camera_rects(
    boxes: np.ndarray, mosaic: Mosaic, config: ProjectionConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For K boxes [K, 8]: (rect [K, 4] (x0, y0, x1, y1) mosaic px, cam [K] int64 or -1, dist [K] m) of
    the camera where each box shows largest, then the same three of the camera where it shows second
    largest (cam -1 where only one camera sees it).

    The cameras are level, so the near plane is vertical and the clipped box is a prism: its footprint
    (a quadrilateral clipped in 2D) times the box's height range. The image box's u range comes from
    the clipped footprint's vertices; its v range from the top and bottom heights over the nearest and
    farthest of those vertices.
    """
    k = boxes.shape[0]
    shown = np.flatnonzero(mosaic.rotation >= 0)  # cameras that have a mosaic cell
    ra = mosaic.camera_arrays
    cyaw, syaw = np.cos(ra.yaw[shown]), np.sin(ra.yaw[shown])
    pos, focal, size = ra.position[shown], ra.focal[shown], ra.size[shown]
    half_h, half_v = 0.5 * ra.hfov[shown], 0.5 * ra.vfov[shown]
    n_cams = shown.size
    near = config.near

    # Sphere-against-frustum test on all (camera, box) pairs, [C, K].
    dx = boxes[None, :, 0] - pos[:, 0, None]
    dy = boxes[None, :, 1] - pos[:, 1, None]
    down = pos[:, 2, None] - boxes[None, :, 2]
    fwd = cyaw[:, None] * dx + syaw[:, None] * dy
    right = syaw[:, None] * dx - cyaw[:, None] * dy
    radius = 0.5 * np.sqrt(np.sum(boxes[:, 4:7] ** 2, axis=1))[None, :]
    ch, sh = np.cos(half_h)[:, None], np.sin(half_h)[:, None]
    cv, sv = np.cos(half_v)[:, None], np.sin(half_v)[:, None]
    maybe = (
        (fwd > near - radius)
        & (np.abs(right) * ch - fwd * sh < radius)
        & (np.abs(down) * cv - fwd * sv < radius)
    )
    ci, ki = np.nonzero(maybe)
    # Gathers below use np.take with flat indices: several times faster than fancy indexing here.
    take = np.take
    lin = ci * k + ki  # into the [C, K] arrays

    # Footprint corners (polygon order) in the ego frame, relative to the box centre, [4, K] each;
    # corner-major so the reductions over corners run along the fast axis.
    c, s = np.cos(boxes[:, 3]), np.sin(boxes[:, 3])
    ox = (0.5 * boxes[:, 4]) * _FOOT_SIGNS[:, 0, None]
    oy = (0.5 * boxes[:, 5]) * _FOOT_SIGNS[:, 1, None]
    foot_x, foot_y = c * ox - s * oy, s * ox + c * oy
    # The candidate pairs' corners in the camera's (right, forward) plane, [4, P].
    cc, ss = take(cyaw, ci), take(syaw, ci)
    ex = take(foot_x, ki, axis=1) + take(dx, lin)
    ey = take(foot_y, ki, axis=1) + take(dy, lin)
    x0 = ss * ex - cc * ey  # right
    z0 = cc * ex + ss * ey  # forward (depth)
    x1, z1 = np.concatenate([x0[1:], x0[:1]]), np.concatenate([z0[1:], z0[:1]])  # next corner
    front = z0 >= near
    cross = (z0 - near) * (z1 - near) < 0
    # Where an edge crosses the near plane its point has depth `near`; a crossing implies a corner in front.
    xc = x0 + (near - z0) / np.where(cross, z1 - z0, 1.0) * (x1 - x0)
    r_front = x0 / np.where(front, z0, 1.0)
    r_cross = xc / near
    inf = np.inf
    r0 = np.minimum(np.where(front, r_front, inf).min(axis=0), np.where(cross, r_cross, inf).min(axis=0))
    r1 = np.maximum(np.where(front, r_front, -inf).max(axis=0), np.where(cross, r_cross, -inf).max(axis=0))
    any_ok = front.any(axis=0)
    zmin = np.where(cross.any(axis=0), near, np.where(front, z0, inf).min(axis=0))
    zmax = np.where(front, z0, -inf).max(axis=0)
    zmin, zmax = np.where(any_ok, zmin, 1.0), np.where(any_ok, zmax, 1.0)
    y_top = take(down, lin) - take(0.5 * boxes[:, 6], ki)  # camera y points down
    y_bot = y_top + take(boxes[:, 6], ki)
    f, w, h = take(focal, ci), take(size[:, 0], ci), take(size[:, 1], ci)
    u0 = np.clip(f * r0 + 0.5 * w, 0.0, w)
    u1 = np.clip(f * r1 + 0.5 * w, 0.0, w)
    v0 = np.clip(f * y_top / np.where(y_top >= 0, zmax, zmin) + 0.5 * h, 0.0, h)
    v1 = np.clip(f * y_bot / np.where(y_bot >= 0, zmin, zmax) + 0.5 * h, 0.0, h)
    affine = mosaic.mosaic_from_camera.reshape(-1, 6)[shown]  # [C, 6]: a00 a01 a02 a10 a11 a12
    scale = np.abs(affine[:, 0] * affine[:, 4] - affine[:, 1] * affine[:, 3])  # mosaic px per camera px
    area = np.maximum(u1 - u0, 0.0) * np.maximum(v1 - v0, 0.0) * any_ok * take(scale, ci)

    # Best camera per box: the pair of largest area; the second largest is the other view of a box in
    # the overlap of two cameras.
    dense = np.zeros(k * n_cams)
    lin_kc = ki * n_cams + ci
    dense[lin_kc] = area
    dense = dense.reshape(k, n_cams)
    pair = np.zeros(k * n_cams, dtype=np.int64)
    pair[lin_kc] = np.arange(ki.size)
    rows = np.arange(k)
    order = np.argsort(-dense, axis=1, kind="stable")

    def view(rank: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rect [K, 4], cam [K], dist [K]) of each box's camera of this area rank (-1 / NaN: none)."""
        rect = np.zeros((k, 4))
        cam = np.full(k, -1, dtype=np.int64)
        dist = np.full(k, np.nan)
        if rank >= n_cams:
            return rect, cam, dist
        chosen = rows * n_cams + order[:, rank]
        has = take(dense, chosen) > 0
        first = take(pair, chosen[has])
        kb = take(ki, first)
        cf = take(ci, first)
        # Map the chosen camera boxes into the mosaic (quarter turns keep boxes axis-aligned).
        af = affine[cf].T
        ua, va, ub, vb = take(u0, first), take(v0, first), take(u1, first), take(v1, first)
        xa, ya = af[0] * ua + af[1] * va + af[2], af[3] * ua + af[4] * va + af[5]
        xb, yb = af[0] * ub + af[1] * vb + af[2], af[3] * ub + af[4] * vb + af[5]
        rect[kb] = np.stack([np.minimum(xa, xb), np.minimum(ya, yb), np.maximum(xa, xb), np.maximum(ya, yb)], axis=1)
        cam[kb] = take(shown, cf)
        lf = take(lin, first)
        dist[kb] = np.sqrt(take(fwd, lf) ** 2 + take(right, lf) ** 2 + take(down, lf) ** 2)
        return rect, cam, dist

    return view(0) + view(1)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of corner boxes, broadcast: a [..., 4], b [..., 4] (x0, y0, x1, y1) -> [...]."""
    inter, area_a, area_b = _intersection(a, b)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _intersection(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(intersection area, area of a, area of b) of corner boxes, broadcast."""
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return iw * ih, area_a, area_b


def _occluded(
    rect: np.ndarray,
    dist: np.ndarray,
    seen: np.ndarray,
    group: np.ndarray,
    iou_threshold: float,
    cover_threshold: float | None,
) -> np.ndarray:
    """[M] bool: seen boxes hidden by a nearer seen box of the same group.

    rect [M, 4] corner boxes, dist [M], seen [M], group [M] int (frame and camera: boxes of different
    cameras lie in different cells and cannot overlap, so only pairs within a group are compared).
    Box i is hidden when a nearer box j has IoU(i, j) > iou_threshold or covers at least
    cover_threshold of i's area. Equal distances: the lower index is nearer.
    """
    idx = np.flatnonzero(seen)
    out = np.zeros(seen.shape, dtype=bool)
    if idx.size < 2:
        return out
    idx = idx[np.argsort(group[idx], kind="stable")]  # stable: ascending index within each group
    g = group[idx]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    ends = np.repeat(np.r_[starts[1:], g.size], np.diff(np.r_[starts, g.size]))  # group end per element
    # Unordered pairs (p, q), p < q, within each group, as positions into idx.
    later = ends - np.arange(g.size) - 1
    pp = np.repeat(np.arange(g.size), later)
    pq = pp + 1 + np.arange(pp.size) - np.repeat(np.cumsum(later) - later, later)
    r = np.ascontiguousarray(np.take(rect, idx, axis=0).T)  # [4, S]; np.take beats fancy indexing
    inter, area_p, area_q = _intersection(np.take(r, pp, axis=1).T, np.take(r, pq, axis=1).T)
    heavy = inter > iou_threshold * (area_p + area_q - inter)
    cover_p = cover_q = heavy
    if cover_threshold is not None:
        cover_p = heavy | (inter >= cover_threshold * area_p)
        cover_q = heavy | (inter >= cover_threshold * area_q)
    d = np.take(dist, idx)
    q_nearer = np.take(d, pq) < np.take(d, pp)  # on a tie p, the lower index, counts as nearer
    hidden = np.zeros(g.size, dtype=bool)
    hidden[pp[cover_p & q_nearer]] = True
    hidden[pq[cover_q & ~q_nearer]] = True
    out[idx[hidden]] = True
    return out
