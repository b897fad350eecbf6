"""Drawing helpers for checking the mosaic by eye: boxes with class and track labels, cell grid."""

from __future__ import annotations

import numpy as np

from boxplan.perception.classes import CLASS_NAMES, NUM_CLASSES
from boxplan.perception.mosaic import Mosaic, default_mosaic
from boxplan.perception.opencv import opencv

# One BGR colour per DetClass id (distinct hues, readable on black and on photos).
CLASS_COLORS: tuple[tuple[int, int, int], ...] = (
    (180, 180, 180),  # barrier
    (255, 128, 0),  # bicycle
    (0, 128, 255),  # bus
    (0, 220, 0),  # car
    (0, 200, 255),  # construction vehicle
    (255, 0, 255),  # motorcycle
    (0, 0, 255),  # pedestrian
    (0, 140, 255),  # traffic cone
    (255, 255, 0),  # trailer
    (255, 0, 128),  # truck
)
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def draw_boxes(
    mosaic_img: np.ndarray,
    features: np.ndarray,
    visible: np.ndarray,
    track_ids: np.ndarray | None = None,
    labels: bool = True,
    thickness: int = 1,
    font_scale: float = 0.3,
) -> np.ndarray:
    """Draw mosaic boxes on a copy of `mosaic_img`.

    mosaic_img: [H, W, 3] uint8 (BGR). features: [..., 5] (class, x_tl, y_tl, w, h) mosaic pixels;
    visible: [...] bool; track_ids: [...] int or None. Labels read "class" or "class #id".
    Returns [H, W, 3] uint8.
    """
    cv2 = opencv()
    img = np.array(mosaic_img, dtype=np.uint8, copy=True)
    f = np.asarray(features, dtype=np.float64)
    vis = np.asarray(visible, dtype=bool)
    if f.shape[-1] != 5 or vis.shape != f.shape[:-1]:
        raise ValueError(f"draw_boxes: features must be [..., 5] and visible [...], got {f.shape}, {vis.shape}")
    f = f[vis]
    ids = None if track_ids is None else np.asarray(track_ids)[vis]
    for i, (c, x, y, w, h) in enumerate(f):
        cls = int(c)
        color = CLASS_COLORS[cls] if 0 <= cls < NUM_CLASSES else (255, 255, 255)
        p0 = (int(round(x)), int(round(y)))
        p1 = (int(round(x + w)) - 1, int(round(y + h)) - 1)
        cv2.rectangle(img, p0, p1, color, thickness)
        if labels:
            text = CLASS_NAMES[cls] if 0 <= cls < NUM_CLASSES else str(cls)
            if ids is not None and ids[i] >= 0:
                text += f" #{int(ids[i])}"
            cv2.putText(img, text, (p0[0], max(p0[1] - 2, 8)), _FONT, font_scale, color, 1, cv2.LINE_AA)
    return img


def draw_grid(
    mosaic_img: np.ndarray,
    mosaic: Mosaic | None = None,
    color: tuple[int, int, int] = (255, 255, 255),
    names: bool = True,
    font_scale: float = 0.45,
) -> np.ndarray:
    """Draw the cell borders, each cell's camera name, and an ego arrow (pointing forward) in the blank
    centre. mosaic_img: [H, W, 3] uint8 of the mosaic's size. Returns a copy."""
    cv2 = opencv()
    mosaic = mosaic or default_mosaic()
    w, h = mosaic.size
    img = np.array(mosaic_img, dtype=np.uint8, copy=True)
    if img.shape != (h, w, 3):
        raise ValueError(f"draw_grid: mosaic_img must be [{h}, {w}, 3] uint8, got {list(img.shape)}")
    for x in mosaic.col_edges[1:-1]:
        cv2.line(img, (int(x), 0), (int(x), h - 1), color, 1)
    for y in mosaic.row_edges[1:-1]:
        cv2.line(img, (0, int(y)), (w - 1, int(y)), color, 1)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), color, 1)
    if names:
        for c, cam in enumerate(mosaic.rig.cameras):
            if mosaic.rotation[c] < 0:
                continue
            x0, y0 = int(mosaic.rect[c, 0]), int(mosaic.rect[c, 1])
            cv2.putText(img, cam.name, (x0 + 4, y0 + 14), _FONT, font_scale, color, 1, cv2.LINE_AA)
    for r in range(mosaic.config.rows):
        for col in range(mosaic.config.cols):
            if mosaic.cell_camera[r, col] >= 0:
                continue
            cx = int(0.5 * (mosaic.col_edges[col] + mosaic.col_edges[col + 1]))
            cy = int(0.5 * (mosaic.row_edges[r] + mosaic.row_edges[r + 1]))
            size = int(0.15 * (mosaic.row_edges[r + 1] - mosaic.row_edges[r]))
            cv2.arrowedLine(img, (cx, cy + size), (cx, cy - size), color, 1, tipLength=0.3)
            cv2.putText(img, "ego", (cx - 12, cy + size + 14), _FONT, font_scale, color, 1, cv2.LINE_AA)
    return img
