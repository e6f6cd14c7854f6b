"""Path guides: the geometry (control/guide.py), the band spring, the document's ``shapes``."""

from __future__ import annotations

import math

import pytest
from brakebench.control.experiment import ExperimentError, parse_experiment, parse_shape
from brakebench.control.guide import Arc, Polyline, length_m, nearest, point_at
from brakebench.control.scene import desired_force_tuple, guide_force
from hypothesis import assume, given, settings
from hypothesis import strategies as st

coord = st.floats(-0.5, 0.5, allow_nan=False)
points = st.lists(st.tuples(coord, coord), min_size=2, max_size=8)
arcs = st.builds(lambda cx, cy, r, a0, sweep: Arc((cx, cy), r, a0, a0 + sweep),
                 coord, coord, st.floats(1e-3, 0.5), st.floats(-7, 7),
                 st.one_of(st.floats(-2 * math.pi, -1e-3), st.floats(1e-3, 2 * math.pi),
                           st.just(2 * math.pi), st.just(-2 * math.pi)))


def _polyline(pts):
    out = [pts[0]]
    for q in pts[1:]:
        if math.dist(q, out[-1]) > 1e-6:
            out.append(q)
    assume(len(out) >= 2)
    return Polyline(tuple(out))


@settings(max_examples=300, deadline=None)
@given(path=st.one_of(points.map(_polyline), arcs), x=coord, y=coord)
def test_nearest_is_nearest_unit_tangent_and_s_in_range(path, x, y):
    n = nearest(path, x, y)
    total = length_m(path)
    assert -1e-12 <= n.s_m <= total * (1 + 1e-9) + 1e-12
    assert math.isclose(math.hypot(n.tx, n.ty), 1.0, rel_tol=1e-9)
    assert math.isclose(n.dist_m, math.hypot(x - n.px_m, y - n.py_m), abs_tol=1e-12)
    # the point at s is the nearest point, and no sampled point of the path is nearer
    px, py = point_at(path, n.s_m)
    assert math.hypot(px - n.px_m, py - n.py_m) < 1e-9 + 1e-9 * total
    for k in range(201):
        qx, qy = point_at(path, total * k / 200)
        assert n.dist_m <= math.hypot(x - qx, y - qy) + 1e-9
    # the tangent is the direction of increasing s (on one side at least: a vertex may lie
    # within ds, where a polyline may fold back)
    ds = 1e-6 * max(total, 1e-3)
    ax, ay = point_at(path, min(total, n.s_m + ds))
    bx, by = point_at(path, max(0.0, n.s_m - ds))
    assert (ax - px) * n.tx + (ay - py) * n.ty > 0.0 or (px - bx) * n.tx + (py - by) * n.ty > 0.0


def test_polyline_vertex_tie_takes_the_later_segment_and_arc_senses():
    pl = Polyline(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)))
    n = nearest(pl, 2.0, -1.0)  # equidistant from both segments' common vertex
    assert (n.px_m, n.py_m) == (1.0, 0.0) and (n.tx, n.ty) == (0.0, 1.0) and n.s_m == 1.0
    ccw = Arc((0.0, 0.0), 1.0, 0.0, math.pi / 2)
    cw = Arc((0.0, 0.0), 1.0, math.pi / 2, 0.0)
    a, b = nearest(ccw, 2.0, 2.0), nearest(cw, 2.0, 2.0)
    assert math.isclose(a.s_m, math.pi / 4) and math.isclose(b.s_m, math.pi / 4)
    assert a.tx < 0 < a.ty and b.tx > 0 > b.ty  # opposite senses
    # beyond the ends: the nearer end point
    assert math.isclose(nearest(ccw, 1.0, -0.1).s_m, 0.0, abs_tol=1e-12)
    assert math.isclose(nearest(ccw, -0.1, 1.0).s_m, math.pi / 2)
    full = Arc((0.0, 0.0), 0.5, 1.0, 1.0 + 2 * math.pi)
    assert math.isclose(length_m(full), math.pi) and nearest(full, 0.0, 0.0).dist_m == 0.5


GUIDE = parse_shape({"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 1e4,
                     "damping_ns_per_m": 50.0,
                     "path": {"kind": "polyline", "points_m": [[0.2, 0.0], [0.3, 0.0]]}})


def test_band_is_free_and_the_spring_pulls_back_to_the_band_edge():
    assert guide_force(GUIDE, 0.25, 0.0019)[:2] == (0.0, 0.0)
    assert guide_force(GUIDE, 0.25, 0.002)[:2] == (0.0, 0.0)  # on the edge: at rest
    fx, fy, pen = guide_force(GUIDE, 0.25, 0.003)
    assert math.isclose(pen, 0.001) and fx == 0.0 and math.isclose(fy, -10.0)
    fx, fy, _ = guide_force(GUIDE, 0.25, -0.003)
    assert math.isclose(fy, 10.0)
    # past the end: toward the end point, along the line to it
    fx, fy, pen = guide_force(GUIDE, 0.305, 0.0)
    assert math.isclose(pen, 0.003) and math.isclose(fx, -30.0) and abs(fy) < 1e-12
    # the damper resists moving outward, and never pushes out when moving in fast
    assert math.isclose(guide_force(GUIDE, 0.25, 0.003, 0.0, 0.1)[1], -15.0)
    assert guide_force(GUIDE, 0.25, 0.003, 0.0, -1.0)[1] == 0.0
    # with a wall: the forces add, and the penetration is the deepest
    fx, fy, pen, contact = desired_force_tuple((), 0.25, 0.003, shapes=(GUIDE,))
    assert contact and math.isclose(fy, -10.0) and math.isclose(pen, 0.001)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(0.15, 0.35), y=st.floats(-0.02, 0.02), dy=st.floats(-1e-7, 1e-7))
def test_guide_force_continuous(x, y, dy):
    a = guide_force(GUIDE, x, y)
    b = guide_force(GUIDE, x, y + dy)
    assert math.hypot(a[0] - b[0], a[1] - b[1]) <= 1e4 * 2.1e-7 + 1e-9


@pytest.mark.parametrize("shape,field", [
    ({"kind": "circle"}, "shapes[0].kind"),
    ({"kind": "guide", "band_m": -1, "stiffness_n_per_m": 1,
      "path": {"kind": "polyline", "points_m": [[0, 0], [1, 0]]}}, "shapes[0].band_m"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1e9,
      "path": {"kind": "polyline", "points_m": [[0, 0], [1, 0]]}}, "shapes[0].stiffness_n_per_m"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1,
      "path": {"kind": "polyline", "points_m": [[0, 0], [0, 0]]}}, "shapes[0].path.points_m[1]"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1,
      "path": {"kind": "polyline", "points_m": [[0, 0]]}}, "shapes[0].path.points_m"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1,
      "path": {"kind": "arc", "center_m": [0, 0], "radius_m": 0.1, "start_rad": 0,
               "end_rad": 7}}, "shapes[0].path.end_rad"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1,
      "path": {"kind": "arc", "center_m": [0, float("nan")], "radius_m": 0.1, "start_rad": 0,
               "end_rad": 1}}, "shapes[0].path.center_m"),
    ({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1}, "shapes[0].path"),
])
def test_bad_shapes_name_the_field(shape, field):
    with pytest.raises(ExperimentError) as e:
        parse_experiment({"shapes": [shape]})
    assert e.value.field == field


def test_shapes_count_with_walls_and_make_the_scene_rigid():
    wall = {"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}
    g = {"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1, "id": "g1",
         "path": {"kind": "arc", "center_m": [0, 0], "radius_m": 0.1, "start_rad": 0,
                  "end_rad": -1}}
    with pytest.raises(ExperimentError) as e:
        parse_experiment({"walls": [wall] * 10, "shapes": [g] * 7, "duration_s": 1})
    assert e.value.field == "shapes"
    exp = parse_experiment({"walls": [wall] * 10, "shapes": [g] * 6, "duration_s": 1})
    assert len(exp.shapes) == 6 and exp.fidelity.level == "rigid"
    assert parse_experiment({"shapes": [g], "duration_s": 1}).fidelity.level == "rigid"
    with pytest.raises(ExperimentError, match="kinematic cannot display"):
        parse_experiment({"shapes": [g], "fidelity": "kinematic", "duration_s": 1})
