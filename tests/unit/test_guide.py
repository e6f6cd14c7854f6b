"""control/guide.py: nearest point, tangent, arc length of polylines and arcs."""

from __future__ import annotations

import math

import pytest
from brakebench.control.guide import Arc, Polyline, length_m, nearest, point_at, point_tangent_at
from hypothesis import assume, given, settings
from hypothesis import strategies as st

coord = st.floats(-0.5, 0.5)
point = st.tuples(coord, coord)


@st.composite
def polylines(draw):
    pts = draw(st.lists(point, min_size=2, max_size=6))
    for a, b in zip(pts, pts[1:], strict=False):
        assume(math.dist(a, b) > 1e-3)
    return Polyline(tuple(pts))


@st.composite
def arcs(draw):
    a = draw(st.floats(-7, 7))
    span = draw(st.one_of(st.floats(0.05, 2 * math.pi), st.floats(-2 * math.pi, -0.05),
                          st.just(2 * math.pi)))
    return Arc(draw(point), draw(st.floats(0.01, 0.3)), a, a + span)


paths = st.one_of(polylines(), arcs())


def _samples(path, n=400):
    L = length_m(path)
    return [point_at(path, L * i / n) for i in range(n + 1)]


@settings(max_examples=150, deadline=None)
@given(path=paths, q=point)
def test_nearest_is_no_farther_than_sampled_points(path, q):
    nr = nearest(path, *q)
    L = length_m(path)
    assert 0.0 <= nr.s_m <= L * (1 + 1e-12) + 1e-15
    assert math.isclose(math.hypot(nr.tx, nr.ty), 1.0, rel_tol=1e-12)
    assert math.isclose(nr.dist_m, math.hypot(q[0] - nr.px_m, q[1] - nr.py_m), abs_tol=1e-15)
    best = min(math.dist(q, s) for s in _samples(path))
    assert nr.dist_m <= best + 1e-12
    # the nearest point is the path point at its arc length, with the tangent there
    x, y, tx, ty = point_tangent_at(path, nr.s_m)
    assert math.isclose(x, nr.px_m, abs_tol=1e-9) and math.isclose(y, nr.py_m, abs_tol=1e-9)


@settings(max_examples=100, deadline=None)
@given(path=paths, s=st.floats(0, 1))
def test_tangent_is_the_derivative_of_point_at(path, s):
    L = length_m(path)
    h = 1e-7 * max(L, 1e-3)
    s = s * (L - 2 * h) + h
    x0, y0 = point_at(path, s - h)
    x1, y1 = point_at(path, s + h)
    _, _, tx, ty = point_tangent_at(path, s)
    if isinstance(path, Polyline):  # a vertex inside [s-h, s+h]: the chord turns there
        cum = 0.0
        for a, b in zip(path.points_m, path.points_m[1:], strict=False):
            cum += math.dist(a, b)
            assume(abs(cum - s) > 2 * h)
    assert math.isclose((x1 - x0) / (2 * h), tx, abs_tol=1e-4)
    assert math.isclose((y1 - y0) / (2 * h), ty, abs_tol=1e-4)


def test_point_at_clips_and_ties_pick_the_later_segment():
    pl = Polyline(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)))
    assert point_at(pl, -1.0) == (0.0, 0.0)
    assert point_at(pl, 5.0) == (1.0, 1.0)
    assert length_m(pl) == 2.0
    # (2, -1) is equidistant from the vertex along both segments' perpendiculars: nearest is
    # the vertex itself; the tangent is the later segment's
    nr = nearest(pl, 1.5, -0.5)
    assert (nr.px_m, nr.py_m) == (1.0, 0.0) and (nr.tx, nr.ty) == (0.0, 1.0)
    assert nr.s_m == 1.0
    # a point on the first segment's inside has the first segment's tangent
    assert nearest(pl, 0.5, 0.1)[2:4] == (1.0, 0.0)


@pytest.mark.parametrize("span", [math.pi / 2, -math.pi / 2])
def test_arc_direction_and_end_points(span):
    a = Arc((0.0, 0.0), 1.0, 0.0, span)
    assert math.isclose(length_m(a), math.pi / 2)
    sign = math.copysign(1.0, span)
    nr = nearest(a, 2.0, 0.0)  # beyond the start
    assert math.isclose(nr.px_m, 1.0) and abs(nr.py_m) < 1e-15 and nr.s_m == 0.0
    assert math.isclose(nr.ty, sign)  # counter-clockwise: +y at angle 0; clockwise: −y
    nr = nearest(a, 0.5, -sign * 2.0)  # outside the angular range: the nearer end (start)
    assert nr.s_m == 0.0
    nr = nearest(a, 0.0, sign * 3.0)
    assert math.isclose(nr.s_m, math.pi / 2) and math.isclose(nr.dist_m, 2.0)


def test_full_circle_arc_is_closed():
    a = Arc((0.0, 0.0), 0.5, 1.0, 1.0 + 2 * math.pi)
    for ang in (0.0, 1.0, 2.5, -2.0):
        nr = nearest(a, 0.7 * math.cos(ang), 0.7 * math.sin(ang))
        assert math.isclose(nr.dist_m, 0.2, abs_tol=1e-12)
