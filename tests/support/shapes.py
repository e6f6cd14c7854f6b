"""Helpers for the shape tests: the design, poses in reach, a primitive near a point."""

from __future__ import annotations

import math

from brakebench.control.design import load_design
from brakebench.control.shapes import parse_shape
from hypothesis import strategies as st

DESIGN = load_design("after")
SIDES = st.sampled_from(["outside", "inside"])
reach = st.tuples(st.floats(0.15, 0.42), st.floats(-0.15, 0.25))


@st.composite
def near_shapes(draw, p, kinds=("circle", "polygon", "guide"), side=None):
    """A primitive of each kind whose surface passes near p (so p is often in contact);
    ``side`` fixes a circle's or polygon's side (None: either)."""
    kind = draw(st.sampled_from(kinds))
    sides = st.just(side) if side else SIDES
    off = draw(st.floats(-3e-3, 3e-3))
    ang = draw(st.floats(0, 2 * math.pi))
    r = draw(st.floats(0.01, 0.05))
    c = [p[0] - (r + off) * math.cos(ang), p[1] - (r + off) * math.sin(ang)]
    k = draw(st.floats(1e3, 1e7))
    if kind == "circle":
        doc = {"kind": "circle", "center_m": c, "radius_m": r, "side": draw(sides)}
    elif kind == "polygon":
        n = draw(st.integers(3, 6))
        a0 = draw(st.floats(0, 1))
        doc = {"kind": "polygon", "side": draw(sides),
               "vertices_m": [[c[0] + r * math.cos(a0 + 2 * math.pi * i / n),
                               c[1] + r * math.sin(a0 + 2 * math.pi * i / n)] for i in range(n)]}
    else:
        path = draw(st.sampled_from([
            {"kind": "arc", "center_m": c, "radius_m": r, "start_rad": 0.0,
             "end_rad": 2 * math.pi},
            {"kind": "polyline", "points_m": [[c[0] - r, c[1]], c, [c[0], c[1] + r]]}]))
        doc = {"kind": "guide", "path": path, "band_m": draw(st.floats(0, 2e-3))}
    return parse_shape({**doc, "stiffness_n_per_m": k,
                        "damping_ns_per_m": draw(st.floats(0, 100))})
