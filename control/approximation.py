"""Controller 2, ``approximation`` — force approximation in the passive FME (§3.1, Figs. 2, 4).

Eq. (1) leaves each brake one allowed torque sign s_i (from its velocity in slip, from the
hand torque in stick; see :mod:`brakebench.control.passive`), hence one available reference force
R_i = s_i W_i per brake (both ±W_i for a sticking brake nobody pushes). Their non-negative
combinations are the passive FME of this instant (§5.2: three adjacent regions when all four
brakes slip).

* F_d inside that cone: displayed exactly by the two available reference forces adjacent to
  it (F_d = α R̂_a + β R̂_b, α, β ≥ 0) — the "fully displayable region", γ = 0.
* F_d outside it: displayed by the nearest available reference force, with the magnitude of
  F_d's projection on it (the least-squares choice); γ is the angle between them (the paper's
  force approximation angle). At γ ≥ 90° nothing can be shown.
* F_d in the active region (F_d · v > 0 while the handle moves): nothing is displayed.

Torques are then scaled by one common factor into the brakes' limits.
"""

from __future__ import annotations

import math

from .passive import (
    TWO_PI,
    ZERO4,
    ControlParams,
    Decision,
    active_bits,
    allowed_signs,
    angle_between,
    ccw,
    displayed,
    hand_torque,
    in_pseudo_friction_cone,
    saturate,
    w_angles,
)


def available_forces(wx, wy, signs, w_dir=None) -> list[tuple[float, int, int, float]]:
    """(angle, brake, sign, |W_i|) of each reference force Eq. (1) allows this cycle.

    ``w_dir`` — :func:`brakebench.control.passive.w_angles` of the same W, if already computed."""
    out = []
    for i in range(4):
        n = math.hypot(wx[i], wy[i])
        if not n > 0.0:
            continue
        a = math.atan2(wy[i], wx[i]) if w_dir is None else w_dir[i]
        s = signs[i]
        if s >= 0:
            out.append((a % TWO_PI, i, 1, n))
        if s <= 0:
            out.append(((a + math.pi) % TWO_PI, i, -1, n))
    out.sort()
    return out


def approximate(wx, wy, signs, fdx: float, fdy: float,
                avail: list | None = None) -> tuple[list[float], str]:
    """Torques displaying F_d as well as the available reference forces allow (no limits).

    ``avail`` — :func:`available_forces` of the same W and signs, if already computed."""
    if avail is None:
        avail = available_forces(wx, wy, signs)
    tau = [0.0, 0.0, 0.0, 0.0]
    if not avail:
        return tau, "approx"
    ad = math.atan2(fdy, fdx) % TWO_PI
    fmag = math.hypot(fdx, fdy)
    n = len(avail)
    # the largest angular gap between consecutive available forces; the cone is its complement
    # (avail is sorted by angle in [0, 2π): only the last gap wraps)
    if n == 1:
        gap_i, gap = 0, TWO_PI
    else:
        gap_i, gap = 0, avail[1][0] - avail[0][0]
        for j in range(1, n - 1):
            g = avail[j + 1][0] - avail[j][0]
            if g > gap:
                gap_i, gap = j, g
        g = (avail[0][0] - avail[n - 1][0]) % TWO_PI
        if g > gap:
            gap_i, gap = n - 1, g
        gap = gap or TWO_PI  # all forces parallel: the gap is the whole circle
    lo = avail[gap_i]  # the gap runs counter-clockwise from lo to hi
    hi = avail[(gap_i + 1) % n]
    in_gap = gap >= math.pi - 1e-12 and 0.0 < (ad - lo[0]) % TWO_PI < gap  # ccw(lo, ad)
    if not in_gap:
        # F_d lies in the cone: bracket it between two adjacent available forces (gap < π)
        a = b = avail[0]
        for j in range(n):
            a, b = avail[j], avail[(j + 1) % n]
            if (ad - a[0]) % TWO_PI < ((b[0] - a[0]) % TWO_PI or TWO_PI):  # ccw(a, ad) < ccw(a, b)
                break
        ax, ay = math.cos(a[0]), math.sin(a[0])
        bx, by = math.cos(b[0]), math.sin(b[0])
        det = ax * by - ay * bx
        if ad == a[0] or abs(det) < 1e-12:  # F_d along a itself
            tau[a[1]] += a[2] * fmag * max(0.0, math.cos(ad - a[0])) / a[3]
            return tau, "exact"
        alpha = (fdx * by - fdy * bx) / det
        beta = (ax * fdy - ay * fdx) / det
        tau[a[1]] += a[2] * max(alpha, 0.0) / a[3]
        tau[b[1]] += b[2] * max(beta, 0.0) / b[3]
        return tau, "exact"
    # outside the passive FME: the nearest boundary reference force, F_d projected on it
    r = lo if ccw(lo[0], ad) <= ccw(ad, hi[0]) else hi
    proj = fmag * math.cos(ad - r[0])
    if proj > 0.0:
        tau[r[1]] += r[2] * proj / r[3]
    return tau, "approx"


def approximation_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    fdx, fdy = fd
    tau_h = hand_torque(wx, wy, fh[0], fh[1])
    signs, slip = allowed_signs(omega, tau_h, p)
    if fdx == 0.0 and fdy == 0.0:  # no F_d: nothing to display, and no cone (pfc is False)
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, False, "free", signs)
    w_dir = w_angles(wx, wy)
    pfc = in_pseudo_friction_cone(wx, wy, fdx, fdy, fh[0], fh[1], p, w_dir)
    vx, vy = v
    if math.hypot(vx, vy) > p.handle_speed_eps_m_per_s and fdx * vx + fdy * vy > 0.0:
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, pfc, "active", signs)
    tau, mode = approximate(wx, wy, signs, fdx, fdy, available_forces(wx, wy, signs, w_dir))
    tau = saturate(tau, p)
    dx, dy = displayed(wx, wy, tau)
    gamma = 0.0 if mode == "exact" else angle_between(fdx, fdy, dx, dy)
    return Decision(tuple(tau), dx, dy, gamma, active_bits(tau), slip, pfc, mode,
                    signs)
