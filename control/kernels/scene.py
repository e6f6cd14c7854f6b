"""The scene's desired force F_d, written once (a kernel module, :mod:`brakebench.jit`).

The formulas of :mod:`brakebench.control.scene` (half-plane walls) and
:mod:`brakebench.control.shapes` (circles, convex polygons; see their docstrings for the
geometry). A scene is three tables of rows, indexable the same way whether they are tuples
of tuples (the interpreted cycle: tuple indexing costs what attribute access did) or 2-D
float64 arrays (the compiled one):

* ``W``: per wall ``(x, y, nx, ny, stiffness, damping)`` — a point, the unit normal out of
  the wall;
* ``S``: per circle ``(1, obstacle, stiffness, damping, cx, cy, radius, 0, 0)``, per polygon
  ``(2, obstacle, stiffness, damping, first edge row, edge count, bound x, y, radius)``;
  ``obstacle`` is 1 for ``side == "outside"``, 0 for ``"inside"``;
* ``E``: the polygons' edges ``(ax, ay, ex, ey, nx, ny, len²)`` (``shapes._edges``).

Every contact returns ``(fx, fy, penetration, nx, ny)``; :func:`scene_force` sums the walls,
then the shapes, in table order.
"""

from __future__ import annotations

import math

import numpy as np

from brakebench import jit
from brakebench.jit import kernel

CIRCLE = 1.0
POLYGON = 2.0


@kernel
def damped(k_pen, c, vx, vy, nx, ny):
    """The spring k·pen plus a damper −c (v·n), clipped: a damper never pulls the handle in."""
    if c == 0.0:
        return k_pen
    mag = k_pen - c * (vx * nx + vy * ny)
    return mag if mag > 0.0 else 0.0


@kernel
def wall_contact(px, py, nx, ny, k, c, x, y, vx, vy):
    """(fx, fy, penetration) of a half-plane wall through (px, py) with the unit normal
    (nx, ny) out of it: the spring k·pen along n inside (pen > 0), nothing when touching."""
    pen = -((x - px) * nx + (y - py) * ny)
    if pen <= 0.0:
        return 0.0, 0.0, pen  # touching (pen == 0) displays nothing: the spring is at rest
    mag = k * pen
    if c != 0.0:
        mag -= c * (vx * nx + vy * ny)
        if mag < 0.0:
            mag = 0.0  # a damper must not pull the handle into the wall
    return mag * nx, mag * ny, pen


@kernel
def circle_contact(cx, cy, r, obstacle, k, c, x, y, vx, vy):
    """A circle: an obstacle (pen = r − |p − c|, n out of the disc, +x at the centre) or an
    enclosure (pen = |p − c| − r, n toward the centre)."""
    dx, dy = x - cx, y - cy
    d = math.sqrt(dx * dx + dy * dy)
    if d > 0.0:
        nx, ny = dx / d, dy / d
    else:
        nx, ny = 1.0, 0.0
    if obstacle:
        pen = r - d
    else:
        pen = d - r
        nx, ny = -nx, -ny
    if pen <= 0.0:
        return 0.0, 0.0, pen, nx, ny
    mag = damped(k * pen, c, vx, vy, nx, ny)
    return mag * nx, mag * ny, pen, nx, ny


@kernel
def nearest_normal(E, e0, ne, x, y, inward):
    """The normal of the edge (rows ``e0`` to ``e0 + ne`` of ``E``) whose line is nearest."""
    smax, bx, by = -math.inf, 1.0, 0.0
    for i in range(e0, e0 + ne):
        ax, ay, _ex, _ey, nx, ny, _l2 = E[i]
        s = (x - ax) * nx + (y - ay) * ny
        if s > smax:
            smax, bx, by = s, nx, ny
    if inward:
        return -bx, -by
    return bx, by


@kernel
def polygon_contact(E, e0, ne, bx, by, br, obstacle, k, c, x, y, vx, vy):
    """A convex polygon of edges ``E[e0:e0 + ne]`` bounded by the circle (bx, by, br): an
    enclosure (nearest feature outside it) or an obstacle (edge normals blended inside)."""
    if obstacle:  # far from an obstacle: its bounding circle decides, cheaply
        dx, dy = x - bx, y - by
        d = math.sqrt(dx * dx + dy * dy)
        if d > br:
            return 0.0, 0.0, br - d, dx / d, dy / d
    # one pass: the largest signed distance to an edge line (> 0: outside the polygon) and,
    # over the edges whose outer side the handle is on, the nearest boundary point (the
    # projection on a convex polygon lies on such an edge, or at one of its end points)
    smax = -math.inf
    qx = qy = 0.0
    d2 = math.inf
    for i in range(e0, e0 + ne):
        ax, ay, ex, ey, nx, ny, l2 = E[i]
        rx, ry = x - ax, y - ay
        s = rx * nx + ry * ny
        if s > smax:
            smax = s
        if s >= 0.0:
            t = (rx * ex + ry * ey) / l2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            px, py = ax + t * ex, ay + t * ey
            e2 = (x - px) * (x - px) + (y - py) * (y - py)
            if e2 < d2:
                qx, qy, d2 = px, py, e2
    if smax > 0.0:  # outside the polygon: nearest feature (edge or vertex)
        d = math.sqrt(d2)
        if d == 0.0:  # on the boundary within rounding: touching, no force
            nx, ny = nearest_normal(E, e0, ne, x, y, not obstacle)
            return 0.0, 0.0, 0.0, nx, ny
        nx, ny = (x - qx) / d, (y - qy) / d
        if obstacle:
            return 0.0, 0.0, -d, nx, ny
        mag = damped(k * d, c, vx, vy, -nx, -ny)
        return -mag * nx, -mag * ny, d, -nx, -ny
    phi = -smax  # depth below the nearest edge line (>= 0)
    if not obstacle:
        nx, ny = nearest_normal(E, e0, ne, x, y, True)
        return 0.0, 0.0, -phi, nx, ny
    if phi == 0.0:
        nx, ny = nearest_normal(E, e0, ne, x, y, False)
        return 0.0, 0.0, 0.0, nx, ny
    wsum = ux = uy = 0.0
    for i in range(e0, e0 + ne):
        ax, ay, _ex, _ey, nx, ny, _l2 = E[i]
        w = 2.0 + ((x - ax) * nx + (y - ay) * ny) / phi  # 2 − d_i/φ
        if w > 0.0:
            wsum += w
            ux += w * nx
            uy += w * ny
    ux /= wsum
    uy /= wsum
    un = math.sqrt(ux * ux + uy * uy)
    if un > 1e-12:
        nx, ny = ux / un, uy / un
    else:
        nx, ny = nearest_normal(E, e0, ne, x, y, False)
    mag = damped(k * phi, c, vx, vy, nx, ny)
    return mag * ux, mag * uy, phi, nx, ny


@kernel
def shape_contact(row, E, x, y, vx, vy):
    """The contact of ``row`` of ``S`` (a circle or a polygon)."""
    if row[0] == CIRCLE:
        return circle_contact(row[4], row[5], row[6], row[1] != 0.0, row[2], row[3], x, y,
                              vx, vy)
    return polygon_contact(E, int(row[4]), int(row[5]), row[6], row[7], row[8], row[1] != 0.0,
                           row[2], row[3], x, y, vx, vy)


@kernel
def scene_sum(W, S, E, G, x, y, vx, vy):
    """(fx, fy, deepest, in_contact): F_d summed over the walls, then the shapes, then the
    contacts ``G`` computed elsewhere (rows ``(fx, fy, penetration)``, in their order): each
    primitive the handle penetrates adds its penalty (touching, pen == 0, adds nothing), and
    the deepest penetration (0 for an empty scene)."""
    fx = fy = 0.0
    deepest = -math.inf
    contact = False
    nw = len(W)
    ns = nw + len(S)
    for i in range(ns + len(G)):
        if i < nw:
            w = W[i]
            cfx, cfy, pen = wall_contact(w[0], w[1], w[2], w[3], w[4], w[5], x, y, vx, vy)
        elif i < ns:
            cfx, cfy, pen, _nx, _ny = shape_contact(S[i - nw], E, x, y, vx, vy)
        else:
            g = G[i - ns]
            cfx, cfy, pen = g[0], g[1], g[2]
        if pen > deepest:
            deepest = pen
        if pen > 0.0:
            contact = True
            fx += cfx
            fy += cfy
    if deepest == -math.inf:
        deepest = 0.0
    return fx, fy, deepest, contact


#: no contacts computed elsewhere (the packed scene's ``G``)
NO_CONTACTS = () if jit.is_interpreted(globals()) else np.empty((0, 3))


@kernel
def scene_force(W, S, E, x, y, vx, vy):
    """:func:`scene_sum` of a packed scene: the walls, then the shapes, in table order."""
    return scene_sum(W, S, E, NO_CONTACTS, x, y, vx, vy)


def warm_up() -> None:
    """Compile the entry points on the arrays the compiled cycle passes."""
    import numpy as np

    W = np.array([[0.3, 0.0, -1.0, 0.0, 1e4, 1.0]])
    E = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 1.0], [1.0, 0.0, -1.0, 1.0, 0.7, 0.7, 2.0],
                  [0.0, 1.0, 0.0, -1.0, -1.0, 0.0, 1.0]])
    S = np.array([[1.0, 1.0, 1e4, 0.0, 0.3, 0.1, 0.02, 0.0, 0.0],
                  [2.0, 0.0, 1e4, 1.0, 0.0, 3.0, 0.3, 0.3, 0.6]])
    scene_force(W, S, E, 0.31, 0.09, 0.01, 0.0)
