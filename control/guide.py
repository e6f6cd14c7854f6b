"""Geometry of a path guide: a polyline or a circular arc, in plain floats (1 kHz cycle).

:func:`nearest` gives the nearest path point, the unit tangent there (in the direction of
increasing arc length s), s itself and the distance. At a polyline vertex the tangent is that of
the segment the nearest point lies on; where two segments are equally near, the later one wins.
An arc runs counter-clockwise from ``start_rad`` to ``end_rad`` when end > start, clockwise when
end < start; |end − start| = 2π is a full, closed circle.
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
    end_rad: float  #: angle of the end point (see the module docstring for the direction)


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
    best_d2 = math.inf
    best = None
    s0 = 0.0
    ax, ay = pts[0]
    for i in range(1, len(pts)):
        bx, by = pts[i]
        ex, ey = bx - ax, by - ay
        seg2 = ex * ex + ey * ey
        seg = math.sqrt(seg2)
        t = ((x - ax) * ex + (y - ay) * ey) / seg2
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        px, py = ax + t * ex, ay + t * ey
        dx, dy = x - px, y - py
        d2 = dx * dx + dy * dy
        if d2 <= best_d2:  # ties: the later segment
            best_d2 = d2
            best = (px, py, ex / seg, ey / seg, s0 + t * seg)
        s0 += seg
        ax, ay = bx, by
    px, py, tx, ty, s = best
    return Nearest(px, py, tx, ty, s, math.sqrt(best_d2))


def _nearest_arc(a: Arc, x: float, y: float) -> Nearest:
    cx, cy = a.center_m
    r = a.radius_m
    span = a.end_rad - a.start_rad
    ccw = span >= 0.0
    span = abs(span)
    phi = math.atan2(y - cy, x - cx)
    off = ((phi - a.start_rad) if ccw else (a.start_rad - phi)) % TWO_PI
    if off > span:  # outside the arc's angular range: the nearer end point
        xs, ys = cx + r * math.cos(a.start_rad), cy + r * math.sin(a.start_rad)
        xe, ye = cx + r * math.cos(a.end_rad), cy + r * math.sin(a.end_rad)
        off = 0.0 if math.hypot(x - xs, y - ys) < math.hypot(x - xe, y - ye) else span
    ang = a.start_rad + off if ccw else a.start_rad - off
    c, s = math.cos(ang), math.sin(ang)
    px, py = cx + r * c, cy + r * s
    tx, ty = (-s, c) if ccw else (s, -c)
    return Nearest(px, py, tx, ty, r * off, math.hypot(x - px, y - py))


def nearest(path: Polyline | Arc, x_m: float, y_m: float) -> Nearest:
    """The path point nearest to (x_m, y_m), its tangent, arc length and distance."""
    if isinstance(path, Arc):
        return _nearest_arc(path, x_m, y_m)
    return _nearest_polyline(path.points_m, x_m, y_m)


def point_at(path: Polyline | Arc, s_m: float) -> tuple[float, float]:
    """The path point at arc length ``s_m`` (clipped to [0, length])."""
    return point_tangent_at(path, s_m)[:2]


def point_tangent_at(path: Polyline | Arc, s_m: float) -> tuple[float, float, float, float]:
    """(x, y, tx, ty) at arc length ``s_m`` (clipped to [0, length])."""
    if isinstance(path, Arc):
        r = path.radius_m
        span = path.end_rad - path.start_rad
        s = min(max(s_m, 0.0), r * abs(span))
        sign = 1.0 if span >= 0.0 else -1.0
        ang = path.start_rad + sign * s / r
        c, sn = math.cos(ang), math.sin(ang)
        return (path.center_m[0] + r * c, path.center_m[1] + r * sn, -sign * sn, sign * c)
    pts = path.points_m
    s = max(s_m, 0.0)
    for i in range(len(pts) - 1):
        (ax, ay), (bx, by) = pts[i], pts[i + 1]
        seg = math.hypot(bx - ax, by - ay)
        tx, ty = (bx - ax) / seg, (by - ay) / seg
        if s <= seg or i == len(pts) - 2:
            s = min(s, seg)
            return ax + tx * s, ay + ty * s, tx, ty
        s -= seg
    raise ValueError("a polyline needs at least two points")
