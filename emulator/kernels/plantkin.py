"""The 5-bar's kinematics at the plant's pose, written once (a kernel module,
:mod:`brakebench.jit`): the closure from the actuated angles, the Jacobian terms and the
working-mode inverse, for :mod:`.plant` and :class:`brakebench.emulator.plant.Plant`.

Kinematics at a pose (:func:`kin_at`) is a nested tuple in the field order of
:class:`brakebench.emulator.plant.Kin`: theta3, theta4, px, py, ax, ay, bx, by, c13, s13, c24,
s24, D, g3 (2), g4 (2), j (4), a (four 2-tuples). |(x, y)| is
:data:`brakebench.control.kernels.kin.hypot`: CPython's ``math.hypot`` interpreted, its
algorithm written out compiled (numba would call the C library's, which rounds differently in
the last bit).
"""

import math

from brakebench import jit
from brakebench.jit import kernel

ckin = jit.link("brakebench.control.kernels.kin", globals())

#: |(x, y)| rounded as CPython's ``math.hypot`` rounds it, in both engines
hypot = ckin.hypot


@kernel
def closure(P, theta1, theta2, assembly):
    """Link-3 and link-4 directions from the actuated angles (as
    ``brakebench.control.kinematics.forward_kinematics``): (c13, s13, c24, s24, cos_margin),
    cos_margin = 1 - |cos| of the angle at A of the triangle A-B-C (0 at the parallel
    singularity), -1 (and NaNs) when links 3, 4 cannot close."""
    l1, l2, l3, l4 = P[0], P[1], P[2], P[3]
    ax, ay = l1 * math.cos(theta1), l1 * math.sin(theta1)
    bx, by = l2 * math.cos(theta2), l2 * math.sin(theta2)
    dx, dy = bx - ax, by - ay
    dist = hypot(dx, dy)
    if dist == 0.0:
        return (math.nan, math.nan, math.nan, math.nan, -1.0)
    ux, uy = dx / dist, dy / dist
    ca = (l3 * l3 + dist * dist - l4 * l4) / (2.0 * l3 * dist)
    if not -1.0 <= ca <= 1.0:
        return (math.nan, math.nan, math.nan, math.nan, -1.0)
    sa = assembly * math.sqrt(1.0 - ca * ca)
    c13, s13 = ux * ca - uy * sa, uy * ca + ux * sa
    cx, cy = ax + l3 * c13 - bx, ay + l3 * s13 - by
    n = hypot(cx, cy)
    return (c13, s13, cx / n, cy / n, 1.0 - abs(ca))


@kernel
def kin_at(P, theta1, theta2, c13, s13, c24, s24):
    """All Jacobian terms at a closed pose (``_jacobian_terms`` of control.kinematics), in the
    field order of ``plant.Kin``. ``a`` holds the rows of A = M J_G (omega_B = A q_dot);
    ``g3``, ``g4`` rows 3, 4 of J_G; ``j`` is J (p_dot = J q_dot) row-major."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    k1, k2, k3, k4 = P[5], P[6], P[7], P[8]
    c1, s1, c2, s2 = math.cos(theta1), math.sin(theta1), math.cos(theta2), math.sin(theta2)
    D, a31, a32, a41, a42 = ckin.closure_terms((l1, l2, l3, l4, l5), s1, c1, s2, c2, s13, c13,
                                               s24, c24)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    inv = 1.0 / D if D != 0.0 else math.copysign(math.inf, D)
    g30, g31 = a31 * inv, a32 * inv
    g40, g41 = a41 * inv, a42 * inv
    theta3 = math.atan2(s13 * c1 - c13 * s1, c13 * c1 + s13 * s1)
    theta4 = math.atan2(s24 * c2 - c24 * s2, c24 * c2 + s24 * s2)
    ax, ay = l1 * c1, l1 * s1
    return (theta3, theta4, ax + l5 * c13, ay + l5 * s13, ax, ay, l2 * c2, l2 * s2,
            c13, s13, c24, s24, D, (g30, g31), (g40, g41),
            (e1x + e13x + e13x * g30, e13x * g31, e1y + e13y + e13y * g30, e13y * g31),
            # omega_B = M Phi_dot (Eqs. 10-11): thetaB3 = theta1 + theta3/k3, and so on
            ((1.0 / k1, 0.0), (0.0, 1.0 / k2), (1.0 + g30 / k3, g31 / k3),
             (g40 / k4, 1.0 + g41 / k4)))


@kernel
def pose_kin(P, theta1, theta2, assembly):
    """:func:`kin_at` of the pose (theta1, theta2) on the closure branch ``assembly``."""
    cl = closure(P, theta1, theta2, assembly)
    return kin_at(P, theta1, theta2, cl[0], cl[1], cl[2], cl[3])


@kernel
def inverse(P, side, px, py):
    """Working-mode inverse kinematics of one point (``control.kinematics.pose_trig``) on the
    elbow side ``side`` (+1 / -1): (True, theta1, theta2, c13, s13, c24, s24), or False and
    NaNs when the point is out of reach."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    r = hypot(px, py)
    if r == 0.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    ux, uy = px / r, py / r
    ca = (l1 * l1 + r * r - l5 * l5) / (2.0 * l1 * r)
    if not -1.0 <= ca <= 1.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    sa = side * math.sqrt(1.0 - ca * ca)
    c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
    dx, dy = px - l1 * c1, py - l1 * s1
    n = hypot(dx, dy)
    c13, s13 = dx / n, dy / n
    cx, cy = l1 * c1 + l3 * c13, l1 * s1 + l3 * s13
    rc = hypot(cx, cy)
    if rc == 0.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    vx, vy = cx / rc, cy / rc
    cb = (l2 * l2 + rc * rc - l4 * l4) / (2.0 * l2 * rc)
    if not -1.0 <= cb <= 1.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    sb = -side * math.sqrt(1.0 - cb * cb)
    c2, s2 = vx * cb - vy * sb, vy * cb + vx * sb
    ex, ey = cx - l2 * c2, cy - l2 * s2
    m = hypot(ex, ey)
    return (True, math.atan2(s1, c1), math.atan2(s2, c2), c13, s13, ex / m, ey / m)
