"""Controller 4, ``smooth`` — the coercive approximation with smooth reference-force switching.

§8 and §9 of the paper: when the reference force in use changes (R1+ → R4+), the displayed force
jumps. On the §8 script most changes are not the paper's one R1+ → R4+ but one-cycle flicker
between the coercive choice and the two-brake fallback, where R1+ sits at the rule's half-plane
boundary (φ_R ≈ π) and the rule's test flips with the hand force's direction. Two remedies,
both with the passive constraint (Eq. 1) exact at every cycle:

* **Hysteresis on the choice** (``hysteresis_rad`` = h): the reference force used last cycle
  is kept while it is still available (Eq. 1), its γ < 90° and the coercive rule holds for it
  within h (φ_R ≤ π + h and φ_R > φ_d − h, or φ_R > π − h and φ_R < φ_d + h), unless the rule's
  own choice beats its γ by more than h.
* **A fade over time** (``blend_s`` = T): when the choice changes, the torques last shown are
  frozen and fade out linearly over T while the incoming ones fade in:
  τ = (1 − w) τ_out + w τ_in, w = (t − t_switch)/T. Each cycle, a frozen torque whose sign
  Eq. (1) no longer allows (the shaft now slips the other way, or the hand now pushes it the
  other way) is dropped at once; τ_in is the coercive torque of this cycle. Both are within the
  limits, so their convex combination is too.

The fade does not apply at a fresh contact (none in the last T) or to leaving the wall (F_d = 0
releases the brakes at once, as in ``coercive``): a wall that ramped in would be soft, a release
that ramped out would hold the handle where no force is wanted.

The memory (:class:`SmoothMemory`) travels through
:attr:`brakebench.control.cycle.CycleResult.memory`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .approximation import approximate, available_forces
from .coercive import coercive_choice, coercive_torques
from .passive import (
    TWO_PI,
    ZERO4,
    ControlParams,
    Decision,
    active_bits,
    allowed_signs,
    angle_between,
    displayed,
    hand_torque,
    in_pseudo_friction_cone,
    saturate,
    w_angles,
)


class SmoothMemory(NamedTuple):
    key: tuple  #: ("c", brake, sign) for a coercive choice, ("a",) for the fallback, () none yet
    tau_out: tuple[float, float, float, float]  #: torques fading out (frozen at the switch)
    t_switch_s: float  #: plant time of the last change of choice
    last_tau: tuple[float, float, float, float]  #: torques of the last cycle in contact
    t_last_s: float  #: plant time of the last cycle in contact


START = SmoothMemory((), ZERO4, -math.inf, ZERO4, -math.inf)


def _rule_holds(phi_r: float, phi_d: float, h: float) -> bool:
    """The coercive rule (see :mod:`brakebench.control.coercive`) with a slack of h."""
    pi = math.pi
    return (phi_r <= pi + h and phi_r > phi_d - h) or (phi_r > pi - h and phi_r < phi_d + h)


def _keep(avail, key, fd, fh, best, h: float):
    """(brake, sign, γ) of last cycle's coercive choice if the hysteresis keeps it, else None."""
    if not key or key[0] != "c":
        return None
    _, i0, s0 = key
    for a, i, s, _n in avail:
        if i == i0 and s == s0:
            ah = math.atan2(fh[1], fh[0])
            phi_d = (math.atan2(fd[1], fd[0]) - ah) % TWO_PI
            phi_r = (a - ah) % TWO_PI
            g = abs(phi_r - phi_d)
            if g > math.pi:
                g = TWO_PI - g
            if g < math.pi / 2 and _rule_holds(phi_r, phi_d, h) and (
                    best is None or best[2] > g - h):
                return i0, s0, g
            return None
    return None


def smooth_control(wx, wy, omega, fd, fh, v, p: ControlParams, memory, t_s: float,
                   guide=None, p_m=None) -> tuple[Decision, SmoothMemory]:
    """``memory``: what the last cycle returned (None: a fresh start); ``t_s``: plant time."""
    mem = START if memory is None else memory
    fdx, fdy = fd
    tau_h = hand_torque(wx, wy, fh[0], fh[1])
    signs, slip = allowed_signs(omega, tau_h, p)
    if fdx == 0.0 and fdy == 0.0:  # out of contact: release at once (no fade)
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, False, "free", signs), mem
    w_dir = w_angles(wx, wy)
    pfc = in_pseudo_friction_cone(wx, wy, fdx, fdy, fh[0], fh[1], p, w_dir)
    avail = available_forces(wx, wy, signs, w_dir)
    choice = None
    if math.hypot(fh[0], fh[1]) >= p.hand_force_eps_n:
        choice = coercive_choice(wx, wy, signs, fd, fh, avail)
        if p.hysteresis_rad > 0.0:
            kept = _keep(avail, mem.key, fd, fh, choice, p.hysteresis_rad)
            if kept is not None:
                choice = kept
    if choice is None:
        tau, mode = approximate(wx, wy, signs, fdx, fdy, avail)
        key = ("a",)
    else:
        i, s, g = choice
        tau = coercive_torques(wx, wy, fdx, fdy, i, s, g)
        mode = "coercive"
        key = ("c", i, s)
    tau = saturate(tau, p)
    tau_out, t_switch = mem.tau_out, mem.t_switch_s
    if key != mem.key:
        fresh = not (t_s - mem.t_last_s <= p.blend_s)  # no contact in the last T (or NaN)
        tau_out, t_switch = mem.last_tau, (-math.inf if fresh else t_s)
    w = (t_s - t_switch) / p.blend_s if p.blend_s > 0.0 else 1.0
    if w < 1.0:  # (NaN: no fade)
        if w < 0.0:
            w = 0.0
        out = [0.0, 0.0, 0.0, 0.0]
        for j in range(4):
            t = tau_out[j]
            sj = signs[j]
            if sj == 0 or (t > 0.0 and sj > 0) or (t < 0.0 and sj < 0):
                out[j] = t  # Eq. (1): a frozen torque keeps only a sign still allowed
        tau = saturate([(1.0 - w) * out[j] + w * tau[j] for j in range(4)], p)
        mode = "blend"
    tau = tuple(tau)
    dx, dy = displayed(wx, wy, tau)
    gamma = 0.0 if mode == "exact" else angle_between(fdx, fdy, dx, dy)
    return (Decision(tau, dx, dy, gamma, active_bits(tau), slip, pfc, mode, signs),
            SmoothMemory(key, tau_out, t_switch, tau, t_s))
