"""The 3x3 mosaic: cells, rotations, point maps and their agreement with the built image."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.perception.mosaic import (
    Mosaic,
    MosaicConfig,
    Rotation,
    build_mosaic,
    camera_pixel_to_mosaic,
    default_mosaic,
    mosaic_to_camera,
)
from boxplan.perception.rig import CAMERA_NAMES

M = default_mosaic()
W, H = 1920, 1080


def cell_of(name: str) -> tuple[int, int]:
    c = M.rig.index(name)
    return tuple(int(v) for v in np.argwhere(M.cell_camera == c)[0])


def test_layout_matches_the_space_around_the_car():
    assert [[cell_of(n) for n in row] for row in [["L0", "F0", "R0"], ["L1", "R1"], ["L2", "B0", "R2"]]] == [
        [(0, 0), (0, 1), (0, 2)], [(1, 0), (1, 2)], [(2, 0), (2, 1), (2, 2)]
    ]
    assert M.cell_camera[1, 1] == -1
    np.testing.assert_array_equal(M.col_edges, [0, 213, 427, 640])
    np.testing.assert_array_equal(M.row_edges, [0, 213, 427, 640])


def corners(name):
    """Mosaic positions of a camera's image top-left, top-right and bottom-left corners."""
    x, y = camera_pixel_to_mosaic(name, np.array([0.0, W, 0.0]), np.array([0.0, 0.0, H]))
    return list(zip(x.tolist(), y.tolist()))


def test_rotations_put_the_sky_outward_and_forward_up():
    # Front: unturned.
    assert corners("F0") == [(213, 0), (427, 0), (213, 213)]
    # Left, 90 deg counter-clockwise: image top -> the cell's left edge, image right (forward) -> up.
    assert corners("L1") == [(0, 427), (0, 213), (213, 427)]
    # Right, 90 deg clockwise: image top -> the cell's right edge, image right (rearward) -> down.
    assert corners("R1") == [(640, 213), (640, 427), (427, 213)]
    # Rear, upside down: image top -> the cell's bottom edge, image right (the ego's left) -> left.
    assert corners("B0") == [(427, 640), (213, 640), (427, 427)]
    assert int(M.rotation[M.rig.index("L2")]) == Rotation.CCW90
    assert int(M.rotation[M.rig.index("R0")]) == Rotation.CW90


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        # Open intervals: an image edge lands on a cell edge, which belongs to one cell only.
        st.tuples(st.sampled_from(range(8)), st.floats(1e-6, W - 1e-6), st.floats(1e-6, H - 1e-6)),
        min_size=1, max_size=20,
    )
)
def test_camera_to_mosaic_round_trip(points):
    cam = np.array([p[0] for p in points])
    u, v = np.array([p[1] for p in points]), np.array([p[2] for p in points])
    x, y = camera_pixel_to_mosaic(cam, u, v)
    assert np.all((x >= 0) & (x < 640) & (y >= 0) & (y < 640))
    back_cam, bu, bv = mosaic_to_camera(x, y)
    np.testing.assert_array_equal(back_cam, cam)
    np.testing.assert_allclose(bu, u, atol=1e-6)
    np.testing.assert_allclose(bv, v, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 639.999), st.floats(0, 639.999))
def test_mosaic_to_camera_round_trip(x, y):
    cam, u, v = mosaic_to_camera(np.array([x]), np.array([y]))
    in_centre = 213 <= x < 427 and 213 <= y < 427
    if in_centre:
        assert cam[0] == -1 and np.isnan(u[0]) and M.locate(x, y) is None
        return
    assert 0 <= u[0] <= W and 0 <= v[0] <= H
    x2, y2 = camera_pixel_to_mosaic(cam, u, v)
    np.testing.assert_allclose([x2[0], y2[0]], [x, y], atol=1e-9)
    name, lu, lv = M.locate(x, y)
    assert name == CAMERA_NAMES[cam[0]] and lu == pytest.approx(u[0])


def test_outside_the_mosaic_is_no_camera():
    cam, u, _ = mosaic_to_camera(np.array([-1.0, 640.0, 10.0]), np.array([10.0, 10.0, 700.0]))
    np.testing.assert_array_equal(cam, [-1, -1, -1])
    assert np.all(np.isnan(u))


@pytest.mark.parametrize("name", CAMERA_NAMES)
def test_built_image_agrees_with_the_point_map(name):
    """A bright block placed in one camera image lands where the point map says."""
    images = {n: np.zeros((H, W, 3), np.uint8) for n in CAMERA_NAMES}
    u0, v0, size = 300, 200, 90  # off-centre, so every rotation moves it somewhere else
    images[name][v0 : v0 + size, u0 : u0 + size] = 255
    img = build_mosaic(images)
    assert img.shape == (640, 640, 3) and img.dtype == np.uint8
    ys, xs = np.nonzero(img[..., 0] > 0)
    weight = img[ys, xs, 0].astype(np.float64)
    cx, cy = np.average(xs + 0.5, weights=weight), np.average(ys + 0.5, weights=weight)
    ex, ey = camera_pixel_to_mosaic(name, np.array(u0 + size / 2), np.array(v0 + size / 2))
    assert cx == pytest.approx(float(ex), abs=0.5) and cy == pytest.approx(float(ey), abs=0.5)
    cams, _, _ = mosaic_to_camera(xs + 0.5, ys + 0.5)
    assert set(cams.tolist()) == {CAMERA_NAMES.index(name)}


def test_build_checks_its_images_and_may_leave_cells_blank():
    good = {n: np.full((H, W, 3), 7, np.uint8) for n in CAMERA_NAMES}
    with pytest.raises(ValueError, match=r"images\['F0'\] must be \[1080, 1920, 3\] uint8"):
        build_mosaic({**good, "F0": np.zeros((H, W), np.uint8)})
    with pytest.raises(ValueError, match="no camera 'B0'"):
        build_mosaic({n: im for n, im in good.items() if n != "B0"})
    img = build_mosaic({"F0": good["F0"]}, allow_missing=True)
    assert np.all(img[:213, 213:427] == 7) and np.all(img[427:, 213:427] == 0)
    full = build_mosaic(good)
    assert np.all(full[213:427, 213:427] == 0) and np.all(full[:213] == 7)


def test_size_and_cells_are_configurable():
    m = Mosaic(config=MosaicConfig(width=300, height=450))
    np.testing.assert_array_equal(m.col_edges, [0, 100, 200, 300])
    np.testing.assert_array_equal(m.row_edges, [0, 150, 300, 450])
    x, y = m.camera_pixel_to_mosaic("F0", np.array([W]), np.array([H]))
    assert (float(x[0]), float(y[0])) == (200.0, 150.0)
    img = m.build({n: np.zeros((H, W, 3), np.uint8) for n in CAMERA_NAMES})
    assert img.shape == (450, 300, 3)
    with pytest.raises(ValueError, match="share grid cell"):
        MosaicConfig(cells=MosaicConfig().cells + (MosaicConfig().cells[0].__class__("B0", 0, 0, Rotation.NONE),))


def test_opencv_constants_written_out_are_opencvs() -> None:
    import cv2

    from boxplan.perception import draw, mosaic

    assert mosaic._CV2_ROTATE == {
        Rotation.CCW90: cv2.ROTATE_90_COUNTERCLOCKWISE,
        Rotation.CW90: cv2.ROTATE_90_CLOCKWISE,
        Rotation.ROT180: cv2.ROTATE_180,
    }
    assert mosaic.INTER_AREA == cv2.INTER_AREA and draw._FONT == cv2.FONT_HERSHEY_SIMPLEX
