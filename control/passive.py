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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from .fme import LABELS

TWO_PI = 2.0 * math.pi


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


def _sgn(x: float) -> int:
    return (x > 0.0) - (x < 0.0)


def ccw(a: float, b: float) -> float:
    """Counter-clockwise angle from direction a to direction b, in [0, 2π)."""
    return (b - a) % TWO_PI


def pinv_apply(wx, wy, fx: float, fy: float) -> list[float]:
    """Least-norm τ with W τ = F: τ = Wᵀ (W Wᵀ)⁻¹ F. Zeros if W W ᵀ is singular."""
    x0, x1, x2, x3 = wx
    y0, y1, y2, y3 = wy
    sxx = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3
    syy = y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3
    sxy = x0 * y0 + x1 * y1 + x2 * y2 + x3 * y3
    det = sxx * syy - sxy * sxy
    if not det > 1e-300 or not math.isfinite(det):
        return [0.0, 0.0, 0.0, 0.0]
    ux = (syy * fx - sxy * fy) / det
    uy = (-sxy * fx + sxx * fy) / det
    return [x0 * ux + y0 * uy, x1 * ux + y1 * uy, x2 * ux + y2 * uy, x3 * ux + y3 * uy]


def allowed_signs(omega, tau_h, p: ControlParams) -> tuple[tuple[int, ...], tuple[bool, ...]]:
    """Per brake, the only torque sign Eq. (1) allows (+1/−1), or 0 = either (stick, no τ_h)."""
    eps_w, eps_t = p.stick_speed_rad_per_s, p.hand_torque_eps_nm
    signs = []
    slip = []
    for i in range(4):
        w = omega[i]
        if w > eps_w:
            slip.append(True)
            signs.append(-1)  # Eq. (1a): oppose the motion
        elif w < -eps_w:
            slip.append(True)
            signs.append(1)
        else:
            slip.append(False)
            t = tau_h[i]
            signs.append(-1 if t > eps_t else (1 if t < -eps_t else 0))  # Eq. (1b)
    return tuple(signs), tuple(slip)


def saturate(tau: list[float], p: ControlParams) -> list[float]:
    """Scale all torques by one factor so every |τ_i| ≤ τ_max,i: the force keeps its direction.

    Returns ``tau`` itself when it is within the limits."""
    m = p.tau_max_nm
    f = 1.0
    for i in range(4):
        t = tau[i]
        a = t if t >= 0.0 else -t
        if a > m[i] and m[i] < f * a:
            f = m[i] / a
    if f < 1.0:
        return [t * f for t in tau]
    return tau


def displayed(wx, wy, tau) -> tuple[float, float]:
    return (wx[0] * tau[0] + wx[1] * tau[1] + wx[2] * tau[2] + wx[3] * tau[3],
            wy[0] * tau[0] + wy[1] * tau[1] + wy[2] * tau[2] + wy[3] * tau[3])


def angle_between(ax: float, ay: float, bx: float, by: float) -> float:
    na, nb = math.hypot(ax, ay), math.hypot(bx, by)
    if na == 0.0 or nb == 0.0:
        return math.nan
    ax, ay, bx, by = ax / na, ay / na, bx / nb, by / nb
    return math.atan2(abs(ax * by - ay * bx), ax * bx + ay * by)


def active_bits(tau) -> int:
    t0, t1, t2, t3 = tau
    return ((1 if t0 > 0.0 else 2 if t0 < 0.0 else 0)
            | (4 if t1 > 0.0 else 8 if t1 < 0.0 else 0)
            | (16 if t2 > 0.0 else 32 if t2 < 0.0 else 0)
            | (64 if t3 > 0.0 else 128 if t3 < 0.0 else 0))


def w_angles(wx, wy) -> tuple[float, float, float, float]:
    """Direction atan2(W_i) of each brake's reference force +W_i (computed once per cycle and
    shared by :func:`in_pseudo_friction_cone` and ``approximation.available_forces``)."""
    atan2 = math.atan2
    return (atan2(wy[0], wx[0]), atan2(wy[1], wx[1]), atan2(wy[2], wx[2]), atan2(wy[3], wx[3]))


def in_pseudo_friction_cone(wx, wy, fdx: float, fdy: float, fhx: float, fhy: float,
                            p: ControlParams, w_dir=None) -> bool:
    """F_h in the region opposite the one holding F_d (§5.2) ⇔ −F_h is in F_d's region.

    ``w_dir`` — :func:`w_angles` of the same W, if already computed."""
    if math.hypot(fhx, fhy) < p.hand_force_eps_n or (fdx == 0.0 and fdy == 0.0):
        return False
    ad = math.atan2(fdy, fdx)
    pi = math.pi
    for i in range(4):
        if wx[i] == 0.0 and wy[i] == 0.0:
            return False
    a0, a1, a2, a3 = w_angles(wx, wy) if w_dir is None else w_dir
    rs = (a0, a0 + pi, a1, a1 + pi, a2, a2 + pi, a3, a3 + pi)  # the eight reference forces
    # start of F_d's region: the reference force with the smallest CCW angle up to F_d;
    # its size: the smallest positive CCW angle from there to another reference force
    best_rel, start = TWO_PI, 0.0
    for r in rs:
        rel = (ad - r) % TWO_PI
        if rel < best_rel:
            best_rel, start = rel, r
    size = TWO_PI
    for r in rs:
        g = (r - start) % TWO_PI
        if 0.0 < g < size:
            size = g
    return (math.atan2(-fhy, -fhx) - start) % TWO_PI < size


def hand_torque(wx, wy, fhx: float, fhy: float) -> list[float]:
    return pinv_apply(wx, wy, fhx, fhy)


def passive_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    """Controller 1: least-norm allocation of F_d, then Eq. (1) per brake."""
    fdx, fdy = fd
    tau_h = hand_torque(wx, wy, fh[0], fh[1])
    signs, slip = allowed_signs(omega, tau_h, p)
    if fdx == 0.0 and fdy == 0.0:  # no F_d: nothing to display, and no cone (pfc is False)
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, False, "free", signs)
    pfc = in_pseudo_friction_cone(wx, wy, fdx, fdy, fh[0], fh[1], p)
    tau_d = pinv_apply(wx, wy, fdx, fdy)
    tau = [t if (s == 0 or _sgn(t) == s) else 0.0 for t, s in zip(tau_d, signs, strict=True)]
    tau = saturate(tau, p)
    dx, dy = displayed(wx, wy, tau)
    return Decision(tuple(tau), dx, dy, angle_between(fdx, fdy, dx, dy), active_bits(tau), slip,
                    pfc, "passive", signs)
