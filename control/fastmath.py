"""Plain-float per-cycle kinematics for the control loop (one pose, no numpy).

The vectorised functions in :mod:`brakebench.control.kinematics` cost tens of microseconds per call
on a single pose because every numpy operation on a 2×4 array carries ~1 µs of call overhead. The
loop needs one pose per cycle, so this module repeats the same formulas on Python floats:

* :func:`pose_from_brakes` — Eqs. (10–11) inverted (Φ = M⁻¹ θB) and the handle P on link 3;
* :func:`force_map_f` — W = J⁻ᵀ J_Gᵀ Mᵀ (Eq. 15 with τ = Mᵀ τ_B), as two rows of four floats,
  plus the scaled Jacobian J̃ = D·J and D for the handle velocity v = J θ̇_a.

``tests/test_controllers_fastmath.py`` checks both against the vectorised code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .design import Design
from .kinematics import SINGULAR_RTOL


@dataclass(frozen=True, slots=True)
class FastPose:
    theta: tuple[float, float, float, float]  #: Φ = (θ1, θ2, θ3, θ4) [rad]
    p_m: tuple[float, float]  #: handle position P [m]


def pose_from_brakes(design: Design, theta_b) -> FastPose:
    """Joint angles from brake-shaft angles (Eqs. 10–11 inverted) and the handle position."""
    theta = joint_angles_f(design, theta_b)
    return FastPose(theta=theta, p_m=handle_f(design, joint_trig(theta)))


def joint_angles_f(design: Design, theta_b) -> tuple[float, float, float, float]:
    """Φ = M⁻¹ θB (Eqs. 10–11 inverted)."""
    k1, k2, k3, k4 = design.k
    tb1, tb2, tb3, tb4 = theta_b
    t1 = k1 * tb1
    t2 = k2 * tb2
    return (t1, t2, k3 * (tb3 - t1), k4 * (tb4 - t2))


def joint_trig(theta) -> tuple[float, float, float, float, float, float, float, float]:
    """(sin θ1, cos θ1, sin θ2, cos θ2, sin φ3, cos φ3, sin φ4, cos φ4), φ3 = θ1 + θ3,
    φ4 = θ2 + θ4: the only trigonometry of a cycle, shared by the pose, the loop-closure
    check and the force map (pass it as ``trig``)."""
    t1, t2, t3, t4 = theta
    phi3, phi4 = t1 + t3, t2 + t4
    sin, cos = math.sin, math.cos
    return (sin(t1), cos(t1), sin(t2), cos(t2), sin(phi3), cos(phi3), sin(phi4), cos(phi4))


def handle_f(design: Design, trig) -> tuple[float, float]:
    """The handle P on link 3 from :func:`joint_trig`."""
    l1, l5 = design.l_m[0], design.l_m[4]
    s1, c1, _, _, s13, c13, _, _ = trig
    return (l1 * c1 + l5 * c13, l1 * s1 + l5 * s13)


def closure_error_m(design: Design, theta, trig=None) -> float:
    """|C from chain 1 − C from chain 2|: zero for a consistent set of four joint angles.

    Four encoders measure a 2-DOF mechanism, so the loop closure is a free consistency check:
    a frozen or slipping encoder shows up here as soon as the handle moves.
    ``trig`` — :func:`joint_trig` of ``theta``, if already computed.
    """
    l1, l2, l3, l4, _ = design.l_m
    s1, c1, s2, c2, s13, c13, s24, c24 = joint_trig(theta) if trig is None else trig
    cx = l1 * c1 + l3 * c13 - l2 * c2 - l4 * c24
    cy = l1 * s1 + l3 * s13 - l2 * s2 - l4 * s24
    return math.hypot(cx, cy)


@dataclass(frozen=True, slots=True)
class FastForceMap:
    """W (rows ``wx``, ``wy``: handle force [N] per N·m on each brake shaft) and J̃, D."""

    wx: tuple[float, float, float, float]
    wy: tuple[float, float, float, float]
    jt: tuple[float, float, float, float]  #: J̃ = D·J row-major (a, b, c, d)
    D: float
    singular: bool  #: parallel or serial singularity: W is not finite

    def handle_velocity(self, dtheta1: float, dtheta2: float) -> tuple[float, float]:
        """v = J θ̇_a = J̃ θ̇_a / D (Eq. 14's Jacobian)."""
        if self.singular:
            return (math.nan, math.nan)
        return handle_velocity_f(self.jt, self.D, dtheta1, dtheta2)


def handle_velocity_f(jt, D: float, dtheta1: float, dtheta2: float) -> tuple[float, float]:
    """v = J θ̇_a = J̃ θ̇_a / D for a regular pose."""
    a, b, c, d = jt
    return ((a * dtheta1 + b * dtheta2) / D, (c * dtheta1 + d * dtheta2) / D)


def force_map_f(design: Design, theta) -> FastForceMap:
    """The formulas of :func:`brakebench.control.kinematics.scaled_jacobians` and ``force_map`` on
    floats."""
    wx, wy, jt, D, singular = force_map_tuple(design, theta)
    return FastForceMap(wx=wx, wy=wy, jt=jt, D=D, singular=singular)


def closure_terms(l_m, s1, c1, s2, c2, s13, c13, s24, c24):
    """D = l3 l4 sin(φ3 − φ4) and D·J_G's rows 3, 4 (a31, a32, a41, a42) on floats.

    The formulas of :func:`brakebench.control.kinematics.scaled_jacobians`: the closure solved for
    θ̇3, θ̇4 (Eq. 12) with adj(K) = [[−l4 c24, −l4 s24], [−l3 c13, −l3 s13]]. Shared by the
    loop's fast path and the emulator's per-step kinematics (``emulator/kin.py``).
    """
    l1, l2, l3, l4, _ = l_m
    D = l3 * l4 * (s13 * c24 - c13 * s24)
    r1x, r1y = l1 * s1 + l3 * s13, -(l1 * c1 + l3 * c13)
    r2x, r2y = -(l2 * s2 + l4 * s24), l2 * c2 + l4 * c24
    a31 = -l4 * (c24 * r1x + s24 * r1y)
    a32 = -l4 * (c24 * r2x + s24 * r2y)
    a41 = -l3 * (c13 * r1x + s13 * r1y)
    a42 = -l3 * (c13 * r2x + s13 * r2y)
    return D, a31, a32, a41, a42


def force_map_tuple(design: Design, theta, trig=None):
    """:func:`force_map_f` as a plain ``(wx, wy, jt, D, singular)`` tuple (the hot path).

    ``trig`` — :func:`joint_trig` of ``theta``, if already computed."""
    l1, l2, l3, l4, l5 = design.l_m
    k1, k2, k3, k4 = design.k
    s1, c1, s2, c2, s13, c13, s24, c24 = joint_trig(theta) if trig is None else trig
    D, a31, a32, a41, a42 = closure_terms(design.l_m, s1, c1, s2, c2, s13, c13, s24, c24)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    a = D * (e1x + e13x) + e13x * a31
    c = D * (e1y + e13y) + e13y * a31
    b = e13x * a32
    d = e13y * a32
    det = a * d - b * c
    # adj(J̃)ᵀ = [[d, −c], [−b, a]];  N1 = adj(J̃)ᵀ J̃_Gᵀ
    # with J̃_Gᵀ = [[D, 0, a31, a41], [0, D, a32, a42]]
    n0x, n1x, n2x, n3x = d * D, -c * D, d * a31 - c * a32, d * a41 - c * a42
    n0y, n1y, n2y, n3y = -b * D, a * D, -b * a31 + a * a32, -b * a41 + a * a42
    scale = math.hypot(a, c) * math.hypot(b, d)
    singular = abs(D) <= SINGULAR_RTOL * l3 * l4 or abs(det) <= SINGULAR_RTOL * max(scale, 1e-300)
    if singular:
        nan4 = (math.nan,) * 4
        return nan4, nan4, (a, b, c, d), D, True
    inv = 1.0 / det
    # · Mᵀ: columns (N1₀/k1, N1₁/k2, N1₀ + N1₂/k3, N1₁ + N1₃/k4)
    wx = (n0x / k1 * inv, n1x / k2 * inv, (n0x + n2x / k3) * inv, (n1x + n3x / k4) * inv)
    wy = (n0y / k1 * inv, n1y / k2 * inv, (n0y + n2y / k3) * inv, (n1y + n3y / k4) * inv)
    return wx, wy, (a, b, c, d), D, False
