"""Controller 5, ``pathfollow`` — steer the direction of motion along a guide (after ref. 15).

Brakes only resist, so a brake cannot push the handle onto the path; what it can do is take a
direction of motion away. Brake i held (its shaft at rest) leaves the handle free along one
direction only, q_i ⊥ W_i (power: θ̇_Bi = W_i · v, so θ̇_Bi = 0 ⇔ v ⊥ W_i), and the hand drives
it there; a held brake does no work, so along q_i it adds no drag. With four brakes there are
four such directions at every pose. The controller steers by choosing, cycle by cycle, which
one (if any) to hold, so that the motion the hand can still make turns toward a desired
direction u (a velocity field around the guide):

1. Nearest point p* on the guide, tangent t, signed lateral offset e = (p − p*) · n
   (n = t turned +90°); travel sense σ = sign(v · t) while moving, else sign(F_h · t).
   u = normalise(σ t − (e / L) n), L = ``converge_m``.
2. Direction of motion: v while |v| > ``handle_speed_eps_m_per_s``, else F_h (where the hand
   would take a free handle). Its angle to u is ε (counter-clockwise positive).
3. |ε| ≤ ``deadband_rad``: every brake free (nothing displayed).
4. Otherwise hold the brake whose q_i (oriented along u) turns the motion back across u by the
   least: among the q_i on the other side of u from the motion, the nearest to u; if none is,
   the one nearest u. Brakes that can hold the hand's push across q_i (|F_h · W_i| / |W_i|²
   ≤ τ_max,i, inertia neglected) come before those that cannot. The held brake gets its full
   torque τ_max with the sign Eq. (1) allows (against its slip, or against the hand's torque
   in stick; a sticking brake nobody pushes gets the sign opposing W_i · F_h, either being
   allowed).

Steering between two q_i on either side of u makes the motion follow u on average (a
cycle-rate zig-zag). With no guide in the scene the controller is ``coercive``; so it is in
every cycle in which the handle is inside a wall, circle or polygon of the scene: the other
primitives keep constraining while a guide is followed (steering alone would let the hand
drive the handle through an obstacle, since the held brake's free direction q_i may lead into
it), and F_d there is the scene's sum as for every controller. γ is reported
against F_d (the guide's band spring), as for the other controllers; inside the band F_d = 0
and γ is undefined.
"""

from __future__ import annotations

import math

from .coercive import coercive_control
from .passive import (
    ZERO4,
    ControlParams,
    Decision,
    active_bits,
    allowed_signs,
    angle_between,
    displayed,
    hand_torque,
    in_pseudo_friction_cone,
)


def steer_direction(guide, x_m: float, y_m: float, v, fh, p: ControlParams
                    ) -> tuple[float, float]:
    """The unit direction u the handle should move in (step 1)."""
    tx, ty = guide.tx, guide.ty
    nx, ny = -ty, tx
    e = (x_m - guide.px_m) * nx + (y_m - guide.py_m) * ny
    along = v[0] * tx + v[1] * ty
    if math.hypot(v[0], v[1]) <= p.handle_speed_eps_m_per_s:
        along = fh[0] * tx + fh[1] * ty
    sigma = -1.0 if along < 0.0 else 1.0
    k = e / p.converge_m if p.converge_m > 0.0 else 0.0
    ux, uy = sigma * tx - k * nx, sigma * ty - k * ny
    n = math.hypot(ux, uy)
    return ux / n, uy / n


def pathfollow_control(wx, wy, omega, fd, fh, v, p: ControlParams, memory=None,
                       t_s: float = 0.0, guide=None, p_m=(0.0, 0.0), constrained: bool = False
                       ) -> tuple[Decision, None]:
    """``guide``: the nearest guide's :class:`brakebench.control.guide.Nearest` at the handle
    position ``p_m`` (None: no guide, the ``coercive`` controller). ``constrained``: the
    handle is inside a wall, circle or polygon of the scene; the ``coercive`` controller then
    displays F_d (every primitive's penalty, the guide's included) instead of steering."""
    if guide is None or constrained:
        return coercive_control(wx, wy, omega, fd, fh, v, p), None
    fdx, fdy = fd
    tau_h = hand_torque(wx, wy, fh[0], fh[1])
    signs, slip = allowed_signs(omega, tau_h, p)
    pfc = in_pseudo_friction_cone(wx, wy, fdx, fdy, fh[0], fh[1], p)
    ux, uy = steer_direction(guide, p_m[0], p_m[1], v, fh, p)
    if math.hypot(v[0], v[1]) > p.handle_speed_eps_m_per_s:
        mx, my = v
    elif math.hypot(fh[0], fh[1]) >= p.hand_force_eps_n:
        mx, my = fh
    else:  # neither motion nor a push: nothing to steer
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, pfc, "free", signs), None
    eps = math.atan2(ux * my - uy * mx, ux * mx + uy * my)
    if abs(eps) <= p.deadband_rad:
        return Decision(ZERO4, 0.0, 0.0, math.nan, 0, slip, pfc, "free", signs), None
    side = 1.0 if eps > 0.0 else -1.0
    best_i, best_key = -1, math.inf
    for i in range(4):
        qx, qy = -wy[i], wx[i]  # ⊥ W_i
        if qx * ux + qy * uy < 0.0:
            qx, qy = -qx, -qy
        w2 = wx[i] * wx[i] + wy[i] * wy[i]
        if not w2 > 0.0:
            continue
        delta = math.atan2(ux * qy - uy * qx, ux * qx + uy * qy)  # q_i's angle to u
        d = side * delta  # > 0: on the motion's side of u; ≤ 0: across u
        # the torque that holds the hand's push across q_i: |F_h · W_i| / |W_i|²; a brake
        # that cannot hold it slips, and the motion is not steered
        holds = abs(fh[0] * wx[i] + fh[1] * wy[i]) / w2 <= p.tau_max_nm[i]
        # across u and able to hold, nearest u first; then across u; then the least wrong
        key = (-d if d <= 0.0 else math.pi + d) + (0.0 if holds else 2.0 * math.pi)
        if key < best_key:
            best_i, best_key = i, key
    tau = [0.0, 0.0, 0.0, 0.0]
    if best_i >= 0:
        i = best_i
        s = signs[i]
        if s == 0:
            push = wx[i] * fh[0] + wy[i] * fh[1]  # θ̇_Bi the hand would cause ∝ W_i · F_h
            s = -1 if push > 0.0 else (1 if push < 0.0 else 0)
        tau[i] = s * p.tau_max_nm[i]
    tau = tuple(tau)
    dx, dy = displayed(wx, wy, tau)
    gamma = angle_between(fdx, fdy, dx, dy) if (fdx != 0.0 or fdy != 0.0) else math.nan
    return (Decision(tau, dx, dy, gamma, active_bits(tau), slip, pfc, "pathfollow", signs),
            None)
