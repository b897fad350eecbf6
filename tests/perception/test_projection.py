"""3D ego-frame boxes -> mosaic boxes: placement, rotation per cell, clipping, occlusion, classes."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.perception.classes import DetClass
from boxplan.perception.mosaic import Cell, Mosaic, MosaicConfig, Rotation, default_mosaic
from boxplan.perception.projection import ProjectionConfig, project_boxes, project_boxes_detailed
from boxplan.perception.rig import Camera, Rig

CAR, PEDESTRIAN, TRAFFIC_CONE, STATIC = 1, 6, 9, 11  # AgentType ids
M = default_mosaic()
F = M.rig.camera("F0").focal


def box(x, y, z=0.8, yaw=0.0, length=4.5, width=1.8, height=1.6, agent_type=CAR):
    return [x, y, z, yaw, length, width, height, agent_type]


def project_one(b, mosaic=M, config=None):
    p = project_boxes_detailed(np.array([b], dtype=np.float64), np.array([True]), mosaic, config)
    return p.features[0], bool(p.visible[0]), int(p.camera[0])


def cam(name):
    return M.rig.index(name)


def test_box_straight_ahead_lands_centred_in_the_front_cell():
    f, vis, c = project_one(box(20.0, 0.0))
    assert vis and c == cam("F0") and f[0] == DetClass.CAR
    x_tl, y_tl, w, h = f[1:].astype(np.float64)
    assert x_tl + w / 2 == pytest.approx(320.0, abs=1e-4)  # F0 cell spans x 213..427
    # By hand: the near face is 20 - 2.25 - 1.0 (mount) = 16.75 m ahead; half width 0.9 m; the roof is at
    # camera height (1.6 m) so the top edge sits on the horizon (v = 540), the bottom 1.6 m below.
    sx, sy = 214 / 1920, 213 / 1080
    assert w == pytest.approx(2 * F * 0.9 / 16.75 * sx, rel=1e-5)
    assert y_tl == pytest.approx(540 * sy, rel=1e-5)
    assert h == pytest.approx(F * 1.6 / 16.75 * sy, rel=1e-5)


def test_box_to_the_left_lands_in_a_left_cell_turned_counter_clockwise():
    # A pedestrian: tall in the camera image, so wide in the turned cell.
    f, vis, c = project_one(box(0.0, 8.0, z=0.9, length=0.6, width=0.6, height=1.8, agent_type=PEDESTRIAN))
    assert vis and c == cam("L1") and f[0] == DetClass.PEDESTRIAN
    x_tl, y_tl, w, h = f[1:]
    assert 0 <= x_tl and x_tl + w <= 213 and 213 <= y_tl and y_tl + h <= 427
    assert w > 3 * h
    # A car side-on: long in the image, so tall in the turned cell.
    f_car, _, c_car = project_one(box(0.0, 8.0))
    assert c_car == cam("L1") and f_car[4] > f_car[3]
    # Higher objects lie farther from the centre (left); forward objects lie higher up the mosaic.
    high, _, _ = project_one(box(0.0, 8.0, z=3.0, length=0.6, width=0.6, height=0.6))
    low, _, _ = project_one(box(0.0, 8.0, z=0.3, length=0.6, width=0.6, height=0.6))
    assert high[1] + high[3] < low[1]
    ahead, _, ca = project_one(box(1.0, 8.0, z=0.9, length=0.6, width=0.6, height=1.8, agent_type=PEDESTRIAN))
    behind, _, cb = project_one(box(-1.0, 8.0, z=0.9, length=0.6, width=0.6, height=1.8, agent_type=PEDESTRIAN))
    assert ca == cb == cam("L1") and ahead[2] + ahead[4] < behind[2]


def test_box_to_the_right_lands_in_a_right_cell_turned_clockwise():
    f, vis, c = project_one(box(0.0, -8.0, z=0.9, length=0.6, width=0.6, height=1.8, agent_type=PEDESTRIAN))
    assert vis and c == cam("R1")
    assert 427 <= f[1] and f[1] + f[3] <= 640 and 213 <= f[2] and f[2] + f[4] <= 427 and f[3] > 3 * f[4]
    high, _, _ = project_one(box(0.0, -8.0, z=3.0, length=0.6, width=0.6, height=0.6))
    low, _, _ = project_one(box(0.0, -8.0, z=0.3, length=0.6, width=0.6, height=0.6))
    assert high[1] > low[1] + low[3]  # higher: farther right, away from the centre


def test_box_behind_lands_in_the_rear_cell_upside_down():
    f, vis, c = project_one(box(-20.0, 0.0))
    assert vis and c == cam("B0")
    x_tl, y_tl, w, h = f[1:].astype(np.float64)
    assert 213 <= x_tl and x_tl + w <= 427 and 427 <= y_tl and y_tl + h <= 640
    assert x_tl + w / 2 == pytest.approx(320.0, abs=1e-4)
    # Upside down: the roof (at camera height, the horizon v = 540) is the box's *bottom* edge.
    assert y_tl + h == pytest.approx(427 + (1080 - 540) * 213 / 1080, rel=1e-6)
    high, _, _ = project_one(box(-20.0, 0.0, z=3.0, length=1, width=1, height=1))
    low, _, _ = project_one(box(-20.0, 0.0, z=0.5, length=1, width=1, height=1))
    assert high[2] > low[2] + low[4]  # higher objects lower in the image


def single_camera_mosaic(camera: Camera) -> Mosaic:
    return Mosaic(Rig((camera,)), MosaicConfig(cells=(Cell(camera.name, 1, 1, Rotation.NONE),)))


def test_box_behind_a_camera_is_dropped_and_one_straddling_it_is_clipped():
    m = single_camera_mosaic(Camera("F0", 0.0, x=0.0, y=0.0, z=1.6))
    assert not project_one(box(-10.0, 0.0), m)[1]
    assert not project_one(box(-3.0, 0.0, length=5.99), m)[1]  # ends 0.005 m behind the camera
    # A long trailer alongside, from 10 m behind to 10 m ahead, 4 m to the left: its visible part runs
    # from its front end to the image's left edge; its near-plane cut would project far off the image.
    f, vis, _ = project_one(box(0.0, 4.0, length=20.0, width=2.5, height=3.0, agent_type=4), m)
    assert vis
    x_tl, w = float(f[1]), float(f[3])
    assert x_tl == pytest.approx(213.0)  # clipped at the cell's (image's) left edge
    # Right edge: the front-right corner (10, 2.75) -> u = 960 - F * 2.75 / 10, in the 214-px cell.
    u_right = 960 - F * 2.75 / 10.0
    assert x_tl + w == pytest.approx(213 + u_right * 214 / 1920, rel=1e-6)


def reference_rects(b, mosaic):
    """Independent per-camera reference: the 8 corners and 12 edge crossings of the near plane in 3D."""
    x, y, z, yaw, length, w, h = b[:7]
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], float)
    rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    corners = np.array([x, y, z]) + (signs * [length / 2, w / 2, h / 2]) @ rot.T
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.sum(signs[i] != signs[j]) == 1]
    out = []
    for c, camera in enumerate(mosaic.rig.cameras):
        p = (corners - camera.position) @ camera.cam_from_ego_rotation.T
        pts = [q for q in p if q[2] >= 0.1]
        for i, j in edges:
            if (p[i, 2] - 0.1) * (p[j, 2] - 0.1) < 0:
                s = (0.1 - p[i, 2]) / (p[j, 2] - p[i, 2])
                pts.append(p[i] + s * (p[j] - p[i]))
        if not pts:
            continue
        pts = np.array(pts)
        uv = (camera.K @ (pts / pts[:, 2:]).T).T[:, :2]
        u0, v0 = np.clip(uv.min(0), 0, [camera.width, camera.height])
        u1, v1 = np.clip(uv.max(0), 0, [camera.width, camera.height])
        r = mosaic.camera_rect_to_mosaic(np.array(c), np.array([u0, v0, u1, v1]))
        area = max(r[2] - r[0], 0) * max(r[3] - r[1], 0)
        if area > 0:
            out.append((area, c, r))
    return out


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-40, 40), st.floats(-40, 40), st.floats(0.2, 4.0), st.floats(-math.pi, math.pi),
    st.floats(0.3, 15.0), st.floats(0.3, 3.0), st.floats(0.3, 4.0),
)
def test_matches_a_brute_force_reference(x, y, z, yaw, length, width, height):
    b = box(x, y, z, yaw, length, width, height)
    ref = reference_rects(b, M)
    f, vis, c = project_one(b, config=ProjectionConfig(min_size_px=0.0))
    if not ref:
        assert not vis
        return
    ref.sort(key=lambda t: -t[0])
    best_area, best_c, best_r = ref[0]
    if len(ref) > 1 and ref[1][0] > best_area * (1 - 1e-6):
        return  # a tie between cameras: either answer is right
    assert vis and c == best_c
    got = np.array([f[1], f[2], f[1] + f[3], f[2] + f[4]], dtype=np.float64)
    np.testing.assert_allclose(got, best_r, atol=2e-3)  # float32 features


def test_the_nearer_of_two_overlapping_objects_wins():
    near, far = box(20.0, 0.0), box(21.0, 0.0)  # IoU about 0.9 in the front cell
    for order in ([near, far], [far, near]):
        p = project_boxes_detailed(np.array(order), np.ones(2, bool))
        i_near = 0 if order[0] is near else 1
        assert p.visible[i_near] and not p.visible[1 - i_near] and p.occluded[1 - i_near]
        assert np.all(p.features[1 - i_near] == 0)
    # Side by side: both seen.
    _, vis = project_boxes(np.array([box(20.0, 2.5), box(20.0, -2.5)]), np.ones(2, bool))
    assert vis.all()


def test_an_object_wholly_behind_a_bigger_one_is_hidden_by_coverage():
    boxes = np.array([box(20.0, 0.0), box(30.0, 0.0)])  # IoU about 0.4, the far one fully covered
    assert project_boxes(boxes, np.ones(2, bool))[1].tolist() == [True, False]
    cfg = ProjectionConfig(occlusion_cover=None)
    assert project_boxes(boxes, np.ones(2, bool), config=cfg)[1].tolist() == [True, True]


def test_occlusion_is_per_step_and_invalid_or_classless_boxes_are_not_visible():
    # [N=3 agents, T=2 steps, 8]: agents 0 and 1 overlap at step 0 only; agent 2 is a static object.
    boxes = np.array([
        [box(20.0, 0.0), box(20.0, 0.0)],
        [box(21.0, 0.0), box(20.0, 6.0)],
        [box(10.0, -3.0, agent_type=STATIC), box(10.0, -3.0, agent_type=TRAFFIC_CONE, length=0.4, width=0.4, height=0.7, z=0.35)],
    ])
    valid = np.array([[True, True], [True, True], [True, False]])
    feats, vis = project_boxes(boxes, valid)
    assert feats.shape == (3, 2, 5) and feats.dtype == np.float32
    np.testing.assert_array_equal(vis, [[True, True], [False, True], [False, False]])
    # The same boxes laid out [T, N] with object_axis=1 give the transposed answer.
    feats_t, vis_t = project_boxes(boxes.swapaxes(0, 1), valid.T, object_axis=1)
    np.testing.assert_array_equal(vis_t, vis.T)
    np.testing.assert_array_equal(feats_t, feats.swapaxes(0, 1))


def test_far_and_tiny_boxes_are_not_visible():
    assert not project_one(box(400.0, 0.0))[1]
    assert project_one(box(60.0, 0.0))[1]


def test_empty_and_scalar_inputs():
    for shape in [(0, 21), (5, 0), (0,)]:
        feats, vis = project_boxes(np.zeros(shape + (8,)), np.zeros(shape, bool))
        assert feats.shape == shape + (5,) and vis.shape == shape
    feats, vis = project_boxes(np.array(box(20.0, 0.0)), np.array(True))
    assert feats.shape == (5,) and bool(vis)
    with pytest.raises(ValueError, match="object_axis"):
        project_boxes(np.zeros((2, 3, 8)), np.zeros((2, 3), bool), object_axis=2)


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match=r"boxes must be a \[\.\.\., 8\]"):
        project_boxes(np.zeros((3, 7)), np.ones(3, bool))
    with pytest.raises(ValueError, match=r"valid must be a bool array of shape \[3\]"):
        project_boxes(np.zeros((3, 8)), np.ones(4, bool))
    bad = np.array([box(10.0, 0.0), box(np.nan, 0.0)])
    with pytest.raises(ValueError, match="finite where valid"):
        project_boxes(bad, np.ones(2, bool))
    project_boxes(bad, np.array([True, False]))  # garbage where invalid is fine
    with pytest.raises(ValueError, match=r"\[0, 12\)"):
        project_boxes(np.array([box(10.0, 0.0, agent_type=13)]), np.ones(1, bool))
