"""Oriented-box geometry: hand-worked cases, and agreement with shapely / brute force on random boxes."""

from __future__ import annotations

import math

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, Polygon

from boxplan.eval.metrics.geometry import (
    bearing_angle,
    box_corners,
    boxes_overlap,
    first_overlap_step,
    segment_intersects_box,
)

coord = st.floats(-10, 10, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
side = st.floats(0.3, 6.0, allow_nan=False)


def poly(pose, size) -> Polygon:
    return Polygon(box_corners(np.asarray(pose, float), size[0], size[1]))


def test_corners_are_front_left_rear_left_rear_right_front_right() -> None:
    c = box_corners(np.array([1.0, 2.0, math.pi / 2]), 4.0, 2.0)
    # heading +y: front is +y, left is -x
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)


def test_overlap_hand_cases() -> None:
    a = np.array([0.0, 0.0, 0.0])
    size = np.array([4.0, 2.0])
    assert boxes_overlap(a, size, np.array([3.9, 0.0, 0.0]), size)
    assert boxes_overlap(a, size, np.array([4.0, 0.0, 0.0]), size)  # touching counts
    assert not boxes_overlap(a, size, np.array([4.01, 0.0, 0.0]), size)
    # a 2 x 2 diamond off the box's front-left corner (2, 1), its side facing the corner at distance
    # r - 1: separated only along the diamond's own axes when r > 1
    for r, expected in ((1.05, False), (0.95, True)):
        centre = np.array([2.0 + r / math.sqrt(2), 1.0 + r / math.sqrt(2), math.pi / 4])
        assert bool(boxes_overlap(a, size, centre, np.array([2.0, 2.0]))) is expected


@settings(max_examples=300, deadline=None)
@given(coord, coord, angle, side, side, coord, coord, angle, side, side)
def test_overlap_matches_shapely(ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw) -> None:
    pa, pb = (ax, ay, ayaw), (bx, by, byaw)
    ours = bool(boxes_overlap(np.array(pa), np.array([al, aw]), np.array(pb), np.array([bl, bw])))
    a, b = poly(pa, (al, aw)), poly(pb, (bl, bw))
    if a.distance(b) > 1e-6 or a.intersection(b).area > 1e-6:  # away from exact contact
        assert ours == a.intersects(b)


@settings(max_examples=200, deadline=None)
@given(coord, coord, angle, side, side, coord, coord, coord, coord)
def test_segment_matches_shapely(bx, by, byaw, bl, bw, x0, y0, x1, y1) -> None:
    box = poly((bx, by, byaw), (bl, bw))
    seg = LineString([(x0, y0), (x1, y1)])
    ours = bool(segment_intersects_box(np.array([x0, y0]), np.array([x1, y1]), np.array([bx, by, byaw]), np.array([bl, bw])))
    if seg.distance(box) > 1e-6 or seg.intersection(box).length > 1e-6:
        assert ours == seg.intersects(box)


@settings(max_examples=150, deadline=None)
@given(
    coord, coord, angle, st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
    coord, coord, angle, st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
)  # fmt: skip
def test_first_overlap_step_matches_step_by_step(ax, ay, ayaw, adx, ady, bx, by, byaw, bdx, bdy) -> None:
    size_a, size_b = np.array([4.5, 2.0]), np.array([3.0, 1.5])
    k = int(first_overlap_step(
        np.array([ax, ay, ayaw]), size_a, np.array([adx, ady]),
        np.array([bx, by, byaw]), size_b, np.array([bdx, bdy]), 29,
    ))  # fmt: skip
    a, b = poly((ax, ay, ayaw), size_a), poly((bx, by, byaw), size_b)
    expected = 0
    for step in range(1, 30):
        pa, pb = affinity.translate(a, step * adx, step * ady), affinity.translate(b, step * bdx, step * bdy)
        if pa.intersects(pb):
            expected = step
            break
    # exact-contact steps may go either way; everything else must agree
    for step in {k, expected} - {0}:
        pa, pb = affinity.translate(a, step * adx, step * ady), affinity.translate(b, step * bdx, step * bdy)
        if pa.distance(pb) < 1e-6 and pa.intersection(pb).area < 1e-6:
            return
    assert k == expected


def test_first_overlap_step_closing_in() -> None:
    # ego 5 m long moving 1 m/step toward a stopped 5 m box whose centre is 10 m ahead:
    # centres must come within 5 m, i.e. after 5 steps (touching), so k = 5.
    k = first_overlap_step(
        np.array([0.0, 0.0, 0.0]), np.array([5.0, 2.0]), np.array([1.0, 0.0]),
        np.array([10.0, 0.0, 0.0]), np.array([5.0, 2.0]), np.array([0.0, 0.0]), 29,
    )  # fmt: skip
    assert int(k) == 5
    parallel = first_overlap_step(
        np.array([0.0, 0.0, 0.0]), np.array([5.0, 2.0]), np.array([1.0, 0.0]),
        np.array([10.0, 3.5, 0.0]), np.array([5.0, 2.0]), np.array([0.0, 0.0]), 29,
    )  # fmt: skip
    assert int(parallel) == 0


def test_bearing_angle() -> None:
    o = np.zeros(2)
    assert math.isclose(float(bearing_angle(o, np.float64(0.0), np.array([1.0, 1.0]))), math.pi / 4)
    assert math.isclose(float(bearing_angle(o, np.float64(0.0), np.array([-1.0, 0.0]))), math.pi)
    assert float(bearing_angle(o, np.float64(1.0), o)) == 0.0
    assert shapely.__version__ >= "2"
