"""One pose's kinematics on plain floats, for a :class:`Design`: conveniences over the kernel
module :mod:`brakebench.control.kernels.kin` (interpreted), where the formulas are written once.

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


@dataclass(frozen=True, slots=True)
class FastPose:
    theta: tuple[float, float, float, float]  #: Φ = (θ1, θ2, θ3, θ4) [rad]
    p_m: tuple[float, float]  #: handle position P [m]


def pose_from_brakes(design: Design, theta_b) -> FastPose:
    """Joint angles from brake-shaft angles (Eqs. 10–11 inverted) and the handle position."""
    theta = _kin.joint_angles(design.k, theta_b)
    return FastPose(theta=theta, p_m=_kin.handle(design.l_m, _kin.joint_trig(theta)))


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
        return _kin.handle_velocity(self.jt, self.D, dtheta1, dtheta2)


def force_map_f(design: Design, theta) -> FastForceMap:
    """:func:`brakebench.control.kernels.kin.force_map` at joint angles ``theta``."""
    wx, wy, jt, D, singular = _kin.force_map(design.l_m, design.k, _kin.joint_trig(theta))
    return FastForceMap(wx=wx, wy=wy, jt=jt, D=D, singular=singular)
