"""Scene primitives beyond the half-plane wall: circle, convex polygon, path guide.

Each primitive gives, at the handle (x, y) moving at (vx, vy), the desired force F_d, the
penetration (> 0 in contact, ≤ 0 free: minus the distance to the surface or band edge) and the
contact normal n, the direction F_d pushes (unit):

* :class:`Circle` ``outside`` (an obstacle): pen = r − |p − c|, n = (p − c)/|p − c| (out of the
  disc; at the centre itself +x). ``inside`` (an enclosure): pen = |p − c| − r, n toward the centre.
* :class:`Polygon` ``inside`` (an enclosure): outside the polygon, pen = |p − q| with q the
  nearest boundary point (edge or vertex: nearest-feature), n = (q − p)/pen. F_d = k (q − p) is
  continuous, with Lipschitz constant k, also across vertex regions (the projection onto a convex
  set is non-expansive).
* :class:`Polygon` ``outside`` (an obstacle): inside it, let d_i be the depth below edge i's
  line and φ = min d_i the penetration. The force blends the normals of the edges that are
  nearly as near as the nearest: w_i = max(0, 2 − d_i/φ), u = Σ w_i n_i / Σ w_i,
  F_d = k φ u. Far from a vertex only the nearest edge has weight (F_d = k φ n_edge, a wall);
  crossing the bisector of a vertex the direction turns continuously instead of flipping from
  one edge normal to the other, so F_d has no jump anywhere inside (|F_d| ≤ k φ). Deep inside,
  where three edges or more are about as near (a small polygon's centre), their normals may
  cancel and F_d weakens; at the centre of a regular polygon it vanishes, as a circle's
  normal is undefined at its centre.
* :class:`Guide` (a virtual fixture along a :mod:`brakebench.control.guide` path): with d the
  distance to the nearest path point q and w the band half-width, pen = d − w; outside the band
  F_d = k (d − w) (q − p)/d pulls back to the band edge. F_d is continuous where the nearest path
  point is (the band edge, the outer side of a polyline vertex); on the inner bisector of a
  polyline vertex, or at an arc's centre, beyond the band, two path points are equally near and
  the direction of F_d flips.

Out of contact the penetration is minus the distance to the surface (or band edge), except
that a polygon obstacle farther away than its bounding circle reports minus the distance to
that circle (cheaper; still ≤ 0).

A damping ``c`` adds −c (v·n) along n, clipped so that no primitive pulls the handle in (as for
walls). Plain floats; every method runs once per primitive per control cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from brakebench import jit

from .errors import ExperimentError
from .guide import TWO_PI, Arc, Polyline, nearest
from .model.enums import SHAPE_KINDS, SIDES
from .model.limits import (
    BAND_RANGE_M,
    DAMPING_RANGE_NS_PER_M,
    MAX_POLYGON_VERTICES,
    POSITION_RANGE_M,
    RADIUS_RANGE_M,
    STIFFNESS_RANGE_N_PER_M,
)
from .model.path import parse_path, path_doc
from .model.validators import num, only, points
from .model.validators import point as _point

_scene = jit.interpreted("brakebench.control.kernels.scene")


_damped = _scene.damped  #: k·pen − c (v·n), clipped at 0


@dataclass(frozen=True, slots=True)
class Circle:
    center_m: tuple[float, float]
    radius_m: float
    side: str  #: "outside": an obstacle (keep out); "inside": an enclosure (keep in)
    stiffness_n_per_m: float
    damping_ns_per_m: float = 0.0

    def contact(self, x: float, y: float, vx: float = 0.0, vy: float = 0.0
                ) -> tuple[float, float, float, float, float]:
        """(fx, fy, penetration, nx, ny); see the module docstring."""
        return _scene.circle_contact(self.center_m[0], self.center_m[1], self.radius_m,
                                     self.side == "outside", self.stiffness_n_per_m,
                                     self.damping_ns_per_m, x, y, vx, vy)


def _edges(vertices) -> tuple[tuple[float, ...], ...]:
    """(ax, ay, ex, ey, nx, ny, len²) per edge, counter-clockwise, n the outward unit normal."""
    n = len(vertices)
    area2 = sum(vertices[i][0] * vertices[(i + 1) % n][1] - vertices[(i + 1) % n][0]
                * vertices[i][1] for i in range(n))
    vs = list(vertices) if area2 > 0 else list(reversed(vertices))
    out = []
    for i in range(n):
        ax, ay = vs[i]
        bx, by = vs[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        ln = math.hypot(ex, ey)
        out.append((ax, ay, ex, ey, ey / ln, -ex / ln, ex * ex + ey * ey))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Polygon:
    vertices_m: tuple[tuple[float, float], ...]  #: convex, 3..16 vertices, either winding
    side: str  #: "outside": an obstacle; "inside": an enclosure
    stiffness_n_per_m: float
    damping_ns_per_m: float = 0.0
    edges: tuple = field(default=(), compare=False, repr=False)
    bound: tuple = field(default=(), compare=False, repr=False)  #: centroid and circumradius

    def __post_init__(self) -> None:
        object.__setattr__(self, "edges", _edges(self.vertices_m))
        n = len(self.vertices_m)
        cx = sum(v[0] for v in self.vertices_m) / n
        cy = sum(v[1] for v in self.vertices_m) / n
        r = max(math.hypot(v[0] - cx, v[1] - cy) for v in self.vertices_m)
        object.__setattr__(self, "bound", (cx, cy, r))

    def contact(self, x: float, y: float, vx: float = 0.0, vy: float = 0.0
                ) -> tuple[float, float, float, float, float]:
        """(fx, fy, penetration, nx, ny); see the module docstring."""
        bx, by, br = self.bound
        return _scene.polygon_contact(self.edges, 0, len(self.edges), bx, by, br,
                                      self.side == "outside", self.stiffness_n_per_m,
                                      self.damping_ns_per_m, x, y, vx, vy)


@dataclass(frozen=True, slots=True)
class Guide:
    path: Polyline | Arc
    band_m: float  #: half-width of the tolerance band (F_d = 0 inside it)
    stiffness_n_per_m: float
    damping_ns_per_m: float = 0.0

    segments: tuple = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.path, Polyline):
            pts = self.path.points_m
            segs = []
            for (ax, ay), (bx, by) in zip(pts, pts[1:], strict=False):
                ex, ey = bx - ax, by - ay
                segs.append((ax, ay, ex, ey, 1.0 / (ex * ex + ey * ey)))
            object.__setattr__(self, "segments", tuple(segs))

    def _nearest_point(self, x: float, y: float) -> tuple[float, float, float, float, float]:
        """(qx, qy, distance, dx, dy): guide.nearest's point q, cheaper (precomputed segments;
        ties: the later segment, as guide.nearest), and p − q."""
        if not self.segments:
            q = nearest(self.path, x, y)
            return q.px_m, q.py_m, q.dist_m, x - q.px_m, y - q.py_m
        segs = self.segments
        best = math.inf
        i_best = i = 0
        t_best = bx = by = 0.0
        for ax, ay, ex, ey, inv in segs:
            rx, ry = x - ax, y - ay
            t = (rx * ex + ry * ey) * inv
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            dx, dy = rx - t * ex, ry - t * ey
            d2 = dx * dx + dy * dy
            if d2 <= best:
                best, i_best, t_best, bx, by = d2, i, t, dx, dy
            i += 1
        ax, ay, ex, ey, _ = segs[i_best]
        return ax + t_best * ex, ay + t_best * ey, math.sqrt(best), bx, by

    def contact(self, x: float, y: float, vx: float = 0.0, vy: float = 0.0
                ) -> tuple[float, float, float, float, float]:
        """(fx, fy, penetration, nx, ny): pen = distance beyond the band; n toward the path."""
        _qx, _qy, d, dx, dy = self._nearest_point(x, y)
        pen = d - self.band_m
        if d > 0.0:  # toward the path: −(p − q)/d, from the same numbers as d
            nx, ny = -dx / d, -dy / d
        else:
            q = nearest(self.path, x, y)
            nx, ny = -q.ty, q.tx
        if pen <= 0.0:
            return 0.0, 0.0, pen, nx, ny
        mag = _damped(self.stiffness_n_per_m * pen, self.damping_ns_per_m, vx, vy, nx, ny)
        return mag * nx, mag * ny, pen, nx, ny


Shape = Circle | Polygon | Guide


# ---------------------------------------------------------------- the experiment document

def shape_doc(s: Shape) -> dict[str, Any]:
    """The document form of a primitive (what :func:`parse_shape` reads back)."""
    tail = {"stiffness_n_per_m": s.stiffness_n_per_m, "damping_ns_per_m": s.damping_ns_per_m}
    if isinstance(s, Circle):
        return {"kind": "circle", "center_m": list(s.center_m), "radius_m": s.radius_m,
                "side": s.side, **tail}
    if isinstance(s, Polygon):
        return {"kind": "polygon", "vertices_m": [list(v) for v in s.vertices_m],
                "side": s.side, **tail}
    return {"kind": "guide", "path": path_doc(s.path), "band_m": s.band_m, **tail}


def _side(d: dict, path: str) -> str:
    side = d.get("side")
    if side not in SIDES:
        raise ExperimentError(f"{path}side", f"must be one of {list(SIDES)}, got {side!r}")
    return side


def _check_convex(vs, field_path: str) -> None:
    n = len(vs)
    turning = 0.0
    sign = 0.0
    for i in range(n):
        (ax, ay), (bx, by), (cx, cy) = vs[i], vs[(i + 1) % n], vs[(i + 2) % n]
        e1x, e1y, e2x, e2y = bx - ax, by - ay, cx - bx, cy - by
        if math.hypot(e1x, e1y) < 1e-6:
            raise ExperimentError(f"{field_path}[{(i + 1) % n}]",
                                  "repeats the previous vertex (need distinct vertices)")
        cross = e1x * e2y - e1y * e2x
        if abs(cross) < 1e-12 or (sign and cross * sign < 0):
            raise ExperimentError(field_path, "must be a strictly convex polygon (every turn the"
                                  f" same way, no three vertices in a line); vertex {(i + 1) % n}"
                                  " breaks it")
        sign = sign or cross
        turning += math.atan2(cross, e1x * e2x + e1y * e2y)
    if abs(abs(turning) - TWO_PI) > 1e-6:
        raise ExperimentError(field_path, "must be a simple convex polygon (it winds "
                              f"{abs(turning) / TWO_PI:.0f} times)")


def parse_shape(d: Any, path: str = "shape.") -> Shape:
    """One primitive of the ``shapes`` list (see docs/experiment.md); errors name the field."""
    if not isinstance(d, dict):
        raise ExperimentError(path.rstrip(".") or "shape", "must be an object")
    kind = d.get("kind")
    if kind not in SHAPE_KINDS:
        raise ExperimentError(f"{path}kind", f"must be one of {list(SHAPE_KINDS)}, got {kind!r}")
    common = {"kind", "id", "stiffness_n_per_m", "damping_ns_per_m"}
    keys = {"circle": {"center_m", "radius_m", "side"}, "polygon": {"vertices_m", "side"},
            "guide": {"path", "band_m"}}[kind]
    d = only(d, common | keys, path)
    k = num(d, "stiffness_n_per_m", path, *STIFFNESS_RANGE_N_PER_M, "N/m")
    c = num(d, "damping_ns_per_m", path, *DAMPING_RANGE_NS_PER_M, "N·s/m", default=0.0)
    if kind == "circle":
        return Circle(_point(d.get("center_m"), f"{path}center_m", POSITION_RANGE_M),
                      num(d, "radius_m", path, *RADIUS_RANGE_M, "m"), _side(d, path), k, c)
    if kind == "polygon":
        vs = points(d, "vertices_m", path, 3, MAX_POLYGON_VERTICES)
        _check_convex(vs, f"{path}vertices_m")
        return Polygon(vs, _side(d, path), k, c)
    if "path" not in d:
        raise ExperimentError(f"{path}path", 'missing; need {"kind": "polyline" | "arc", ...}')
    return Guide(parse_path(d["path"], f"{path}path."),
                 num(d, "band_m", path, *BAND_RANGE_M, "m", default=0.0), k, c)
