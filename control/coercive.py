"""Controller 3, ``coercive`` — coercive force approximation (§7, Fig. 11; Swanson & Book's SDOF).

In contact, one brake alone displays the wall: brake i applied with the others released makes
the reference force R_i, and the handle can then only move along Q_i — the path on which shaft
i stands still, which is perpendicular to R_i. The rule chooses the R_i whose path leads *out*
of the wall, in the force domain (§7): with φ_d the counter-clockwise angle from the hand force
F_h to F_d and φ_R the same for a reference force,

* φ_d ≤ π (e.g. moving right in Fig. 11): the available R nearest F_d with φ_R > φ_d;
* φ_d > π (moving left, as in §8):          the available R nearest F_d with φ_R < φ_d.

Why it works: with brake i alone the hand drives the handle along Q_i in the direction q with
F_h·q > 0, i.e. q at φ_R − 90° for φ_R in (0, π) and at φ_R + 90° for φ_R in (π, 2π); the path
leaves the wall (q·F_d > 0) iff sin(φ_R − φ_d) > 0, resp. < 0. The paper states the test by
the half-plane of φ_d; we apply it by the half-plane of φ_R, which is the same whenever R and
F_d lie on the same side of F_h (the paper's figures) and stays right when the hand pushes
almost straight into the wall (φ_d ≈ π) and the nearest R is on the other side of F_h — found
on the §8 script, where the φ_d form picked a path leading *into* the wall.

"Available" is Eq. (1) as for the other controllers. The chosen brake gets the torque of F_d's
projection on R (saturated at its limit, which at §8's 1e7 N/m is the usual case). Note: the
issue text says "locking the other brakes"; the paper (§7) activates *only* the chosen brake —
locking a second brake would leave the 2-DOF handle no path at all — so the others are released.

Out of contact, or with no usable hand-force direction, or when no reference force meets the
rule with γ < 90°, it falls back to :func:`brakebench.control.approximation.approximate`.
"""

from __future__ import annotations

import math

from .approximation import approximate, available_forces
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


def coercive_choice(wx, wy, signs, fd, fh, avail: list | None = None
                    ) -> tuple[int, int, float] | None:
    """(brake, sign, γ) chosen by the φ_R/φ_d rule, or None if no reference force qualifies."""
    fdx, fdy = fd
    ah = math.atan2(fh[1], fh[0])
    phi_d = (math.atan2(fdy, fdx) - ah) % TWO_PI  # ccw(F_h, F_d)
    pi = math.pi
    best = None
    best_g = pi / 2  # a choice must beat γ = 90°
    for a, i, s, _n in (avail if avail is not None else available_forces(wx, wy, signs)):
        phi_r = (a - ah) % TWO_PI  # ccw(F_h, R)
        if phi_r > phi_d if phi_r <= pi else phi_r < phi_d:
            g = phi_r - phi_d if phi_r > phi_d else phi_d - phi_r
            if g < best_g:
                best, best_g = (i, s, g), g
    return best


def coercive_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    fdx, fdy = fd
    tau_h = hand_torque(wx, wy, fh[0], fh[1])
    signs, slip = allowed_signs(omega, tau_h, p)
    if fdx == 0.0 and fdy == 0.0:  # no F_d: nothing to display, and no cone (pfc is False)
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, False, "free", signs)
    w_dir = w_angles(wx, wy)
    pfc = in_pseudo_friction_cone(wx, wy, fdx, fdy, fh[0], fh[1], p, w_dir)
    choice = None
    avail = available_forces(wx, wy, signs, w_dir)
    if math.hypot(fh[0], fh[1]) >= p.hand_force_eps_n:
        choice = coercive_choice(wx, wy, signs, fd, fh, avail)
    if choice is None:
        tau, mode = approximate(wx, wy, signs, fdx, fdy, avail)
    else:
        i, s, g = choice
        n = math.hypot(wx[i], wy[i])
        tau = [0.0, 0.0, 0.0, 0.0]
        tau[i] = s * math.hypot(fdx, fdy) * math.cos(g) / n
        mode = "coercive"
    tau = saturate(tau, p)
    dx, dy = displayed(wx, wy, tau)
    gamma = 0.0 if mode == "exact" else angle_between(fdx, fdy, dx, dy)
    return Decision(tuple(tau), dx, dy, gamma, active_bits(tau), slip, pfc, mode,
                    signs)
