"""Pure geometry: frames, wraps and charts agree with each other."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from formation_env import geometry as G

coord = st.floats(-5, 5, allow_nan=False)
angle = st.floats(-20, 20, allow_nan=False)


@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_angle_is_in_the_half_open_interval_and_equivalent(a):
    w = G.wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-6)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-6)


def test_wrap_angle_tie_break_is_plus_pi():
    assert G.wrap_angle(-math.pi) == math.pi
    assert G.wrap_angle(math.pi) == math.pi
    assert G.wrap_angle(3 * math.pi) == math.pi


@given(coord, coord, angle, st.floats(0.0, 0.2))
def test_output_point_round_trip(x, y, th, d):
    px, py = G.output_point(x, y, th, d)
    assert math.hypot(px - x, py - y) == pytest.approx(d, abs=1e-12)
    cx, cy = G.centre_from_output_point(px, py, th, d)
    assert (cx, cy) == pytest.approx((x, y), abs=1e-9)


@given(coord, coord, coord, coord, angle)
def test_frames_are_inverse(x, y, ox, oy, th):
    fx, fy = G.to_frame(x, y, ox, oy, th)
    assert G.from_frame(fx, fy, ox, oy, th) == pytest.approx((x, y), abs=1e-9)
    assert math.hypot(fx, fy) == pytest.approx(math.hypot(x - ox, y - oy), abs=1e-9)


@given(angle, st.floats(0.01, 0.1), st.floats(-1, 1), st.floats(-5, 5))
def test_output_jacobian_maps_inputs_to_output_point_velocity(th, d, v, w):
    (a, b), (c, e) = G.output_jacobian(th, d)
    assert a * e - b * c == pytest.approx(d)
    h = 1e-6
    x1, y1, t1 = G.unicycle_arc(0.0, 0.0, th, v, w, h)
    p0 = G.output_point(0.0, 0.0, th, d)
    p1 = G.output_point(x1, y1, t1, d)
    assert (p1[0] - p0[0]) / h == pytest.approx(a * v + b * w, abs=1e-4)
    assert (p1[1] - p0[1]) / h == pytest.approx(c * v + e * w, abs=1e-4)


@given(coord, coord, angle, coord, coord)
def test_desired_one_parent_has_the_desired_chart(rx, ry, th, ox, oy):
    if math.hypot(ox, oy) < 1e-3:
        return
    px, py = G.desired_one_parent(rx, ry, math.cos(th), math.sin(th), ox, oy)
    l, psi = G.chart_one_parent(px, py, rx, ry, th)
    assert l == pytest.approx(math.hypot(ox, oy), abs=1e-9)
    assert G.wrap_angle(psi - math.atan2(oy, ox)) == pytest.approx(0.0, abs=1e-7)


@given(coord, coord, coord, coord, coord, coord, coord, coord)
def test_desired_two_parents_has_the_desired_chart_and_is_rotation_invariant(ax, ay, bx, by, oax, oay, obx, oby):
    if math.hypot(bx - ax, by - ay) < 1e-2 or math.hypot(oax - obx, oay - oby) < 1e-2 or math.hypot(obx, oby) < 1e-2:
        return
    px, py = G.desired_two_parents(ax, ay, bx, by, oax, oay, obx, oby)
    l, psi = G.chart_two_parents(px, py, ax, ay, bx, by)
    psi_des = math.atan2(oby, obx) - math.atan2(oay - oby, oax - obx)
    assert l == pytest.approx(math.hypot(obx, oby), abs=1e-9)
    assert G.wrap_angle(psi - psi_des) == pytest.approx(0.0, abs=1e-7)


def test_desired_two_parents_in_formation_is_the_desired_point():
    # parents exactly in formation: the desired point is the formation's
    p1, p2 = (-0.433, 0.25), (-0.433, -0.25)
    assert G.desired_two_parents(0, 0, *p1, p2[0], p2[1], p2[0] - p1[0], p2[1] - p1[1]) == pytest.approx(p2)


def test_overlapping_pair():
    assert G.overlapping_pair([(0, 0), (1, 0), (1.05, 0)], 0.1) == (1, 2, pytest.approx(0.05))
    assert G.overlapping_pair([(0, 0), (1, 0)], 0.1) is None
