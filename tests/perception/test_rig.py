"""The surround rig: layout, intrinsics, pinhole projection, coverage."""

import math

import numpy as np
import pytest

from boxplan.perception.rig import CAMERA_NAMES, Camera, Rig


def test_default_rig_is_nuplans_layout():
    rig = Rig()
    assert rig.names == CAMERA_NAMES == ("F0", "L0", "L1", "L2", "R0", "R1", "R2", "B0")
    yaws = {c.name: round(math.degrees(c.yaw)) for c in rig.cameras}
    assert yaws == {"F0": 0, "L0": 55, "L1": 90, "L2": 125, "R0": -55, "R1": -90, "R2": -125, "B0": 180}
    for c in rig.cameras:  # left and right mirrored
        if c.name[0] == "L":
            m = rig.camera("R" + c.name[1])
            assert (m.x, m.y, m.z, m.yaw) == (c.x, -c.y, c.z, -c.yaw)


def test_intrinsics_follow_from_the_field_of_view():
    cam = Camera("F0", 0.0, hfov=math.radians(90.0), width=1000, height=500)
    np.testing.assert_allclose(cam.K, [[500, 0, 500], [0, 500, 250], [0, 0, 1]])
    assert cam.vfov == pytest.approx(2 * math.atan(0.5))


def test_projection_known_points():
    cam = Camera("F0", 0.0, x=1.0, y=0.0, z=1.6)  # 1920 x 1080, hfov 70 deg
    ahead = np.array([11.0, 0.0, 1.6])
    edge_right = np.array([11.0, -10.0 * math.tan(math.radians(35.0)), 1.6])  # -y is the camera's right
    below = np.array([11.0, 0.0, 0.6])
    uv, depth = cam.project(np.stack([ahead, edge_right, below]))
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0])
    np.testing.assert_allclose(uv[0], [960.0, 540.0])
    np.testing.assert_allclose(uv[1], [1920.0, 540.0])
    np.testing.assert_allclose(uv[2], [960.0, 540.0 + cam.focal * 1.0 / 10.0])  # lower point: larger v


def test_a_left_camera_sees_forward_on_its_image_right():
    cam = Rig().camera("L1")  # looks along +y
    uv, depth = cam.project(np.array([[cam.x + 1.0, 10.0, cam.z], [cam.x - 1.0, 10.0, cam.z]]))
    assert np.all(depth > 0)
    assert uv[0, 0] > 960 > uv[1, 0]


def test_cam_from_ego_matches_project():
    cam = Rig().camera("R2")
    p = np.array([-8.0, -6.0, 0.5])
    hom = cam.cam_from_ego @ np.r_[p, 1.0]
    uv, depth = cam.project(p)
    assert hom[2] == pytest.approx(depth)
    np.testing.assert_allclose((cam.K @ hom[:3])[:2] / hom[2], uv)


def test_rig_covers_the_full_circle():
    rig = Rig()
    for az in np.radians(np.arange(-180, 180, 2.5)):
        seen = False
        for cam in rig.cameras:
            uv, depth = cam.project(np.array([30 * math.cos(az), 30 * math.sin(az), cam.z]))
            seen |= bool(depth > 0 and 0 <= uv[0] <= cam.width)
        assert seen, f"azimuth {math.degrees(az)} deg is seen by no camera"


def test_overrides_and_bad_rigs():
    rig = Rig().with_camera("F0", hfov=math.radians(60.0), width=1280, height=720)
    assert rig.camera("F0").width == 1280 and rig.camera("L0").width == 1920
    with pytest.raises(ValueError, match="unique"):
        Rig((Camera("F0", 0.0), Camera("F0", 1.0)))
    with pytest.raises(ValueError, match="hfov"):
        Camera("X", 0.0, hfov=math.pi)
    with pytest.raises(KeyError, match="Z9"):
        Rig().camera("Z9")
