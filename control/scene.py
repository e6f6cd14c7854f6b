"""The virtual scene: frictionless half-plane walls, path guides and the desired handle force F_d.

A wall is a point and a unit normal pointing *out* of the wall (see
:class:`brakebench.control.experiment.Wall`). Inside a wall the desired force is the spring along
the normal, F_d = k·penetration·n (§8: k = 1e7 N/m, no damping, no friction); an optional damper
adds −c (v·n) n, clipped so that a wall never pulls the handle in. Several walls add up.
A guide (:class:`brakebench.control.experiment.Guide`) displays nothing within ``band_m`` of
its path; beyond, a spring pulls back to the band edge along the direction to the nearest path
point, F_d = k (d − band) (p* − p)/d, with the same one-sided damper on the outward speed. Its
"penetration" is d − band (> 0 outside the band). Plain floats: this runs once per control
cycle.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .experiment import Guide, Wall
from .guide import nearest


@dataclass(frozen=True, slots=True)
class SceneForce:
    fx_n: float
    fy_n: float
    max_penetration_m: float  #: deepest penetration over all walls (≤ 0: outside every wall)
    in_contact: bool


def desired_force(walls: Iterable[Wall], x_m: float, y_m: float,
                  vx_m_per_s: float = 0.0, vy_m_per_s: float = 0.0) -> SceneForce:
    return SceneForce(*desired_force_tuple(walls, x_m, y_m, vx_m_per_s, vy_m_per_s))


def guide_force(g: Guide, x_m: float, y_m: float, vx_m_per_s: float = 0.0,
                vy_m_per_s: float = 0.0) -> tuple[float, float, float]:
    """(fx, fy, d − band) of one guide at the handle."""
    n = nearest(g.path, x_m, y_m)
    pen = n.dist_m - g.band_m
    if pen <= 0.0 or not n.dist_m > 0.0:
        return 0.0, 0.0, pen
    ux, uy = (n.px_m - x_m) / n.dist_m, (n.py_m - y_m) / n.dist_m  # back toward the path
    mag = g.stiffness_n_per_m * pen
    if g.damping_ns_per_m:
        mag -= g.damping_ns_per_m * (vx_m_per_s * ux + vy_m_per_s * uy)  # outward speed
        if mag < 0.0:
            mag = 0.0  # a damper must not push the handle further out
    return mag * ux, mag * uy, pen


def desired_force_tuple(walls: Iterable[Wall], x_m: float, y_m: float,
                        vx_m_per_s: float = 0.0, vy_m_per_s: float = 0.0,
                        shapes: Iterable[Guide] = ()) -> tuple[float, float, float, bool]:
    """:func:`desired_force` as a plain ``(fx, fy, max_penetration, in_contact)`` tuple."""
    fx = fy = 0.0
    deepest = -float("inf")
    contact = False
    for w in walls:
        nx, ny = w.normal
        pen = -((x_m - w.point_m[0]) * nx + (y_m - w.point_m[1]) * ny)
        if pen > deepest:
            deepest = pen
        if pen <= 0.0:
            continue  # touching (pen == 0) displays nothing: the spring is at rest
        contact = True
        mag = w.stiffness_n_per_m * pen
        if w.damping_ns_per_m:
            mag -= w.damping_ns_per_m * (vx_m_per_s * nx + vy_m_per_s * ny)
            if mag < 0.0:
                mag = 0.0  # a damper must not pull the handle into the wall
        fx += mag * nx
        fy += mag * ny
    for g in shapes:
        gx, gy, pen = guide_force(g, x_m, y_m, vx_m_per_s, vy_m_per_s)
        if pen > deepest:
            deepest = pen
        if pen > 0.0:
            contact = True
            fx += gx
            fy += gy
    if deepest == -float("inf"):
        deepest = 0.0
    return fx, fy, deepest, contact
