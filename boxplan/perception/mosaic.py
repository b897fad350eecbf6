"""The paper's 3x3 surround mosaic: eight camera images around a blank centre cell, 640 x 640.

Layout (default), chosen so the grid matches the space around the car seen from above with the
car's front up:

    +-----------+-----------+-----------+
    | L0 (ccw)  |  F0       | R0 (cw)   |    front row
    +-----------+-----------+-----------+
    | L1 (ccw)  |  (blank)  | R1 (cw)   |    middle row
    +-----------+-----------+-----------+
    | L2 (ccw)  |  B0 (180) | R2 (cw)   |    back row
    +-----------+-----------+-----------+

Left images are rotated 90 degrees counter-clockwise, right images 90 degrees clockwise, the rear image
by 180 degrees (upside down), as in the paper; L2 and R2 count as left and right cameras. With these
turns every image's sky points away from the car and the ground towards the blank centre, and, for the
side and rear cameras, the ego's forward direction points up the mosaic (a left camera's image-right is
the ego's front; after the counter-clockwise turn it is up).

Each rotated image is resized (cv2.resize) to its cell. Cell edges are at round(i * size / 3), so a
640-pixel side splits into 213, 214 and 213 pixels. Coordinates are continuous pixels: pixel (i, j)
covers [i, i+1) x [j, j+1) and its centre is (i + 0.5, j + 0.5), the convention cv2.resize and
cv2.rotate keep, so the point maps here agree with the built image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from boxplan.checks import int_field
from boxplan.perception.opencv import opencv
from boxplan.perception.rig import Rig, RigArrays


class Rotation(IntEnum):
    """How a camera image is turned before it is placed in its cell."""

    NONE = 0
    CCW90 = 1
    CW90 = 2
    ROT180 = 3


# OpenCV's RotateFlags values (cv2.ROTATE_*), written out so that OpenCV loads only when an image is built.
_CV2_ROTATE = {
    Rotation.CCW90: 2,  # cv2.ROTATE_90_COUNTERCLOCKWISE
    Rotation.CW90: 0,  # cv2.ROTATE_90_CLOCKWISE
    Rotation.ROT180: 1,  # cv2.ROTATE_180
}
INTER_AREA = 3
"""cv2.INTER_AREA, the default resize method."""


@dataclass(frozen=True)
class Cell:
    """Camera `camera` shown at grid (`row`, `col`) after `rotation`."""

    camera: str
    row: int
    col: int
    rotation: Rotation


DEFAULT_CELLS: tuple[Cell, ...] = (
    Cell("L0", 0, 0, Rotation.CCW90),
    Cell("F0", 0, 1, Rotation.NONE),
    Cell("R0", 0, 2, Rotation.CW90),
    Cell("L1", 1, 0, Rotation.CCW90),
    Cell("R1", 1, 2, Rotation.CW90),
    Cell("L2", 2, 0, Rotation.CCW90),
    Cell("B0", 2, 1, Rotation.ROT180),
    Cell("R2", 2, 2, Rotation.CW90),
)


@dataclass(frozen=True)
class MosaicConfig:
    """Mosaic size in pixels, grid, cells (grid positions without a cell are blank), resize method."""

    width: int = 640
    height: int = 640
    rows: int = 3
    cols: int = 3
    cells: tuple[Cell, ...] = DEFAULT_CELLS
    interpolation: int = INTER_AREA
    background: tuple[int, int, int] = (0, 0, 0)

    def __post_init__(self) -> None:
        for name in ("width", "height", "rows", "cols"):
            int_field(self, name, low=1)
        if self.width < self.cols or self.height < self.rows:
            raise ValueError(f"MosaicConfig: {self.width}x{self.height} too small for a {self.rows}x{self.cols} grid")
        seen: set[tuple[int, int]] = set()
        for c in self.cells:
            if not (0 <= c.row < self.rows and 0 <= c.col < self.cols):
                raise ValueError(f"MosaicConfig.cells: {c.camera!r} at ({c.row}, {c.col}) is outside the grid")
            if (c.row, c.col) in seen:
                raise ValueError(f"MosaicConfig.cells: two cameras share grid cell ({c.row}, {c.col})")
            seen.add((c.row, c.col))
        names = [c.camera for c in self.cells]
        if len(set(names)) != len(names):
            raise ValueError(f"MosaicConfig.cells: each camera may appear once, got {names}")


def _edges(size: int, n: int) -> np.ndarray:
    """[n + 1] int64 cell edges splitting `size` pixels into n near-equal parts."""
    return np.round(np.arange(n + 1) * size / n).astype(np.int64)


def _rotated_affine(rot: Rotation, w: float, h: float) -> tuple[np.ndarray, float, float]:
    """[2, 3] affine taking camera pixel (u, v, 1) to the rotated image, and the rotated size."""
    if rot == Rotation.NONE:
        return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), w, h
    if rot == Rotation.CW90:  # top-left corner goes to the top-right
        return np.array([[0.0, -1.0, h], [1.0, 0.0, 0.0]]), h, w
    if rot == Rotation.CCW90:  # top-left corner goes to the bottom-left
        return np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, w]]), h, w
    return np.array([[-1.0, 0.0, w], [0.0, -1.0, h]]), w, h


@dataclass(frozen=True, eq=False)
class Mosaic:
    """The mosaic of a rig: the point maps between camera pixels and mosaic pixels, and the image builder.

    Cameras are referred to by their index in `rig.cameras` (or by name where a function says so).
    A rig camera with no cell in `config` is not shown (its maps give NaN). Compared by identity (it
    holds derived arrays).
    """

    rig: Rig = field(default_factory=Rig)
    config: MosaicConfig = field(default_factory=MosaicConfig)
    # Derived in __post_init__:
    col_edges: np.ndarray = field(init=False, repr=False)
    """[cols + 1] int64 x edges of the grid columns."""
    row_edges: np.ndarray = field(init=False, repr=False)
    """[rows + 1] int64 y edges of the grid rows."""
    cell_camera: np.ndarray = field(init=False, repr=False)
    """[rows, cols] int64 rig camera index shown in each grid cell, -1 where blank."""
    rect: np.ndarray = field(init=False, repr=False)
    """[C, 4] float64 (x0, y0, w, h) of each camera's cell in mosaic pixels, NaN where not shown."""
    mosaic_from_camera: np.ndarray = field(init=False, repr=False)
    """[C, 2, 3] float64 affine: (x, y) = A @ (u, v, 1), NaN where not shown."""
    camera_from_mosaic: np.ndarray = field(init=False, repr=False)
    """[C, 2, 3] float64 inverse affine: (u, v) = A @ (x, y, 1)."""
    rotation: np.ndarray = field(init=False, repr=False)
    """[C] int64 Rotation of each camera, -1 where not shown."""
    camera_arrays: RigArrays = field(init=False, repr=False)
    """The rig as arrays (`Rig.arrays()`), kept for the projection's hot path."""

    def __post_init__(self) -> None:
        cfg, rig = self.config, self.rig
        n = len(rig.cameras)
        col_edges, row_edges = _edges(cfg.width, cfg.cols), _edges(cfg.height, cfg.rows)
        cell_camera = np.full((cfg.rows, cfg.cols), -1, dtype=np.int64)
        rect = np.full((n, 4), np.nan)
        fwd = np.full((n, 2, 3), np.nan)
        inv = np.full((n, 2, 3), np.nan)
        rotation = np.full(n, -1, dtype=np.int64)
        for cell in cfg.cells:
            try:
                c = rig.index(cell.camera)
            except KeyError as e:
                raise ValueError(f"MosaicConfig.cells: {e.args[0]}") from None
            cam = rig.cameras[c]
            x0, y0 = col_edges[cell.col], row_edges[cell.row]
            cw, ch = col_edges[cell.col + 1] - x0, row_edges[cell.row + 1] - y0
            rot_a, rw, rh = _rotated_affine(cell.rotation, float(cam.width), float(cam.height))
            scale = np.array([[cw / rw, 0.0, x0], [0.0, ch / rh, y0]])
            a = scale[:, :2] @ rot_a  # [S R | S t] ...
            a[:, 2] += scale[:, 2]  # ... then shift into the cell
            fwd[c] = a
            a_inv = np.linalg.inv(a[:, :2])
            inv[c] = np.concatenate([a_inv, (-a_inv @ a[:, 2])[:, None]], axis=1)
            rect[c] = (x0, y0, cw, ch)
            rotation[c] = int(cell.rotation)
            cell_camera[cell.row, cell.col] = c
        for name, value in [
            ("col_edges", col_edges),
            ("row_edges", row_edges),
            ("cell_camera", cell_camera),
            ("rect", rect),
            ("mosaic_from_camera", fwd),
            ("camera_from_mosaic", inv),
            ("rotation", rotation),
        ]:
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "camera_arrays", rig.arrays())

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the mosaic in pixels."""
        return self.config.width, self.config.height

    def camera_index(self, cam: str | int | np.ndarray) -> np.ndarray:
        """Rig camera indices for names or indices; [...] int64."""
        if isinstance(cam, str):
            return np.asarray(self.rig.index(cam), dtype=np.int64)
        idx = np.asarray(cam)
        if idx.dtype.kind not in "iu":
            raise ValueError(f"cam must be a camera name or integer camera indices, got dtype {idx.dtype}")
        if idx.size and (idx.min() < 0 or idx.max() >= len(self.rig.cameras)):
            raise ValueError(f"cam indices must be in [0, {len(self.rig.cameras)}), got {idx.min()}..{idx.max()}")
        return idx.astype(np.int64)

    def camera_pixel_to_mosaic(
        self, cam: str | int | np.ndarray, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Map camera pixels to mosaic pixels (continuous coordinates, broadcast over cam, u, v).

        cam: a camera name, or [...] int rig camera indices. u, v: [...] float camera pixels.
        Returns (x, y), each [...] float64 mosaic pixels (NaN for a camera not in the mosaic).
        """
        a = self.mosaic_from_camera[self.camera_index(cam)]
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        x = a[..., 0, 0] * u + a[..., 0, 1] * v + a[..., 0, 2]
        y = a[..., 1, 0] * u + a[..., 1, 1] * v + a[..., 1, 2]
        return x, y

    def mosaic_to_camera(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map mosaic pixels back to (camera index, u, v), vectorised.

        x, y: [...] float mosaic pixels. Returns (cam [...] int64 rig camera index, -1 in a blank cell or
        outside the mosaic; u, v [...] float64 camera pixels, NaN where cam is -1).
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        col = np.searchsorted(self.col_edges, x, side="right") - 1
        row = np.searchsorted(self.row_edges, y, side="right") - 1
        inside = (col >= 0) & (col < self.config.cols) & (row >= 0) & (row < self.config.rows)
        cam = np.where(inside, self.cell_camera[np.clip(row, 0, self.config.rows - 1), np.clip(col, 0, self.config.cols - 1)], -1)
        a = self.camera_from_mosaic[np.maximum(cam, 0)]
        u = a[..., 0, 0] * x + a[..., 0, 1] * y + a[..., 0, 2]
        v = a[..., 1, 0] * x + a[..., 1, 1] * y + a[..., 1, 2]
        blank = cam < 0
        return cam, np.where(blank, np.nan, u), np.where(blank, np.nan, v)

    def locate(self, x: float, y: float) -> tuple[str, float, float] | None:
        """One mosaic pixel to (camera name, u, v), or None in a blank cell or outside the mosaic."""
        cam, u, v = self.mosaic_to_camera(np.array(x), np.array(y))
        if int(cam) < 0:
            return None
        return self.rig.cameras[int(cam)].name, float(u), float(v)

    def camera_rect_to_mosaic(self, cam: np.ndarray, rect: np.ndarray) -> np.ndarray:
        """Map axis-aligned camera boxes to mosaic boxes (rotations by quarter turns keep them aligned).

        cam: [...] int camera indices. rect: [..., 4] float (u0, v0, u1, v1) corners in camera pixels.
        Returns [..., 4] float64 (x0, y0, x1, y1) with x0 <= x1, y0 <= y1 in mosaic pixels.
        """
        xa, ya = self.camera_pixel_to_mosaic(cam, rect[..., 0], rect[..., 1])
        xb, yb = self.camera_pixel_to_mosaic(cam, rect[..., 2], rect[..., 3])
        return np.stack([np.minimum(xa, xb), np.minimum(ya, yb), np.maximum(xa, xb), np.maximum(ya, yb)], axis=-1)

    def blank(self) -> np.ndarray:
        """[H, W, 3] uint8 mosaic filled with the background colour."""
        img = np.empty((self.config.height, self.config.width, 3), dtype=np.uint8)
        img[:] = np.asarray(self.config.background, dtype=np.uint8)
        return img

    def build(self, images: dict[str, np.ndarray], allow_missing: bool = False) -> np.ndarray:
        """Stitch camera images into the mosaic.

        images: camera name -> [H, W, 3] uint8 image of that camera's size (H = height, W = width).
        allow_missing: leave cells of absent cameras in the background colour instead of raising.
        Returns [height, width, 3] uint8.
        """
        cv2 = opencv()
        out = self.blank()
        for cell in self.config.cells:
            c = self.rig.index(cell.camera)
            cam = self.rig.cameras[c]
            img = images.get(cell.camera)
            if img is None:
                if allow_missing:
                    continue
                raise ValueError(f"build_mosaic: images has no camera {cell.camera!r} (got {sorted(images)})")
            img = np.asarray(img)
            if img.shape != (cam.height, cam.width, 3) or img.dtype != np.uint8:
                raise ValueError(
                    f"build_mosaic: images[{cell.camera!r}] must be [{cam.height}, {cam.width}, 3] uint8, "
                    f"got {list(img.shape)} {img.dtype}"
                )
            if cell.rotation != Rotation.NONE:
                img = cv2.rotate(img, _CV2_ROTATE[cell.rotation])
            x0, y0, cw, ch = (int(t) for t in self.rect[c])
            out[y0 : y0 + ch, x0 : x0 + cw] = cv2.resize(img, (cw, ch), interpolation=self.config.interpolation)
        return out


_DEFAULT: Mosaic | None = None


def default_mosaic() -> Mosaic:
    """The default rig's 640 x 640 mosaic (built once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Mosaic()
    return _DEFAULT


def build_mosaic(images: dict[str, np.ndarray], mosaic: Mosaic | None = None, allow_missing: bool = False) -> np.ndarray:
    """Stitch camera images ({name: [H, W, 3] uint8}) into a [height, width, 3] uint8 mosaic."""
    return (mosaic or default_mosaic()).build(images, allow_missing=allow_missing)


def camera_pixel_to_mosaic(
    cam: str | int | np.ndarray, u: np.ndarray, v: np.ndarray, mosaic: Mosaic | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Camera pixels (cam name or [...] indices, u [...], v [...]) to mosaic pixels (x [...], y [...])."""
    return (mosaic or default_mosaic()).camera_pixel_to_mosaic(cam, u, v)


def mosaic_to_camera(
    x: np.ndarray, y: np.ndarray, mosaic: Mosaic | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mosaic pixels to (cam [...] int64, -1 where blank; u [...], v [...], NaN where blank)."""
    return (mosaic or default_mosaic()).mosaic_to_camera(x, y)
