"""Scene primitives (control/shapes.py, control/scene.py): F_d continuity, contact, direction,
corners of walls, and every controller kept passive and within limits on every primitive."""

from __future__ import annotations

import math

import pytest
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.experiment import ExperimentError, parse_experiment, parse_wall
from brakebench.control.guide import nearest
from brakebench.control.passive import ControlParams
from brakebench.control.scene import contact, desired_force, desired_force_tuple
from brakebench.control.shapes import Circle, Guide, Polygon, parse_shape, shape_doc
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from support.controllers import pose_angles
from support.shapes import DESIGN, SIDES, near_shapes, reach

K = 1e5
coord = st.floats(0.1, 0.5)
point = st.tuples(coord, st.floats(-0.2, 0.25))
small = st.floats(-1e-4, 1e-4)
deltas = st.tuples(small, small)
sides = SIDES


@st.composite
def circles(draw, damping=False):
    return parse_shape({"kind": "circle", "center_m": list(draw(point)),
                        "radius_m": draw(st.floats(0.01, 0.1)), "side": draw(sides),
                        "stiffness_n_per_m": K,
                        "damping_ns_per_m": draw(st.floats(0, 50)) if damping else 0.0})


@st.composite
def polygons(draw, side=None, damping=False):
    c = draw(point)
    r = draw(st.floats(0.02, 0.1))
    n = draw(st.integers(3, 8))
    gaps = draw(st.lists(st.floats(0.1, 1.0), min_size=n, max_size=n))
    tot = sum(gaps)
    a0 = draw(st.floats(0, 2 * math.pi))
    angs, a = [], a0
    for g in gaps:
        angs.append(a)
        a += 2 * math.pi * g / tot
    assume(all(2 * math.pi * g / tot < math.pi - 0.05 for g in gaps))
    vs = [[c[0] + r * math.cos(t), c[1] + r * math.sin(t)] for t in angs]
    if draw(st.booleans()):
        vs.reverse()  # either winding
    return parse_shape({"kind": "polygon", "vertices_m": vs,
                        "side": side or draw(sides), "stiffness_n_per_m": K,
                        "damping_ns_per_m": draw(st.floats(0, 50)) if damping else 0.0})


@st.composite
def guides(draw, damping=False):
    if draw(st.booleans()):
        pts = [list(draw(point)) for _ in range(draw(st.integers(2, 5)))]
        for a, b in zip(pts, pts[1:], strict=False):
            assume(math.dist(a, b) > 5e-3)
        path = {"kind": "polyline", "points_m": pts}
    else:
        a = draw(st.floats(-3, 3))
        path = {"kind": "arc", "center_m": list(draw(point)),
                "radius_m": draw(st.floats(0.02, 0.1)), "start_rad": a,
                "end_rad": a + draw(st.floats(-2 * math.pi, 2 * math.pi))}
        assume(abs(path["end_rad"] - a) > 0.05)
    return parse_shape({"kind": "guide", "path": path, "band_m": draw(st.floats(0, 0.01)),
                        "stiffness_n_per_m": K,
                        "damping_ns_per_m": draw(st.floats(0, 50)) if damping else 0.0})


def _f(s, p):
    fx, fy, *_ = s.contact(*p)
    return fx, fy


def _dist(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1])


def _shift(p, d):
    return (p[0] + d[0], p[1] + d[1])


# ------------------------------------------------------------------ contact and direction

@settings(max_examples=300, deadline=None)
@given(s=st.one_of(circles(), polygons(), guides()), p=point)
def test_zero_outside_contact_and_nonzero_inside(s, p):
    fx, fy, pen, nx, ny = s.contact(*p)
    assert math.isclose(math.hypot(nx, ny), 1.0, rel_tol=1e-9)
    if pen <= 0.0:
        assert (fx, fy) == (0.0, 0.0)
    else:
        if isinstance(s, Polygon) and s.side == "outside" and _active_edges(s, p, pen) > 2:
            return  # deep among three edges or more, their normals may cancel (docstring)
        assert math.hypot(fx, fy) > 0.0
        # the force pushes along the contact normal it reports
        assert fx * nx + fy * ny > 0.0
        assert abs(fx * ny - fy * nx) <= 1e-9 * math.hypot(fx, fy) + 1e-9


@settings(max_examples=300, deadline=None)
@given(s=circles(), p=point)
def test_circle_points_out_of_an_obstacle_and_into_an_enclosure(s, p):
    fx, fy, pen, _, _ = s.contact(*p)
    d = _dist(p, s.center_m)
    assert math.isclose(pen, (s.radius_m - d) if s.side == "outside" else (d - s.radius_m),
                        abs_tol=1e-15)
    radial = fx * (p[0] - s.center_m[0]) + fy * (p[1] - s.center_m[1])
    assert (radial >= 0.0) if s.side == "outside" else (radial <= 0.0)
    assert math.isclose(math.hypot(fx, fy), K * max(pen, 0.0), rel_tol=1e-9, abs_tol=1e-9)


def _active_edges(poly, p, phi):
    return sum(-((p[0] - ax) * nx + (p[1] - ay) * ny) < 2 * phi
               for ax, ay, _, _, nx, ny, _ in poly.edges)


def _inside(poly, p):
    return all((p[0] - ax) * nx + (p[1] - ay) * ny <= 0 for ax, ay, _, _, nx, ny, _ in poly.edges)


@settings(max_examples=300, deadline=None)
@given(s=polygons(side="inside"), p=point)
def test_polygon_enclosure_pulls_to_the_nearest_feature(s, p):
    fx, fy, pen, _, _ = s.contact(*p)
    if _inside(s, p):
        assert (fx, fy) == (0.0, 0.0) and pen <= 0.0
        return
    # F_d = k (q − p), q the nearest boundary point: no boundary sample is nearer than q
    q = (p[0] + fx / K, p[1] + fy / K)
    samples = []
    vs = s.vertices_m
    for i in range(len(vs)):
        a, b = vs[i], vs[(i + 1) % len(vs)]
        samples += [(a[0] + (b[0] - a[0]) * t / 50, a[1] + (b[1] - a[1]) * t / 50)
                    for t in range(51)]
    assert _dist(p, q) <= min(_dist(p, x) for x in samples) + 1e-12
    cx = sum(v[0] for v in vs) / len(vs)
    cy = sum(v[1] for v in vs) / len(vs)
    assert fx * (cx - p[0]) + fy * (cy - p[1]) > 0.0  # into the enclosure


@settings(max_examples=300, deadline=None)
@given(s=polygons(side="outside"), p=point)
def test_polygon_obstacle_pushes_out(s, p):
    fx, fy, pen, _, _ = s.contact(*p)
    if not _inside(s, p):
        assert (fx, fy) == (0.0, 0.0) and pen <= 0.0
        return
    depths = [-((p[0] - ax) * nx + (p[1] - ay) * ny) for ax, ay, _, _, nx, ny, _ in s.edges]
    phi = min(depths)
    assert math.isclose(pen, phi, abs_tol=1e-15)
    assert math.hypot(fx, fy) <= K * phi * (1 + 1e-9)
    near = s.edges[depths.index(phi)]
    if sum(d < 2 * phi for d in depths) <= 2:  # near one edge or one vertex
        assert fx * near[4] + fy * near[5] >= -1e-9 * K * phi
    if sorted(depths)[1] >= 2 * phi:  # only one edge near: a wall along its normal
        assert math.isclose(fx, K * phi * near[4], abs_tol=1e-6)
        assert math.isclose(fy, K * phi * near[5], abs_tol=1e-6)


@settings(max_examples=300, deadline=None)
@given(s=guides(), p=point)
def test_guide_pulls_back_to_the_band(s, p):
    fx, fy, pen, _, _ = s.contact(*p)
    nr = nearest(s.path, *p)
    assert math.isclose(pen, nr.dist_m - s.band_m, abs_tol=1e-15)
    if pen > 1e-12:  # (on the path itself the direction is rounding)
        assert math.isclose(math.hypot(fx, fy), K * pen, rel_tol=1e-9)
        assert fx * (nr.px_m - p[0]) + fy * (nr.py_m - p[1]) > 0.0  # toward the path
        # the handle pulled by F_d/k lands on the band edge
        land = (p[0] + fx / K, p[1] + fy / K)
        assert math.isclose(_dist(land, (nr.px_m, nr.py_m)), s.band_m, abs_tol=1e-12)


@settings(max_examples=300, deadline=None)
@given(s=guides(), p=point)
def test_guide_fast_nearest_is_guide_nearest(s, p):
    qx, qy, d, dx, dy = s._nearest_point(*p)
    assert math.isclose(math.hypot(dx, dy), d, rel_tol=1e-12, abs_tol=1e-150)  # d² underflows
    nr = nearest(s.path, *p)
    assert (qx, qy) == (nr.px_m, nr.py_m) or math.isclose(d, nr.dist_m, abs_tol=1e-15)
    assert math.isclose(d, nr.dist_m, rel_tol=1e-12, abs_tol=1e-15)


# ------------------------------------------------------------------ continuity

@settings(max_examples=400, deadline=None)
@given(s=circles(), p=point, d=deltas)
def test_circle_force_is_lipschitz(s, p, d):
    assume(_dist(p, s.center_m) > s.radius_m / 2)  # the centre of an obstacle has no normal
    assert _dist(_f(s, p), _f(s, _shift(p, d))) <= 3 * K * math.hypot(*d) + 1e-9


@settings(max_examples=400, deadline=None)
@given(s=polygons(side="inside"), p=point, d=deltas)
def test_polygon_enclosure_force_is_k_lipschitz_across_vertex_regions(s, p, d):
    """k (q(p) − p): the projection on a convex set is non-expansive, so vertex regions, edge
    regions and the boundary between them join without a jump."""
    assert _dist(_f(s, p), _f(s, _shift(p, d))) <= K * math.hypot(*d) * (1 + 1e-9) + 1e-9


@settings(max_examples=400, deadline=None)
@given(s=polygons(side="outside"), p=point, d=deltas)
def test_polygon_obstacle_force_is_lipschitz(s, p, d):
    n = len(s.edges)
    assert _dist(_f(s, p), _f(s, _shift(p, d))) <= (1 + 6 * n) * K * math.hypot(*d) + 1e-9


@settings(max_examples=200, deadline=None)
@given(s=polygons(side="outside"), i=st.integers(0, 7), depth=st.floats(1e-6, 2e-3),
       frac=st.floats(1e-6, 1e-4))
def test_polygon_obstacle_no_jump_across_a_vertex_bisector(s, i, depth, frac):
    """The nearest edge flips on the bisector at a vertex; F_d turns, it does not jump."""
    eps = frac * depth
    e = s.edges[i % len(s.edges)]
    prev = s.edges[(i - 1) % len(s.edges)]
    vx, vy = e[0], e[1]  # the vertex between edge i−1 and edge i
    bx, by = -(e[4] + prev[4]), -(e[5] + prev[5])  # inward bisector
    bn = math.hypot(bx, by)
    bx, by = bx / bn, by / bn
    p = (vx + depth * bx, vy + depth * by)
    a, b = _shift(p, (-by * eps, bx * eps)), _shift(p, (by * eps, -bx * eps))
    assert _dist(_f(s, a), _f(s, b)) <= (1 + 6 * len(s.edges)) * K * 2 * eps + 1e-9
    # whereas the nearest-edge normal alone would jump by k·φ·|n_i − n_{i−1}|
    assert _dist(_f(s, a), _f(s, b)) < 0.5 * K * depth * math.hypot(e[4] - prev[4], e[5] - prev[5])


@settings(max_examples=400, deadline=None)
@given(s=guides(), p=point, d=deltas)
def test_guide_force_continuous_where_the_nearest_point_is(s, p, d):
    q0 = nearest(s.path, *p)
    q1 = nearest(s.path, *_shift(p, d))
    dq = math.hypot(q0.px_m - q1.px_m, q0.py_m - q1.py_m)
    assert _dist(_f(s, p), _f(s, _shift(p, d))) <= 2 * K * (math.hypot(*d) + dq) * (1 + 1e-9)


@settings(max_examples=300, deadline=None)
@given(band=st.floats(0, 0.01), turn=st.floats(-2.5, 2.5), r=st.floats(0, 0.02),
       ang=st.floats(0, 1), d=deltas)
def test_guide_no_jump_at_band_edge_and_outer_side_of_a_vertex(band, turn, r, ang, d):
    """Around the convex (outer) side of a polyline vertex the nearest point runs from one
    segment to the vertex to the next: F_d is 2k-Lipschitz there, band edge included."""
    assume(abs(turn) > 0.05)
    v = (0.3, 0.0)
    a = (0.2, 0.0)
    b = (v[0] + 0.1 * math.cos(turn), 0.1 * math.sin(turn))
    g = Guide(parse_shape({"kind": "guide", "path": {"kind": "polyline", "points_m": [a, v, b]},
                           "band_m": band, "stiffness_n_per_m": K}).path, band, K)
    # the outer side: opposite the turn; angles between the two segments' outer normals
    side = -math.copysign(1.0, turn)
    phi0 = side * math.pi / 2
    phi = phi0 + ang * turn
    p = (v[0] + (band + r) * math.cos(phi), v[1] + (band + r) * math.sin(phi))
    assert _dist(_f(g, p), _f(g, _shift(p, d))) <= 2 * K * math.hypot(*d) * (1 + 1e-9) + 1e-9


# ------------------------------------------------------------------ walls: corners

def test_two_walls_corner_sums_the_penalties():
    w1 = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    w2 = parse_wall({"point_m": [0.0, 0.1], "normal": [0, -1], "stiffness_n_per_m": 2e5})
    sc = desired_force([w1, w2], 0.301, 0.102)
    assert math.isclose(sc.fx_n, -100.0) and math.isclose(sc.fy_n, -400.0)
    assert math.isclose(sc.max_penetration_m, 0.002) and sc.in_contact
    # in one wall only: that wall's spring alone
    sc = desired_force([w1, w2], 0.301, 0.05)
    assert math.isclose(sc.fx_n, -100.0) and sc.fy_n == 0.0


@settings(max_examples=300, deadline=None)
@given(a1=st.floats(-math.pi, math.pi), a2=st.floats(-math.pi, math.pi), p=point, d=deltas)
def test_corner_of_two_walls_any_angle_is_continuous_and_the_sum(a1, a2, p, d):
    walls = [parse_wall({"point_m": [0.3, 0.05], "normal": [math.cos(a), math.sin(a)],
                         "stiffness_n_per_m": K}) for a in (a1, a2)]
    f = desired_force_tuple(walls, *p)
    parts = [contact(w, *p) for w in walls]
    assert math.isclose(f[0], sum(c.fx_n for c in parts), abs_tol=1e-9)
    assert math.isclose(f[1], sum(c.fy_n for c in parts), abs_tol=1e-9)
    g = desired_force_tuple(walls, *_shift(p, d))
    assert math.hypot(f[0] - g[0], f[1] - g[1]) <= 2 * K * math.hypot(*d) * (1 + 1e-9) + 1e-9


def test_scene_mixes_walls_and_shapes_as_a_sum():
    w = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    c = Circle((0.3, 0.02), 0.01, "outside", 1e5)
    sc = desired_force([w, c], 0.301, 0.012)
    cc = c.contact(0.301, 0.012)
    assert math.isclose(sc.fx_n, -100.0 + cc[0]) and math.isclose(sc.fy_n, cc[1])
    assert math.isclose(sc.max_penetration_m, max(0.001, cc[2]))


def test_dampers_never_pull_in():
    for s in (Circle((0.3, 0.0), 0.02, "outside", 1e3, 1e3),
              Polygon(((0.28, -0.02), (0.32, -0.02), (0.32, 0.02), (0.28, 0.02)), "outside",
                      1e3, 1e3)):
        # leaving fast along +x at a point inside the shape near its +x side
        fx, fy, pen, nx, ny = s.contact(0.319, 0.0, 5.0, 0.0)
        assert pen > 0 and (fx, fy) == (0.0, 0.0)
        fx, _, _, _, _ = s.contact(0.319, 0.0, -1.0, 0.0)  # entering: more than the spring
        assert fx > 1e3 * 0.001


# ------------------------------------------------------------------ controllers

PARAMS = ControlParams(tau_max_nm=(0.7, 1.3, 0.4, 2.0))
omegas = st.lists(st.one_of(st.just(0.0), st.just(1e-12), st.floats(-5, 5)), min_size=4,
                  max_size=4)
forces = st.tuples(st.floats(-50, 50), st.floats(-50, 50))


@settings(max_examples=300, deadline=None)
@given(data=st.data(), p=reach, om=omegas, fh=forces,
       ctrl=st.sampled_from(["passive", "approximation", "coercive"]))
def test_every_controller_on_every_primitive_is_passive_and_within_limits(data, p, om, fh, ctrl):
    """Eq. (1a) on each primitive: a slipping brake's torque opposes its velocity; |τ| and
    the currents within their limits (as tests/unit/test_controllers.py checks for walls)."""
    got = pose_angles(DESIGN, p)
    assume(got is not None)
    scene = [data.draw(near_shapes(p)) for _ in range(data.draw(st.integers(1, 3)))]
    cfg = CycleConfig(DESIGN, ctrl, params=PARAMS, current_max_a=(0.5, 1.0, 0.3, 1.5))
    r = compute_cycle(cfg, scene, got[1].tolist(), om, fh)
    assert r.ok
    dec = r.decision
    for i in range(4):
        assert abs(dec.tau_nm[i]) <= PARAMS.tau_max_nm[i] * (1 + 1e-12)
        assert r.current_a[i] <= cfg.current_max_a[i]
        if abs(om[i]) > PARAMS.stick_speed_rad_per_s:
            assert dec.slip[i] and dec.tau_nm[i] * om[i] <= 0.0
    fd = desired_force_tuple(scene, *r.p_m, *r.v_m_per_s)
    assert r.fd_n == (fd[0], fd[1])


# ------------------------------------------------------------------ the experiment document

GOOD = {
    "circle": {"kind": "circle", "center_m": [0.35, 0.0], "radius_m": 0.02, "side": "outside",
               "stiffness_n_per_m": 1e5},
    "polygon": {"kind": "polygon", "vertices_m": [[0.3, 0], [0.34, 0], [0.32, 0.03]],
                "side": "inside", "stiffness_n_per_m": 1e5},
    "guide": {"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 1e4,
              "path": {"kind": "polyline", "points_m": [[0.25, 0.1], [0.35, 0.1]]}},
    "arc": {"kind": "guide", "band_m": 0.0, "stiffness_n_per_m": 1e4,
            "path": {"kind": "arc", "center_m": [0.3, 0.05], "radius_m": 0.04,
                     "start_rad": 0.0, "end_rad": -3.0}},
}


@pytest.mark.parametrize("name", sorted(GOOD))
def test_shapes_round_trip_through_the_document(name):
    exp = parse_experiment({"duration_s": 1.0, "shapes": [GOOD[name]]})
    assert exp.fidelity.level == "rigid"  # a scene with shapes needs brakes that can stop
    doc = exp.to_dict()["shapes"][0]
    assert parse_shape(doc) == exp.shapes[0]
    assert shape_doc(parse_shape(doc)) == doc


BAD = [
    (0, "circle", {"radius_m": 0.0}, "shapes[0].radius_m"),
    (0, "circle", {"radius_m": float("nan")}, "shapes[0].radius_m"),
    (0, "circle", {"center_m": [0.3, 3.0]}, "shapes[0].center_m"),
    (0, "circle", {"side": "above"}, "shapes[0].side"),
    (0, "circle", {"stiffness_n_per_m": 1e9}, "shapes[0].stiffness_n_per_m"),
    (0, "circle", {"damping_ns_per_m": -1}, "shapes[0].damping_ns_per_m"),
    (0, "circle", {"kind": "blob"}, "shapes[0].kind"),
    (0, "circle", {"colour": "red"}, "shapes[0].colour"),
    (0, "polygon", {"vertices_m": [[0, 0], [1, 0]]}, "shapes[0].vertices_m"),
    (0, "polygon", {"vertices_m": [[0, 0], [0.1, 0], [0.1, 0.1], [0.05, 0.02], [0, 0.1]]},
     "shapes[0].vertices_m"),
    (0, "polygon", {"vertices_m": [[0, 0], [0.1, 0], [0.2, 0]]}, "shapes[0].vertices_m"),
    (0, "polygon", {"vertices_m": [[0, 0], [0.1, 0], [0.1, "x"]]}, "shapes[0].vertices_m[2]"),
    (0, "guide", {"band_m": 1.0}, "shapes[0].band_m"),
    (0, "guide", {"path": {"kind": "spline"}}, "shapes[0].path.kind"),
    (0, "guide", {"path": {"kind": "polyline", "points_m": [[0.1, 0.1], [0.1, 0.1]]}},
     "shapes[0].path.points_m[1]"),
    (0, "guide", {"path": {"kind": "polyline", "points_m": [[0.1, 0.1]]}},
     "shapes[0].path.points_m"),
    (0, "arc", {"path": {"kind": "arc", "center_m": [0, 0], "radius_m": 0.1, "start_rad": 0,
                         "end_rad": 7.0}}, "shapes[0].path.end_rad"),
    (0, "arc", {"path": {"kind": "arc", "center_m": [0, 0], "radius_m": -0.1, "start_rad": 0,
                         "end_rad": 1.0}}, "shapes[0].path.radius_m"),
]


@pytest.mark.parametrize(("i", "base", "change", "field"), BAD)
def test_bad_shapes_name_the_field(i, base, change, field):
    doc = {**GOOD[base], **change}
    with pytest.raises(ExperimentError) as ei:
        parse_experiment({"duration_s": 1.0, "shapes": [doc]})
    assert ei.value.field == field


def test_at_most_sixteen_primitives_counting_walls():
    wall = {"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5}
    ok = parse_experiment({"duration_s": 1.0, "walls": [wall] * 6, "shapes": [GOOD["circle"]] * 10})
    assert len(ok.scene) == 16
    with pytest.raises(ExperimentError) as ei:
        parse_experiment({"duration_s": 1.0, "walls": [wall] * 7, "shapes": [GOOD["circle"]] * 10})
    assert ei.value.field == "shapes" and "16" in str(ei.value)
    with pytest.raises(ExperimentError, match="kinematic cannot display"):
        parse_experiment({"duration_s": 1.0, "shapes": [GOOD["circle"]],
                          "fidelity": {"level": "kinematic"}})


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_polygon_on_its_boundary_within_rounding_is_touching(side):
    """A point on an edge whose signed distance rounds above zero while its projection is the
    point itself: touching (no force, a unit normal), not a division by zero."""
    poly = parse_shape({"kind": "polygon", "side": side, "stiffness_n_per_m": K,
                        "vertices_m": [[0.15, 0.125], [0.103125, 0.1520632938682637],
                                       [0.103125, 0.0979367061317363]]})
    hits = 0
    for i in range(3):
        ax, ay, ex, ey, *_ = poly.edges[i]
        for j in range(1, 200):
            t = j / 200
            p = (ax + t * ex, ay + t * ey)
            fx, fy, pen, nx, ny = poly.contact(*p)
            assert math.isclose(math.hypot(nx, ny), 1.0, rel_tol=1e-9)
            assert abs(pen) < 1e-15 and math.hypot(fx, fy) <= K * 1e-15
            hits += 1
    assert hits == 597
