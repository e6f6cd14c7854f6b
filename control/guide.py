"""Geometry of a path guide (virtual fixture): a polyline or a circular arc, in plain floats.

The guide's desired force lives in :mod:`brakebench.control.scene`; the path-following
controller (:mod:`brakebench.control.pathfollow`) steers along :func:`nearest`'s tangent. All of
it runs once per control cycle, so nothing here allocates more than a small tuple.

* :class:`Polyline` — at least two points, consecutive points distinct. At a vertex the tangent
  is that of the segment the nearest point lies on (ties: the later segment).
* :class:`Arc` — centre, radius > 0, start and end angle about the centre; ``end > start`` runs
  counter-clockwise, ``end < start`` clockwise; ``|end − start| = 2π`` is a closed circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class Polyline:
    points_m: tuple[tuple[float, float], ...]  #: >= 2 points, consecutive points distinct


@dataclass(frozen=True, slots=True)
class Arc:
    center_m: tuple[float, float]
    radius_m: float  #: > 0
    start_rad: float  #: angle of the start point about the centre
    end_rad: float  #: end > start: counter-clockwise; end < start: clockwise; |end−start| ≤ 2π


class Nearest(NamedTuple):
    px_m: float  #: nearest point on the path
    py_m: float
    tx: float  #: unit tangent there, in the direction of increasing s
    ty: float
    s_m: float  #: arc length from the start to the nearest point
    dist_m: float  #: distance from (x, y) to the nearest point (>= 0)


def length_m(path: Polyline | Arc) -> float:
    if isinstance(path, Arc):
        return path.radius_m * abs(path.end_rad - path.start_rad)
    pts = path.points_m
    return sum(math.dist(pts[i], pts[i + 1]) for i in range(len(pts) - 1))


def _nearest_polyline(pts, x: float, y: float) -> Nearest:
    best = None
    best_d2 = math.inf
    s0 = 0.0
    for i in range(len(pts) - 1):
        ax, ay = pts[i]
        bx, by = pts[i + 1]
        dx, dy = bx - ax, by - ay
        seg2 = dx * dx + dy * dy
        seg = math.sqrt(seg2)
        u = ((x - ax) * dx + (y - ay) * dy) / seg2
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        px, py = ax + u * dx, ay + u * dy
        d2 = (x - px) * (x - px) + (y - py) * (y - py)
        if d2 <= best_d2:  # <=: a tie (a vertex) goes to the later segment
            best_d2 = d2
            best = (px, py, dx / seg, dy / seg, s0 + u * seg)
        s0 += seg
    px, py, tx, ty, s = best
    return Nearest(px, py, tx, ty, s, math.sqrt(best_d2))


def _nearest_arc(a: Arc, x: float, y: float) -> Nearest:
    cx, cy = a.center_m
    r = a.radius_m
    sweep = a.end_rad - a.start_rad
    direction = 1.0 if sweep >= 0.0 else -1.0
    span = abs(sweep)
    rx, ry = x - cx, y - cy
    phi = math.atan2(ry, rx) if (rx != 0.0 or ry != 0.0) else a.start_rad
    # the angle travelled from the start to phi, in the arc's own sense, in [0, 2π)
    u = ((phi - a.start_rad) * direction) % TWO_PI
    if u > span:  # beyond the end: the nearer end point
        d_end = u - span
        d_start = TWO_PI - u
        u = span if d_end <= d_start else 0.0
    ang = a.start_rad + direction * u
    c, s = math.cos(ang), math.sin(ang)
    px, py = cx + r * c, cy + r * s
    return Nearest(px, py, -direction * s, direction * c, r * u, math.hypot(x - px, y - py))


def nearest(path: Polyline | Arc, x_m: float, y_m: float) -> Nearest:
    """The point of the path nearest (x, y), its tangent, arc length and distance."""
    if isinstance(path, Arc):
        return _nearest_arc(path, x_m, y_m)
    return _nearest_polyline(path.points_m, x_m, y_m)


def point_at(path: Polyline | Arc, s_m: float) -> tuple[float, float]:
    """The point at arc length ``s_m`` from the start (clipped to [0, length])."""
    total = length_m(path)
    s = 0.0 if s_m < 0.0 else (total if s_m > total else s_m)
    if isinstance(path, Arc):
        sweep = path.end_rad - path.start_rad
        ang = path.start_rad + math.copysign(s / path.radius_m, sweep if sweep else 1.0)
        return (path.center_m[0] + path.radius_m * math.cos(ang),
                path.center_m[1] + path.radius_m * math.sin(ang))
    pts = path.points_m
    for i in range(len(pts) - 1):
        seg = math.dist(pts[i], pts[i + 1])
        if s <= seg or i == len(pts) - 2:
            f = s / seg if seg > 0.0 else 0.0
            f = 1.0 if f > 1.0 else f
            return (pts[i][0] + f * (pts[i + 1][0] - pts[i][0]),
                    pts[i][1] + f * (pts[i + 1][1] - pts[i][1]))
        s -= seg
    return pts[-1]
