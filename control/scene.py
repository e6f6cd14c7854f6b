"""The virtual scene: half-plane walls and the primitives of :mod:`brakebench.control.shapes`,
and the desired handle force F_d they add up to.

A wall is a point and a unit normal pointing *out* of the wall (see
:class:`brakebench.control.experiment.Wall`). Inside a wall the desired force is the spring along
the normal, F_d = k·penetration·n (§8: k = 1e7 N/m, no damping, no friction); an optional damper
adds −c (v·n) n, clipped so that a wall never pulls the handle in.

Several primitives add up: F_d is the **sum of the penalties** of every primitive the handle
penetrates. Two walls whose free sides overlap make a corner of the free space (the inside
corner of a room, any opening angle below π); pressed into it, the handle penetrates both and
F_d = k₁ pen₁ n₁ + k₂ pen₂ n₂, each wall pushing along its own normal. The outside corner of
an obstacle is a vertex of a :class:`~brakebench.control.shapes.Polygon` obstacle. The scene's
penetration is the deepest of all primitives (≤ 0: free of every one).
Plain floats. The contact formulas are the kernels of :mod:`brakebench.control.kernels.scene`
(one source for the Python and the compiled cycle), and so is their sum,
:func:`brakebench.control.kernels.scene.scene_sum`: :func:`desired_force_tuple` hands it the
contacts of a scene given as objects (guides too); the cycle packs a scene without guides into
rows once and sums them in :func:`~brakebench.control.kernels.scene.scene_force`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

from brakebench import jit

from .experiment import Wall

_scene = jit.interpreted("brakebench.control.kernels.scene")
_wall = _scene.wall_contact
_sum = _scene.scene_sum


@dataclass(frozen=True, slots=True)
class SceneForce:
    fx_n: float
    fy_n: float
    max_penetration_m: float  #: deepest penetration over all walls (≤ 0: outside every wall)
    in_contact: bool


class Contact(NamedTuple):
    """One primitive at the handle: its F_d, penetration (> 0 in contact) and contact normal
    (unit; the direction its force pushes, also given out of contact)."""

    fx_n: float
    fy_n: float
    penetration_m: float
    nx: float
    ny: float


def contact(prim, x_m: float, y_m: float, vx_m_per_s: float = 0.0,
            vy_m_per_s: float = 0.0) -> Contact:
    """F_d, penetration and contact normal of one primitive (a Wall or a shape)."""
    if type(prim) is Wall:
        fx, fy, pen, _ = desired_force_tuple((prim,), x_m, y_m, vx_m_per_s, vy_m_per_s)
        return Contact(fx, fy, pen, *prim.normal)
    return Contact(*prim.contact(x_m, y_m, vx_m_per_s, vy_m_per_s))


def desired_force(walls: Iterable[Wall], x_m: float, y_m: float,
                  vx_m_per_s: float = 0.0, vy_m_per_s: float = 0.0) -> SceneForce:
    return SceneForce(*desired_force_tuple(walls, x_m, y_m, vx_m_per_s, vy_m_per_s))


def desired_force_tuple(walls: Iterable[Wall], x_m: float, y_m: float,
                        vx_m_per_s: float = 0.0, vy_m_per_s: float = 0.0
                        ) -> tuple[float, float, float, bool]:
    """:func:`desired_force` as a plain ``(fx, fy, max_penetration, in_contact)`` tuple.

    ``walls``: the scene's primitives, walls and shapes in any order, added up in that order
    (the cycle's :func:`brakebench.control.kernels.scene.scene_force` takes the walls, then
    the shapes)."""
    G = []
    for w in walls:
        if type(w) is Wall:
            (px, py), (nx, ny) = w.point_m, w.normal
            G.append(_wall(px, py, nx, ny, w.stiffness_n_per_m, w.damping_ns_per_m, x_m, y_m,
                           vx_m_per_s, vy_m_per_s))
        else:
            G.append(w.contact(x_m, y_m, vx_m_per_s, vy_m_per_s))
    return _sum((), (), (), G, x_m, y_m, vx_m_per_s, vy_m_per_s)
