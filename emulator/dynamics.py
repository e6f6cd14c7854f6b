"""Inertia and damping of the closed chain in the coordinates q = (theta1, theta2).

Kinetic energy T = 1/2 q_dot^T M(q) q_dot with (defaults in ``Design.plant``, see
:class:`brakebench.control.design.PlantParams`):

* links 1, 2: uniform rods pivoting at O (I = m l^2 / 3);
* link 3: uniform rod from A of length max(l3, l5) (it carries the handle), link 4: rod from B;
  each contributes m |v_cm|^2 + I_cm phi_dot^2 with phi3_dot = (1, 0) q_dot + J_G row 3;
* the handle mass at P: m_h J^T J;
* the four brake rotors on the brake shafts: sum I_Bi a_i a_i^T, with a_i the rows of
  A = M J_G -- reflected through the tendon ratios, so a rotor behind k4 = 0.1 weighs 100x;
* joint viscous friction on the four joints Phi: sum c_j g_j g_j^T (g_j rows of J_G).

Centrifugal/Coriolis terms are not modelled: at the bench's hand speeds (<= 0.2 m/s) they are
below 0.1 N. The integrator instead keeps the kinetic energy exact across the change of M(q)
within a step (see :mod:`brakebench.emulator.plant`), so the model stays passive.
"""

from __future__ import annotations

from brakebench.control.design import Design

from .kin import Kin

Sym2 = tuple[float, float, float]


def mass_matrix(design: Design, kin: Kin) -> Sym2:
    """(M00, M01, M11) of M(q) [kg m^2]."""
    l1, l2, l3, l4, l5 = design.l_m
    m1, m2, m3, m4 = design.plant.link_mass_kg
    mh = design.plant.handle_mass_kg
    m00 = m1 * l1 * l1 / 3.0
    m11 = m2 * l2 * l2 / 3.0
    m01 = 0.0
    # link 3: v_cm = l1 e1 q1_dot + (L3/2) e13 phi3_dot
    L3 = max(l3, l5)
    w0, w1 = 1.0 + kin.g3[0], kin.g3[1]
    ex, ey = -kin.s13 * 0.5 * L3, kin.c13 * 0.5 * L3
    c0x, c0y = -kin.ay + ex * w0, kin.ax + ey * w0
    c1x, c1y = ex * w1, ey * w1
    i3 = m3 * L3 * L3 / 12.0
    m00 += m3 * (c0x * c0x + c0y * c0y) + i3 * w0 * w0
    m01 += m3 * (c0x * c1x + c0y * c1y) + i3 * w0 * w1
    m11 += m3 * (c1x * c1x + c1y * c1y) + i3 * w1 * w1
    # link 4: v_cm = l2 e2 q2_dot + (l4/2) e24 phi4_dot
    w0, w1 = kin.g4[0], 1.0 + kin.g4[1]
    ex, ey = -kin.s24 * 0.5 * l4, kin.c24 * 0.5 * l4
    c0x, c0y = ex * w0, ey * w0
    c1x, c1y = -kin.by + ex * w1, kin.bx + ey * w1
    i4 = m4 * l4 * l4 / 12.0
    m00 += m4 * (c0x * c0x + c0y * c0y) + i4 * w0 * w0
    m01 += m4 * (c0x * c1x + c0y * c1y) + i4 * w0 * w1
    m11 += m4 * (c1x * c1x + c1y * c1y) + i4 * w1 * w1
    # handle
    j00, j01, j10, j11 = kin.j
    m00 += mh * (j00 * j00 + j10 * j10)
    m01 += mh * (j00 * j01 + j10 * j11)
    m11 += mh * (j01 * j01 + j11 * j11)
    # brake rotors, reflected through A = M J_G
    for (ax, ay), ib in zip(kin.a, design.plant.brake_rotor_inertia_kgm2, strict=True):
        m00 += ib * ax * ax
        m01 += ib * ax * ay
        m11 += ib * ay * ay
    return m00, m01, m11


def damping_matrix(design: Design, kin: Kin) -> Sym2:
    """Joint viscous friction in q coordinates [N m s/rad]."""
    c1, c2, c3, c4 = design.plant.joint_viscous_nms_per_rad
    g30, g31 = kin.g3
    g40, g41 = kin.g4
    return (
        c1 + c3 * g30 * g30 + c4 * g40 * g40,
        c3 * g30 * g31 + c4 * g40 * g41,
        c2 + c3 * g31 * g31 + c4 * g41 * g41,
    )


def energy(m: Sym2, v0: float, v1: float) -> float:
    return 0.5 * (m[0] * v0 * v0 + 2.0 * m[1] * v0 * v1 + m[2] * v1 * v1)
