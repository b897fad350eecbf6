"""Drawing helpers: boxes in class colours with labels, grid lines and camera names."""

import numpy as np
import pytest

from boxplan.perception.classes import DetClass
from boxplan.perception.draw import CLASS_COLORS, draw_boxes, draw_grid
from boxplan.perception.mosaic import default_mosaic


def test_draw_boxes_outlines_visible_boxes_in_their_class_colour():
    img = np.zeros((640, 640, 3), np.uint8)
    feats = np.array([[DetClass.CAR, 300, 60, 40, 30], [DetClass.PEDESTRIAN, 50, 300, 20, 20]], np.float32)
    out = draw_boxes(img, feats, np.array([True, False]), track_ids=np.array([4, 5]))
    assert np.all(img == 0)  # drawn on a copy
    assert tuple(out[60, 300]) == CLASS_COLORS[DetClass.CAR] == tuple(out[89, 339])
    assert tuple(out[75, 320]) == (0, 0, 0)  # inside the outline
    assert not out[295:325, 45:75].any()  # the invisible pedestrian is not drawn
    assert out[40:58, 300:360].any()  # its label above the box
    bare = draw_boxes(img, feats, np.array([True, False]), labels=False)
    assert not bare[40:58, 300:360].any()


def test_draw_grid_shows_cell_borders_names_and_the_ego():
    m = default_mosaic()
    out = draw_grid(np.zeros((640, 640, 3), np.uint8), m)
    assert np.all(out[:, 213] == 255) and np.all(out[427, :] == 255)
    assert out[2:16, 217:240].any()  # "F0" in its cell's corner
    assert out[260:380, 300:340].any()  # the ego arrow in the blank centre
    with pytest.raises(ValueError, match=r"\[640, 640, 3\]"):
        draw_grid(np.zeros((100, 100, 3), np.uint8))
