"""Mirroring the world (y -> -y) is a horizontal flip of the mosaic boxes on the default rig and mosaic:
the rig's left and right cameras are each other's mirror images and sit in mirrored cells, the front
and rear cells are centred on the mosaic's vertical midline, and a left camera turned counter-clockwise
shows, flipped, what the mirrored right camera turned clockwise shows."""

import numpy as np

from boxplan.perception.mosaic import default_mosaic
from boxplan.perception.projection import project_boxes_detailed

# Hand-made boxes (x, y, z, yaw, length, width, height, type) around the ego: ahead, in the front-left
# overlap of F0 and L0, beside, behind-left, behind, a truck spanning two side cameras, a far one, and
# two in the same view (one hides the other). Not a box on top of the ego: it fills several cells whole,
# and the tie between its equal views is broken by the rig's camera order, which mirroring does not keep.
BOXES = np.array([
    [12.0, 0.0, 0.8, 0.0, 4.5, 1.9, 1.6, 1],
    [9.0, 6.5, 0.8, 0.4, 4.5, 1.9, 1.6, 1],
    [0.5, 4.0, 0.8, -0.2, 4.5, 1.9, 1.6, 1],
    [-7.0, 5.0, 0.9, 2.5, 1.8, 0.7, 1.75, 6],
    [-15.0, -1.0, 0.8, 3.1, 4.5, 1.9, 1.6, 1],
    [-2.0, -5.0, 1.5, 0.1, 12.0, 2.5, 3.0, 2],
    [60.0, -9.0, 0.8, 0.05, 4.5, 1.9, 1.6, 1],
    [20.0, -3.5, 0.8, 0.0, 4.5, 1.9, 1.6, 1],
    [30.0, -3.9, 0.8, 0.0, 4.5, 1.9, 1.6, 1],
])


def mirrored(boxes: np.ndarray) -> np.ndarray:
    out = boxes.copy()
    out[..., 1] = -boxes[..., 1]
    out[..., 3] = -boxes[..., 3]
    return out


def flipped(features: np.ndarray, width: float) -> np.ndarray:
    """x_tl -> width - x_tl - w, the rest kept."""
    out = features.copy()
    out[..., 1] = width - features[..., 1] - features[..., 3]
    return out


def test_the_default_mosaic_is_left_right_symmetric():
    mosaic = default_mosaic()
    width = mosaic.size[0]
    names = mosaic.rig.names
    mirror_of = {"F0": "F0", "B0": "B0", **{f"L{i}": f"R{i}" for i in range(3)}, **{f"R{i}": f"L{i}" for i in range(3)}}
    for name, other in mirror_of.items():
        a, b = mosaic.rig.camera(name), mosaic.rig.camera(other)
        np.testing.assert_allclose(np.sin(a.yaw), -np.sin(b.yaw), atol=1e-12)  # yaw -> -yaw (pi stays pi)
        np.testing.assert_allclose(np.cos(a.yaw), np.cos(b.yaw), atol=1e-12)
        np.testing.assert_allclose(a.position[1], -b.position[1], atol=1e-12)
        assert (a.hfov, a.width, a.height, a.position[0]) == (b.hfov, b.width, b.height, b.position[0])
        ra, rb = mosaic.rect[names.index(name)], mosaic.rect[names.index(other)]
        assert ra[0] == width - rb[0] - rb[2] and (ra[1], ra[2], ra[3]) == (rb[1], rb[2], rb[3])


def test_a_mirrored_world_projects_to_horizontally_flipped_boxes():
    width = default_mosaic().size[0]
    steps = np.stack([BOXES, BOXES + [0.0, 1.0, 0.0, 0.2, 0, 0, 0, 0]], axis=1)  # [N, 2, 8]
    valid = np.ones(steps.shape[:2], dtype=bool)
    a = project_boxes_detailed(steps, valid)
    b = project_boxes_detailed(mirrored(steps), valid)
    assert a.visible.sum() >= 12 and a.second_visible.any() and a.occluded.any()  # the cases above occur
    np.testing.assert_array_equal(b.visible, a.visible)
    np.testing.assert_array_equal(b.occluded, a.occluded)
    np.testing.assert_array_equal(b.second_visible, a.second_visible)
    seen = a.visible
    np.testing.assert_allclose(b.features[seen], flipped(a.features, width)[seen], atol=2e-3)
    both = a.second_visible
    np.testing.assert_allclose(b.second_features[both], flipped(a.second_features, width)[both], atol=2e-3)
    np.testing.assert_allclose(b.distance[seen], a.distance[seen], rtol=1e-6)
    # the camera a box came from is the mirrored one
    names = default_mosaic().rig.names
    swap = {n: n.replace("L", "#").replace("R", "L").replace("#", "R") for n in names}
    assert [swap[names[c]] for c in a.camera[seen]] == [names[c] for c in b.camera[seen]]
