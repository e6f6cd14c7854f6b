"""Plain-float per-cycle kinematics for one pose: conveniences over :mod:`.kernels.kin`.

The formulas are written once, in the kernel module :mod:`brakebench.control.kernels.kin`
(interpreted here); this module adapts them to a :class:`Design`:

* :func:`pose_from_brakes` — Eqs. (10–11) inverted (Φ = M⁻¹ θB) and the handle P on link 3;
* :func:`force_map_f` — W = J⁻ᵀ J_Gᵀ Mᵀ (Eq. 15 with τ = Mᵀ τ_B), as two rows of four floats,
  plus the scaled Jacobian J̃ = D·J and D for the handle velocity v = J θ̇_a.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from brakebench import jit

from .design import Design

_kin = jit.interpreted("brakebench.control.kernels.kin")

#: D and D·J_G's rows 3, 4 (:func:`brakebench.control.kernels.kin.closure_terms`)
closure_terms = _kin.closure_terms
joint_trig = _kin.joint_trig
handle_velocity_f = _kin.handle_velocity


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
    return _kin.joint_angles(design.k, theta_b)


def handle_f(design: Design, trig) -> tuple[float, float]:
    """The handle P on link 3 from :func:`joint_trig`."""
    return _kin.handle(design.l_m, trig)


def closure_error_m(design: Design, theta, trig=None) -> float:
    """|C from chain 1 − C from chain 2|: zero for a consistent set of four joint angles.

    ``trig`` — :func:`joint_trig` of ``theta``, if already computed."""
    return _kin.closure_error(design.l_m, joint_trig(theta) if trig is None else trig)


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


def force_map_f(design: Design, theta) -> FastForceMap:
    """:func:`brakebench.control.kernels.kin.force_map` at joint angles ``theta``."""
    wx, wy, jt, D, singular = force_map_tuple(design, theta)
    return FastForceMap(wx=wx, wy=wy, jt=jt, D=D, singular=singular)


def force_map_tuple(design: Design, theta, trig=None):
    """:func:`force_map_f` as a plain ``(wx, wy, jt, D, singular)`` tuple.

    ``trig`` — :func:`joint_trig` of ``theta``, if already computed."""
    return _kin.force_map(design.l_m, design.k, joint_trig(theta) if trig is None else trig)
