"""The memoryless controllers, written once (a kernel module, :mod:`brakebench.jit`).

The passive constraint (Eq. 1) and the controllers ``passive``, ``approximation`` and
``coercive``; the theory is in :mod:`brakebench.control.passive`,
:mod:`~brakebench.control.approximation` and :mod:`~brakebench.control.coercive`, which adapt
these kernels to :class:`~brakebench.control.passive.ControlParams` and
:class:`~brakebench.control.passive.Decision`. W is given as its two rows ``wx``, ``wy``
(tuples of four floats), forces and velocities as ``(x, y)`` tuples.

A controller returns a *decision tuple* shaped like ``Decision``: (τ (4), F_disp x, y, γ,
active bits, slip (4), pfc, mode code (:data:`MODES`), signs (4)).

Lengths of two components are :data:`brakebench.control.kernels.kin.hypot`: CPython's
``math.hypot`` interpreted, the same algorithm written out compiled (the C library's
``hypot``, which numba would call, rounds differently in about one call in 800, and
``sqrt(x² + y²)`` in one in six, which would change the Python cycle's logs).
"""

from __future__ import annotations

import math

from brakebench import jit
from brakebench.jit import kernel

#: |(x, y)| rounded as CPython's ``math.hypot`` rounds it, in both engines
hypot = jit.link("brakebench.control.kernels.kin", globals()).hypot

TWO_PI = 2.0 * math.pi
#: Decision.mode of each mode code
MODES = ("free", "exact", "approx", "active", "coercive", "passive")
FREE, EXACT, APPROX, ACTIVE, COERCIVE, PASSIVE = 0, 1, 2, 3, 4, 5
#: the controller codes of :func:`control`
CONTROLLER_CODES = {"passive": 0, "approximation": 1, "coercive": 2}
ZERO4 = (0.0, 0.0, 0.0, 0.0)


@kernel
def pinv_apply(wx, wy, fx, fy):
    """Least-norm τ with W τ = F: τ = Wᵀ (W Wᵀ)⁻¹ F. Zeros if W Wᵀ is singular."""
    x0, x1, x2, x3 = wx
    y0, y1, y2, y3 = wy
    sxx = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3
    syy = y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3
    sxy = x0 * y0 + x1 * y1 + x2 * y2 + x3 * y3
    det = sxx * syy - sxy * sxy
    if not det > 1e-300 or not math.isfinite(det):
        return (0.0, 0.0, 0.0, 0.0)
    ux = (syy * fx - sxy * fy) / det
    uy = (-sxy * fx + sxx * fy) / det
    return (x0 * ux + y0 * uy, x1 * ux + y1 * uy, x2 * ux + y2 * uy, x3 * ux + y3 * uy)


@kernel
def allowed_signs(omega, tau_h, eps_w, eps_t):
    """(signs, slip): per brake, the only torque sign Eq. (1) allows (+1/−1), or 0 = either
    (stick, no τ_h), and whether it slips (|θ̇_B| > ``eps_w``)."""
    signs = [0, 0, 0, 0]
    slip = [False, False, False, False]
    for i in range(4):
        w = omega[i]
        if w > eps_w:
            slip[i] = True
            signs[i] = -1  # Eq. (1a): oppose the motion
        elif w < -eps_w:
            slip[i] = True
            signs[i] = 1
        else:
            t = tau_h[i]
            signs[i] = -1 if t > eps_t else (1 if t < -eps_t else 0)  # Eq. (1b)
    return (signs[0], signs[1], signs[2], signs[3]), (slip[0], slip[1], slip[2], slip[3])


@kernel
def saturate(tau, m):
    """Scale all torques by one factor so every |τ_i| ≤ m_i: the force keeps its direction.
    Returns ``tau`` itself when it is within the limits."""
    f = 1.0
    for i in range(4):
        t = tau[i]
        a = t if t >= 0.0 else -t
        if a > m[i] and m[i] < f * a:
            f = m[i] / a
    if f < 1.0:
        return (tau[0] * f, tau[1] * f, tau[2] * f, tau[3] * f)
    return tau


@kernel
def displayed(wx, wy, tau):
    """F_disp = W τ."""
    return (wx[0] * tau[0] + wx[1] * tau[1] + wx[2] * tau[2] + wx[3] * tau[3],
            wy[0] * tau[0] + wy[1] * tau[1] + wy[2] * tau[2] + wy[3] * tau[3])


@kernel
def angle_between(ax, ay, bx, by):
    """The angle between two vectors in [0, π]; NaN if one is zero."""
    na, nb = hypot(ax, ay), hypot(bx, by)
    if na == 0.0 or nb == 0.0:
        return math.nan
    ax, ay, bx, by = ax / na, ay / na, bx / nb, by / nb
    return math.atan2(abs(ax * by - ay * bx), ax * bx + ay * by)


@kernel
def active_bits(tau):
    """Bit 2i set: +W_i in use (τ_i > 0); bit 2i + 1: −W_i (τ_i < 0)."""
    t0, t1, t2, t3 = tau
    return ((1 if t0 > 0.0 else 2 if t0 < 0.0 else 0)
            | (4 if t1 > 0.0 else 8 if t1 < 0.0 else 0)
            | (16 if t2 > 0.0 else 32 if t2 < 0.0 else 0)
            | (64 if t3 > 0.0 else 128 if t3 < 0.0 else 0))


@kernel
def w_angles(wx, wy):
    """Direction atan2(W_i) of each brake's reference force +W_i."""
    return (math.atan2(wy[0], wx[0]), math.atan2(wy[1], wx[1]), math.atan2(wy[2], wx[2]),
            math.atan2(wy[3], wx[3]))


@kernel
def pseudo_friction_cone(wx, wy, fdx, fdy, fhx, fhy, eps_f, w_dir):
    """F_h in the region opposite the one holding F_d (§5.2) ⇔ −F_h is in F_d's region;
    ``w_dir``: :func:`w_angles` of W."""
    if hypot(fhx, fhy) < eps_f or (fdx == 0.0 and fdy == 0.0):
        return False
    ad = math.atan2(fdy, fdx)
    pi = math.pi
    for i in range(4):
        if wx[i] == 0.0 and wy[i] == 0.0:
            return False
    a0, a1, a2, a3 = w_dir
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


@kernel
def available_forces(wx, wy, signs, w_dir):
    """(angle in [0, 2π), brake, sign, |W_i|) of each reference force Eq. (1) allows, sorted."""
    out = []
    for i in range(4):
        n = hypot(wx[i], wy[i])
        if not n > 0.0:
            continue
        a = w_dir[i]
        s = signs[i]
        if s >= 0:
            out.append((a % TWO_PI, i, 1, n))
        if s <= 0:
            out.append(((a + math.pi) % TWO_PI, i, -1, n))
    out.sort()
    return out


@kernel
def approximate(fdx, fdy, avail):
    """(τ, mode code): torques displaying F_d as well as the available reference forces
    ``avail`` (:func:`available_forces`) allow, no limits: exactly inside their cone, else by
    the nearest one, F_d projected on it."""
    tau = [0.0, 0.0, 0.0, 0.0]
    n = len(avail)
    if n == 0:
        return (0.0, 0.0, 0.0, 0.0), APPROX
    ad = math.atan2(fdy, fdx) % TWO_PI
    fmag = hypot(fdx, fdy)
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
        if gap == 0.0:  # all forces parallel: the gap is the whole circle
            gap = TWO_PI
    lo = avail[gap_i]  # the gap runs counter-clockwise from lo to hi
    hi = avail[(gap_i + 1) % n]
    in_gap = gap >= math.pi - 1e-12 and 0.0 < (ad - lo[0]) % TWO_PI < gap  # ccw(lo, ad)
    if not in_gap:
        # F_d lies in the cone: bracket it between two adjacent available forces (gap < π)
        a = b = avail[0]
        for j in range(n):
            a, b = avail[j], avail[(j + 1) % n]
            span = (b[0] - a[0]) % TWO_PI
            if span == 0.0:
                span = TWO_PI
            if (ad - a[0]) % TWO_PI < span:  # ccw(a, ad) < ccw(a, b)
                break
        ax, ay = math.cos(a[0]), math.sin(a[0])
        bx, by = math.cos(b[0]), math.sin(b[0])
        det = ax * by - ay * bx
        if ad == a[0] or abs(det) < 1e-12:  # F_d along a itself
            c = math.cos(ad - a[0])
            tau[a[1]] += a[2] * fmag * (c if c > 0.0 else 0.0) / a[3]
            return (tau[0], tau[1], tau[2], tau[3]), EXACT
        alpha = (fdx * by - fdy * bx) / det
        beta = (ax * fdy - ay * fdx) / det
        tau[a[1]] += a[2] * (0.0 if 0.0 > alpha else alpha) / a[3]
        tau[b[1]] += b[2] * (0.0 if 0.0 > beta else beta) / b[3]
        return (tau[0], tau[1], tau[2], tau[3]), EXACT
    # outside the passive FME: the nearest boundary reference force, F_d projected on it
    r = lo if (ad - lo[0]) % TWO_PI <= (hi[0] - ad) % TWO_PI else hi  # ccw(lo, ad) ≤ ccw(ad, hi)
    proj = fmag * math.cos(ad - r[0])
    if proj > 0.0:
        tau[r[1]] += r[2] * proj / r[3]
    return (tau[0], tau[1], tau[2], tau[3]), APPROX


@kernel
def coercive_choice(fdx, fdy, fhx, fhy, avail):
    """(brake, sign, γ) chosen by the φ_R/φ_d rule among ``avail``; brake −1 if none
    qualifies (a choice must beat γ = 90°)."""
    ah = math.atan2(fhy, fhx)
    phi_d = (math.atan2(fdy, fdx) - ah) % TWO_PI  # ccw(F_h, F_d)
    pi = math.pi
    best_i, best_s = -1, 0
    best_g = pi / 2
    for a, i, s, _n in avail:
        phi_r = (a - ah) % TWO_PI  # ccw(F_h, R)
        if phi_r > phi_d if phi_r <= pi else phi_r < phi_d:
            g = phi_r - phi_d if phi_r > phi_d else phi_d - phi_r
            if g < best_g:
                best_i, best_s, best_g = i, s, g
    return best_i, best_s, best_g


@kernel
def coercive_torques(wx, wy, fdx, fdy, i, s, g):
    """τ of a coercive choice (brake ``i``, sign ``s``, γ = ``g``): brake i alone with the
    torque of F_d's projection on its reference force R_i = s W_i (before saturation)."""
    t = s * hypot(fdx, fdy) * math.cos(g) / hypot(wx[i], wy[i])
    return (t if i == 0 else 0.0, t if i == 1 else 0.0, t if i == 2 else 0.0,
            t if i == 3 else 0.0)


@kernel
def _finish(wx, wy, fdx, fdy, tau, mode, slip, pfc, signs, tau_max):
    """The decision tuple of torques ``tau`` before saturation."""
    tau = saturate(tau, tau_max)
    dx, dy = displayed(wx, wy, tau)
    gamma = 0.0 if mode == EXACT else angle_between(fdx, fdy, dx, dy)
    return tau, dx, dy, gamma, active_bits(tau), slip, pfc, mode, signs


@kernel
def _keep_sign(t, s):
    """τ_d's component if Eq. (1) allows its sign, else 0 (the brake is released)."""
    sg = (1.0 if t > 0.0 else 0.0) - (1.0 if t < 0.0 else 0.0)
    return t if (s == 0 or sg == s) else 0.0


@kernel
def control(code, wx, wy, omega, fd, fh, v, tau_max, eps_w, eps_t, eps_f, eps_v):
    """The decision tuple of controller ``code`` (:data:`CONTROLLER_CODES`): 0 ``passive``
    (least-norm τ_d = W⁺ F_d, Eq. (1) per brake), 1 ``approximation`` (force approximation
    in the passive FME, nothing in the active region), 2 ``coercive`` (one brake whose path
    leads out of the wall, else as 1). ``eps_*``: ControlParams' stick speed, hand torque,
    hand force and handle speed thresholds."""
    fdx, fdy = fd
    fhx, fhy = fh
    tau_h = pinv_apply(wx, wy, fhx, fhy)
    signs, slip = allowed_signs(omega, tau_h, eps_w, eps_t)
    if fdx == 0.0 and fdy == 0.0:  # no F_d: nothing to display, and no cone (pfc is False)
        return ZERO4, 0.0, 0.0, math.nan, 0, slip, False, FREE, signs
    w_dir = w_angles(wx, wy)
    pfc = pseudo_friction_cone(wx, wy, fdx, fdy, fhx, fhy, eps_f, w_dir)
    if code == 0:
        t0, t1, t2, t3 = pinv_apply(wx, wy, fdx, fdy)
        s0, s1, s2, s3 = signs
        tau = (_keep_sign(t0, s0), _keep_sign(t1, s1), _keep_sign(t2, s2), _keep_sign(t3, s3))
        tau = saturate(tau, tau_max)
        dx, dy = displayed(wx, wy, tau)
        return (tau, dx, dy, angle_between(fdx, fdy, dx, dy), active_bits(tau), slip, pfc,
                PASSIVE, signs)
    vx, vy = v
    if code == 1 and hypot(vx, vy) > eps_v and fdx * vx + fdy * vy > 0.0:
        return ZERO4, 0.0, 0.0, math.nan, 0, slip, pfc, ACTIVE, signs
    avail = available_forces(wx, wy, signs, w_dir)
    if code == 2 and hypot(fhx, fhy) >= eps_f:
        i, s, g = coercive_choice(fdx, fdy, fhx, fhy, avail)
        if i >= 0:
            tau = coercive_torques(wx, wy, fdx, fdy, i, s, g)
            return _finish(wx, wy, fdx, fdy, tau, COERCIVE, slip, pfc, signs, tau_max)
    tau, mode = approximate(fdx, fdy, avail)
    return _finish(wx, wy, fdx, fdy, tau, mode, slip, pfc, signs, tau_max)


def warm_up() -> None:
    """Compile the entry points on example arguments (the tuples the cycle passes)."""
    wx, wy = (1.0, -0.5, 2.0, 0.3), (0.2, 1.0, -0.4, 1.5)
    for code in (0, 1, 2):
        control(code, wx, wy, (0.1, -0.1, 0.0, 0.0), (3.0, 1.0), (-1.0, 0.5), (0.01, 0.0),
                (2.0, 2.0, 2.0, 2.0), 0.05, 1e-3, 0.05, 1e-3)
