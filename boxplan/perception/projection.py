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
from numba import njit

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


_DEFAULT_CONFIG = ProjectionConfig()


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
    config = config or _DEFAULT_CONFIG
    boxes, valid = _check_inputs(boxes, valid)
    lead = valid.shape
    # Frames x objects layout for the occlusion step: the object axis last (`order`), the rest flat.
    if valid.ndim == 0:
        v2, b2 = valid.reshape(1, 1), boxes.reshape(1, 1, 8)
    else:
        if not -valid.ndim <= object_axis < valid.ndim:
            raise ValueError(f"project_boxes: object_axis {object_axis} is out of range for valid of shape {list(lead)}")
        axis = object_axis % valid.ndim
        order = [i for i in range(valid.ndim) if i != axis] + [axis]
        n_frames = int(np.prod([lead[i] for i in order[:-1]]))
        v2 = valid.transpose(order).reshape(n_frames, lead[axis])
        b2 = boxes.transpose(order + [valid.ndim]).reshape(n_frames, lead[axis], 8)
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
        inverse = list(np.argsort(order)) + list(range(valid.ndim, valid.ndim + len(tail)))
        return a.reshape(*[lead[i] for i in order], *tail).transpose(inverse)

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
    largest (cam -1 where only one camera sees it; equal areas: the lower camera first).

    The cameras are level, so the near plane is vertical and the clipped box is a prism: its footprint
    (a quadrilateral clipped in 2D) times the box's height range. The image box's u range comes from
    the clipped footprint's vertices; its v range from the top and bottom heights over the nearest and
    farthest of those vertices. One compiled pass over the (box, camera) pairs (`_camera_views`): at
    one sample's 64 boxes a few dozen numpy calls' fixed costs were most of a closed-loop step's
    projection.
    """
    k = boxes.shape[0]
    cameras, affine, shown = _camera_table(mosaic)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64)
    rect = np.zeros((2, k, 4))
    cam = np.full((2, k), -1, dtype=np.int64)
    dist = np.full((2, k), np.nan)
    _camera_views(boxes, np.cos(boxes[:, 3]), np.sin(boxes[:, 3]), cameras, affine, shown, float(config.near),
                  _FOOT_SIGNS, rect, cam, dist)
    return rect[0], cam[0], dist[0], rect[1], cam[1], dist[1]


_CAMERA_TABLES: dict[int, tuple[Mosaic, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}


def _camera_table(mosaic: Mosaic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_camera_views`'s cameras [C, 13] and affine [C, 6] of the cameras that have a mosaic cell, and
    their rig indices shown [C]; kept per mosaic (the mosaic is kept too, so its id is not reused)."""
    kept = _CAMERA_TABLES.get(id(mosaic))
    if kept is not None and kept[0] is mosaic:
        return kept[1]
    shown = np.flatnonzero(mosaic.rotation >= 0).astype(np.int64)
    ra = mosaic.camera_arrays
    yaw = ra.yaw[shown]
    half_h, half_v = 0.5 * ra.hfov[shown], 0.5 * ra.vfov[shown]
    affine = np.ascontiguousarray(mosaic.mosaic_from_camera.reshape(-1, 6)[shown])  # a00 a01 a02 a10 a11 a12
    scale = np.abs(affine[:, 0] * affine[:, 4] - affine[:, 1] * affine[:, 3])  # mosaic px per camera px
    cameras = np.ascontiguousarray(np.column_stack([
        ra.position[shown], np.cos(yaw), np.sin(yaw), np.cos(half_h), np.sin(half_h), np.cos(half_v),
        np.sin(half_v), ra.focal[shown], ra.size[shown], scale]), dtype=np.float64)
    if len(_CAMERA_TABLES) >= 8:
        _CAMERA_TABLES.clear()
    _CAMERA_TABLES[id(mosaic)] = (mosaic, (cameras, affine, shown))
    return cameras, affine, shown


# Columns of `_camera_views`'s camera table.
_POS, _CYAW, _SYAW, _CH, _SH, _CV, _SV, _FOCAL, _WIDTH, _HEIGHT, _SCALE = 0, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12


@njit(cache=True)
def _camera_views(boxes, cos_yaw, sin_yaw, cameras, affine, shown, near, signs, rect, cam, dist):
    """boxes [K, 8], their yaw's cos and sin [K]; cameras [C, 13] (position xyz, yaw cos / sin, half
    fields of view cos / sin horizontal then vertical, focal, width, height, mosaic px per camera px),
    affine [C, 6], shown [C] the cameras' rig indices -> rect [2, K, 4], cam [2, K], dist [2, K] (filled
    with 0, -1, NaN by the caller) of each box's largest and second largest view.

    No fastmath: the arithmetic is IEEE float64 in a fixed order, so the boxes do not depend on how
    the loop was compiled."""
    n_cams = cameras.shape[0]
    area = np.zeros(n_cams)
    image = np.zeros((n_cams, 4))  # u0, v0, u1, v1
    offset = np.zeros((n_cams, 3))  # forward, right, down from the camera to the box centre
    xs, zs, fx, fy = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4)
    for k in range(boxes.shape[0]):
        length, width, height = boxes[k, 4], boxes[k, 5], boxes[k, 6]
        radius = 0.5 * np.sqrt(length * length + width * width + height * height)
        for i in range(4):  # footprint corners relative to the centre, ego frame
            ox, oy = (0.5 * length) * signs[i, 0], (0.5 * width) * signs[i, 1]
            fx[i] = cos_yaw[k] * ox - sin_yaw[k] * oy
            fy[i] = sin_yaw[k] * ox + cos_yaw[k] * oy
        for j in range(n_cams):
            area[j] = 0.0
            c = cameras[j]
            dx, dy = boxes[k, 0] - c[_POS], boxes[k, 1] - c[_POS + 1]
            down = c[_POS + 2] - boxes[k, 2]
            cc, ss = c[_CYAW], c[_SYAW]
            fwd = cc * dx + ss * dy
            right = ss * dx - cc * dy
            offset[j, 0], offset[j, 1], offset[j, 2] = fwd, right, down
            # Sphere against frustum: most pairs stop here.
            if not (fwd > near - radius and abs(right) * c[_CH] - fwd * c[_SH] < radius
                    and abs(down) * c[_CV] - fwd * c[_SV] < radius):
                continue
            for i in range(4):  # corners in the camera's (right, forward) plane
                ex, ey = fx[i] + dx, fy[i] + dy
                xs[i] = ss * ex - cc * ey
                zs[i] = cc * ex + ss * ey
            r0, r1 = np.inf, -np.inf
            zmin, zmax = np.inf, -np.inf
            any_front = any_cross = False
            for i in range(4):
                x0, z0 = xs[i], zs[i]
                x1, z1 = xs[(i + 1) % 4], zs[(i + 1) % 4]
                if z0 >= near:
                    r = x0 / z0
                    r0, r1 = min(r0, r), max(r1, r)
                    zmin, zmax = min(zmin, z0), max(zmax, z0)
                    any_front = True
                if (z0 - near) * (z1 - near) < 0:  # the edge crosses the near plane at depth `near`
                    r = (x0 + (near - z0) / (z1 - z0) * (x1 - x0)) / near
                    r0, r1 = min(r0, r), max(r1, r)
                    any_cross = True
            if any_cross:
                zmin = near
            if not any_front:
                zmin = zmax = 1.0
            y_top = down - 0.5 * height  # camera y points down
            y_bot = y_top + height
            f, w, h = c[_FOCAL], c[_WIDTH], c[_HEIGHT]
            u0 = min(max(f * r0 + 0.5 * w, 0.0), w)
            u1 = min(max(f * r1 + 0.5 * w, 0.0), w)
            v0 = min(max(f * y_top / (zmax if y_top >= 0 else zmin) + 0.5 * h, 0.0), h)
            v1 = min(max(f * y_bot / (zmin if y_bot >= 0 else zmax) + 0.5 * h, 0.0), h)
            image[j, 0], image[j, 1], image[j, 2], image[j, 3] = u0, v0, u1, v1
            area[j] = max(u1 - u0, 0.0) * max(v1 - v0, 0.0) * (1.0 if any_front else 0.0) * c[_SCALE]
        best = -1
        for j in range(n_cams):
            if area[j] > 0 and (best < 0 or area[j] > area[best]):
                best = j
        second = -1
        for j in range(n_cams):
            if j != best and area[j] > 0 and (second < 0 or area[j] > area[second]):
                second = j
        for rank, j in ((0, best), (1, second)):
            if j < 0:
                continue
            a = affine[j]  # quarter turns keep the camera box axis-aligned in the mosaic
            u0, v0, u1, v1 = image[j, 0], image[j, 1], image[j, 2], image[j, 3]
            xa, ya = a[0] * u0 + a[1] * v0 + a[2], a[3] * u0 + a[4] * v0 + a[5]
            xb, yb = a[0] * u1 + a[1] * v1 + a[2], a[3] * u1 + a[4] * v1 + a[5]
            rect[rank, k, 0], rect[rank, k, 1] = min(xa, xb), min(ya, yb)
            rect[rank, k, 2], rect[rank, k, 3] = max(xa, xb), max(ya, yb)
            cam[rank, k] = shown[j]
            fwd, right, down = offset[j, 0], offset[j, 1], offset[j, 2]
            dist[rank, k] = np.sqrt(fwd * fwd + right * right + down * down)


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
    cover = -1.0 if cover_threshold is None else float(cover_threshold)
    _hide_pairs(np.ascontiguousarray(rect, dtype=np.float64), np.asarray(dist, dtype=np.float64), idx,
                np.asarray(group, dtype=np.int64), float(iou_threshold), cover, out)
    return out


@njit(cache=True)
def _hide_pairs(rect, dist, idx, group, iou_threshold, cover_threshold, out):
    """Every pair (p, q), p before q in idx (sorted by group, then index), within a group: the farther
    one (on a tie q) is hidden when the IoU exceeds iou_threshold or the nearer covers at least
    cover_threshold (< 0: no such rule) of its area."""
    n = idx.size
    for a in range(n):
        p = idx[a]
        for b in range(a + 1, n):
            q = idx[b]
            if group[q] != group[p]:
                break
            iw = max(min(rect[p, 2], rect[q, 2]) - max(rect[p, 0], rect[q, 0]), 0.0)
            ih = max(min(rect[p, 3], rect[q, 3]) - max(rect[p, 1], rect[q, 1]), 0.0)
            inter = iw * ih
            area_p = (rect[p, 2] - rect[p, 0]) * (rect[p, 3] - rect[p, 1])
            area_q = (rect[q, 2] - rect[q, 0]) * (rect[q, 3] - rect[q, 1])
            heavy = inter > iou_threshold * (area_p + area_q - inter)
            if dist[q] < dist[p]:  # q nearer: may hide p
                if heavy or (cover_threshold >= 0 and inter >= cover_threshold * area_p):
                    out[p] = True
            elif heavy or (cover_threshold >= 0 and inter >= cover_threshold * area_q):
                out[q] = True
