"""The passive constraint (Eq. 1) and the naive ``passive`` controller.

A brake only produces torque against its shaft's motion: in slip (θ̇ ≠ 0) the torque is
−sgn(θ̇)|τ_d| or nothing (Eq. 1a); in stick (θ̇ = 0) it can hold against the torque τ_h the
operator applies, and only that (Eq. 1b). Each brake therefore allows at most one torque sign
per cycle — :func:`allowed_signs` — and the reference force it can show is R_i = s_i W_i.

The operator's torque on the brake shafts, τ_h, is not unique for the redundant 5-bar (four
shafts, two handle DOFs). We take the least-norm distribution τ_h = W⁺ F_h (F_h is the hand
force measured at the handle; W⁺ = Wᵀ(W Wᵀ)⁻¹); for the serial two-link arm this is exactly
τ_h = Jᵀ F_h, the paper's definition.

Controller 1, ``passive``: the desired force is allocated least-norm, τ_d = W⁺ F_d, and Eq. (1)
is applied brake by brake — a brake that would have to push is released. The displayed force is
whatever the surviving brakes make; γ is its angle to F_d.

Everything here is plain floats on one pose: W is given as two rows ``wx``, ``wy`` of four.
The formulas are the kernels of :mod:`brakebench.control.kernels.control` (one source for the
Python and the compiled cycle); this module adapts them to :class:`ControlParams` and
:class:`Decision`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from brakebench import jit

from .fme import LABELS

_ctl = jit.interpreted("brakebench.control.kernels.control")

TWO_PI = _ctl.TWO_PI


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Thresholds and limits of one controller instance (SI)."""

    tau_max_nm: tuple[float, float, float, float] = (2.0, 2.0, 2.0, 2.0)
    #: |θ̇_B| above this is slip (Eq. 1a); below, stick (Eq. 1b). Default ≈ a few encoder
    #: counts per 10 ms at 40 000 counts/rev.
    stick_speed_rad_per_s: float = 0.05
    #: |τ_h| below this (N·m) leaves a sticking brake free to hold either way.
    hand_torque_eps_nm: float = 1e-3
    #: |F_h| below this (N) means the hand force has no direction (coercive rule off, no PFC).
    hand_force_eps_n: float = 0.05
    #: |v| below this (m/s) counts as "not moving" (stuck time; active-region test off).
    handle_speed_eps_m_per_s: float = 1e-3
    #: ``smooth``: time over which the outgoing torques fade into the incoming ones when the
    #: reference force in use changes (0: no fade, a plain switch)
    blend_s: float = 0.010
    #: ``smooth``: the reference force in use is kept while the coercive rule still holds within
    #: this angle and no other beats its γ by more than it (0: no hysteresis)
    hysteresis_rad: float = 0.035
    #: ``pathfollow``: distance over which the steered direction turns back to the path (the
    #: velocity field u = σ t − (e / L) n, normalised)
    converge_m: float = 0.01
    #: ``pathfollow``: motion within this angle of u is left free (no brake)
    deadband_rad: float = 0.035


class Decision(NamedTuple):
    """What a controller decided for one cycle, and why (the per-cycle report).

    An immutable NamedTuple rather than a frozen dataclass: one is made every control cycle,
    and a frozen dataclass's ``__init__`` (one ``object.__setattr__`` per field) costs ~1.1 µs
    against ~0.3 µs here (``bench/bench_loop.py --only compute``)."""

    tau_nm: tuple[float, float, float, float]  #: signed torque each brake is expected to make
    fx_n: float  #: displayed force F_disp = W τ (what the brakes show if they behave as expected)
    fy_n: float
    gamma_rad: float  #: angle between F_d and F_disp; 0 = exact, NaN when nothing is displayed
    active: int  #: bit j set ⇔ reference force LABELS[j] is in use
    slip: tuple[bool, bool, bool, bool]
    pfc: bool  #: F_h lies in the pseudo friction cone: the region opposite F_d (§3.2, §5.2)
    #: "free" (no F_d) | "exact" | "approx" | "active" | "coercive" | "passive" | "singular"
    mode: str
    #: per brake, the torque sign Eq. (1) allowed this cycle: +1 or −1 (only that sign), 0
    #: (either: a sticking brake nobody pushes). The available reference forces are s_i W_i.
    signs: tuple[int, int, int, int] = (0, 0, 0, 0)

    @property
    def active_labels(self) -> list[str]:
        return [LABELS[j] for j in range(8) if self.active >> j & 1]


ZERO4 = (0.0, 0.0, 0.0, 0.0)
NO_SLIP = (False, False, False, False)
_new = tuple.__new__  # a NamedTuple from a tuple without its __new__'s argument handling
_MODES = _ctl.MODES


def decision(d: tuple) -> Decision:
    """The :class:`Decision` of a kernel's decision tuple (its mode a code)."""
    return _new(Decision, (d[0], d[1], d[2], d[3], d[4], d[5], d[6], _MODES[d[7]], d[8]))


def ccw(a: float, b: float) -> float:
    """Counter-clockwise angle from direction a to direction b, in [0, 2π)."""
    return (b - a) % TWO_PI


def pinv_apply(wx, wy, fx: float, fy: float) -> list[float]:
    """Least-norm τ with W τ = F: τ = Wᵀ (W Wᵀ)⁻¹ F. Zeros if W W ᵀ is singular."""
    return list(_ctl.pinv_apply(wx, wy, fx, fy))


def allowed_signs(omega, tau_h, p: ControlParams) -> tuple[tuple[int, ...], tuple[bool, ...]]:
    """Per brake the only torque sign Eq. (1) allows (+1/−1), or 0 = either (stick, no τ_h),
    and whether it slips."""
    return _ctl.allowed_signs(omega, tau_h, p.stick_speed_rad_per_s, p.hand_torque_eps_nm)


def saturate(tau, p: ControlParams):
    """Scale all torques by one factor so every |τ_i| ≤ τ_max,i: the force keeps its direction.

    Returns ``tau`` itself when it is within the limits."""
    return _ctl.saturate(tau, p.tau_max_nm)


displayed = _ctl.displayed  #: F_disp = W τ
angle_between = _ctl.angle_between  #: the angle between two vectors (NaN if one is zero)
active_bits = _ctl.active_bits  #: bit 2i: +W_i in use, bit 2i + 1: −W_i
#: direction atan2(W_i) of each brake's reference force +W_i (computed once per cycle and
#: shared by :func:`in_pseudo_friction_cone` and ``approximation.available_forces``)
w_angles = _ctl.w_angles


def in_pseudo_friction_cone(wx, wy, fdx: float, fdy: float, fhx: float, fhy: float,
                            p: ControlParams, w_dir=None) -> bool:
    """F_h in the region opposite the one holding F_d (§5.2) ⇔ −F_h is in F_d's region.

    ``w_dir`` — :func:`w_angles` of the same W, if already computed."""
    return _ctl.pseudo_friction_cone(wx, wy, fdx, fdy, fhx, fhy, p.hand_force_eps_n,
                                     w_angles(wx, wy) if w_dir is None else w_dir)


def hand_torque(wx, wy, fhx: float, fhy: float):
    """τ_h = W⁺ F_h, the operator's least-norm torque on the brake shafts."""
    return _ctl.pinv_apply(wx, wy, fhx, fhy)


def control_decision(code: int, wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    """The :class:`Decision` of the memoryless controller ``code``
    (:data:`brakebench.control.kernels.control.CONTROLLER_CODES`)."""
    return decision(_ctl.control(code, wx, wy, omega, fd, fh, v, p.tau_max_nm,
                                 p.stick_speed_rad_per_s, p.hand_torque_eps_nm,
                                 p.hand_force_eps_n, p.handle_speed_eps_m_per_s))


def passive_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    """Controller 1: least-norm allocation of F_d, then Eq. (1) per brake."""
    return control_decision(0, wx, wy, omega, fd, fh, v, p)
