"""Scalar (plain-float) evaluation of the 5-bar kinematics for the per-step plant.

The formulas are those of :mod:`brakebench.control.kinematics` (forward closure by the law of
cosines, the D-scaled Jacobian terms of ``_jacobian_terms``, the tendon map M of Eqs. 10-11),
evaluated for *one* configuration with Python floats: a numpy call on a 1-element batch costs ~10 us
of overhead each, and the plant takes one step every few hundred microseconds. The test
``tests/test_emulator_plant.py`` checks these against :mod:`brakebench.control.kinematics` at random
poses, so the two cannot drift apart. Initialisation (inverse kinematics of the start point) uses
:mod:`brakebench.control.kinematics` directly.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from brakebench.control.design import Design
from brakebench.control.fastmath import closure_terms


class Kin(NamedTuple):
    """Kinematic quantities at one pose q = (theta1, theta2); all plain floats.

    ``a`` holds the rows of A = M J_G (4x2): brake-shaft velocity omega_B = A q_dot. ``g3``,
    ``g4`` are rows 3, 4 of J_G (theta3_dot, theta4_dot per q_dot); ``j`` is J (p_dot = J q_dot)
    row-major; ``e13``, ``e24`` the unit normals of links 3 and 4; ``px, py`` the handle.
    """

    theta3: float
    theta4: float
    px: float
    py: float
    ax: float  # pin A (end of link 1)
    ay: float
    bx: float
    by: float
    c13: float
    s13: float
    c24: float
    s24: float
    D: float  # l3 l4 sin(phi3 - phi4): zero when links 3, 4 are collinear
    g3: tuple[float, float]
    g4: tuple[float, float]
    j: tuple[float, float, float, float]
    a: tuple[tuple[float, float], ...]


def closure(l_m, theta1: float, theta2: float, assembly: float):
    """Link-3 direction from the actuated angles (as
    ``brakebench.control.kinematics.forward_kinematics``).

    Returns (c13, s13, c24, s24, cos_margin) or None when links 3, 4 cannot close; cos_margin
    is 1 - |cos| of the angle at A of the triangle A-B-C (0 at the parallel singularity).
    """
    l1, l2, l3, l4, _ = l_m
    ax, ay = l1 * math.cos(theta1), l1 * math.sin(theta1)
    bx, by = l2 * math.cos(theta2), l2 * math.sin(theta2)
    dx, dy = bx - ax, by - ay
    dist = math.hypot(dx, dy)
    if dist == 0.0:
        return None
    ux, uy = dx / dist, dy / dist
    ca = (l3 * l3 + dist * dist - l4 * l4) / (2.0 * l3 * dist)
    if not -1.0 <= ca <= 1.0:
        return None
    sa = assembly * math.sqrt(1.0 - ca * ca)
    c13, s13 = ux * ca - uy * sa, uy * ca + ux * sa
    cx, cy = ax + l3 * c13 - bx, ay + l3 * s13 - by
    n = math.hypot(cx, cy)
    return c13, s13, cx / n, cy / n, 1.0 - abs(ca)


def kin_at(
    design: Design, theta1: float, theta2: float, c13: float, s13: float, c24: float, s24: float
) -> Kin:
    """All Jacobian terms at a closed pose (``_jacobian_terms`` of control.kinematics)."""
    l1, l2, l3, l4, l5 = design.l_m
    k1, k2, k3, k4 = design.k
    c1, s1, c2, s2 = math.cos(theta1), math.sin(theta1), math.cos(theta2), math.sin(theta2)
    D, a31, a32, a41, a42 = closure_terms(design.l_m, s1, c1, s2, c2, s13, c13, s24, c24)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    inv = 1.0 / D
    g3 = (a31 * inv, a32 * inv)
    g4 = (a41 * inv, a42 * inv)
    j = (e1x + e13x + e13x * g3[0], e13x * g3[1], e1y + e13y + e13y * g3[0], e13y * g3[1])
    # omega_B = M Phi_dot (Eqs. 10-11): thetaB3 = theta1 + theta3/k3, thetaB4 = theta2 + theta4/k4
    a = (
        (1.0 / k1, 0.0),
        (0.0, 1.0 / k2),
        (1.0 + g3[0] / k3, g3[1] / k3),
        (g4[0] / k4, 1.0 + g4[1] / k4),
    )
    theta3 = math.atan2(s13 * c1 - c13 * s1, c13 * c1 + s13 * s1)
    theta4 = math.atan2(s24 * c2 - c24 * s2, c24 * c2 + s24 * s2)
    ax, ay = l1 * c1, l1 * s1
    return Kin(
        theta3,
        theta4,
        ax + l5 * c13,
        ay + l5 * s13,
        ax,
        ay,
        l2 * c2,
        l2 * s2,
        c13,
        s13,
        c24,
        s24,
        D,
        g3,
        g4,
        j,
        a,
    )


def brake_angles(
    design: Design, theta1: float, theta2: float, theta3: float, theta4: float
) -> tuple[float, float, float, float]:
    """theta_B = M Phi (``brakebench.control.kinematics.brake_angles`` for one pose)."""
    k1, k2, k3, k4 = design.k
    return (theta1 / k1, theta2 / k2, theta1 + theta3 / k3, theta2 + theta4 / k4)


def inverse(design: Design, px: float, py: float):
    """Working-mode inverse kinematics of one point (``brakebench.control.kinematics.pose_trig``).

    Returns (theta1, theta2, c13, s13, c24, s24) or None when the point is out of reach.
    """
    l1, l2, l3, l4, l5 = design.l_m
    side = float(design.elbow1)
    r = math.hypot(px, py)
    if r == 0.0:
        return None
    ux, uy = px / r, py / r
    ca = (l1 * l1 + r * r - l5 * l5) / (2.0 * l1 * r)
    if not -1.0 <= ca <= 1.0:
        return None
    sa = side * math.sqrt(1.0 - ca * ca)
    c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
    dx, dy = px - l1 * c1, py - l1 * s1
    n = math.hypot(dx, dy)
    c13, s13 = dx / n, dy / n
    cx, cy = l1 * c1 + l3 * c13, l1 * s1 + l3 * s13
    rc = math.hypot(cx, cy)
    vx, vy = cx / rc, cy / rc
    cb = (l2 * l2 + rc * rc - l4 * l4) / (2.0 * l2 * rc)
    if not -1.0 <= cb <= 1.0:
        return None
    sb = -side * math.sqrt(1.0 - cb * cb)
    c2, s2 = vx * cb - vy * sb, vy * cb + vx * sb
    ex, ey = cx - l2 * c2, cy - l2 * s2
    m = math.hypot(ex, ey)
    return math.atan2(s1, c1), math.atan2(s2, c2), c13, s13, ex / m, ey / m
