"""Dry friction of four brakes on two degrees of freedom (a kernel module, :mod:`brakebench.jit`).

Implicit, set-valued (the default). Over one step the brake impulses lambda_i obey
Eq. (1): in slip lambda_i = -c_i sgn(omega_i) with c_i = dt * T_i (1a); in stick omega_i = 0 and
|lambda_i| <= c_i (1b), with omega_i = a_i . v the brake-shaft velocity at the *end* of the step.
With H the (positive definite) iteration matrix and v_f the velocity the step would reach
without friction, these conditions are exactly the optimality conditions of the strictly
convex problem

    minimise  f(v) = 1/2 (v - v_f)^T H (v - v_f) + sum_i c_i |a_i . v|      over v in R^2,

so the step has a unique solution for every torque and every step size, several brakes can
stick at once, and friction can only remove energy (maximal dissipation). In 2-D the solution
is found exactly by enumeration: it is either v = 0 (all brakes stick), or lies on one of the
four lines a_i . v = 0 (brake i sticks; a 1-D problem with a closed form), or inside one of the
sectors between them, where f is a plain quadratic for a fixed sign pattern s (16 patterns).
f is evaluated at every candidate and the smallest wins: the true minimiser is always among
them, so no case analysis of degenerate geometry (parallel a_i, zero c_i) is needed.

Explicit Karnopp (for the benchmark). Friction torques come from the velocity at the *start*
of the step: outside a band |omega_i| > dv they are -T_i sgn(omega_i); inside it the brake
holds whatever torque would accelerate its shaft, up to T_i (Karnopp 1985, decoupled per
brake). Alone this adds energy whenever the step is not small against the shaft's inertia
times dv / T_i: a slipping brake's impulse overshoots past rest (its shaft reverses), and the
decoupled holding torques of several brakes add up past rest. :func:`karnopp_limit` therefore
scales the friction impulse of a step back to at most the one that brings the motion to rest
along it (the least kinetic energy on that line), so that friction never adds energy at any
step; where the impulse does not overshoot (most slip steps) it is unchanged.

Arguments are floats and tuples: ``h`` = (H00, H01, H11), ``vf`` a 2-tuple, ``a`` the four
rows a_i (2-tuples), ``c`` the four impulse capacities.
"""

import math

from brakebench.jit import kernel


@kernel
def solve2(h00, h01, h11, x, y):
    """H^-1 (x, y) for the symmetric 2x2 H; NaNs (never an exception) when H is singular or
    not finite, which the plant step refuses as a stop."""
    det = h00 * h11 - h01 * h01
    if det == 0.0 or not math.isfinite(det):
        return (math.nan, math.nan)
    return ((h11 * x - h01 * y) / det, (h00 * y - h01 * x) / det)


@kernel
def solvable(h00, h01, h11):
    """H is finite and positive definite: the step's linear solves are defined."""
    det = h00 * h11 - h01 * h01
    return h00 > 0.0 and det > 0.0 and math.isfinite(det) and math.isfinite(h00 + h11)


@kernel
def karnopp_limit(h00, h01, h11, vf, dv):
    """The Karnopp friction impulse ``dv`` (as a velocity change from ``vf``), scaled by the
    largest alpha in [0, 1] with which the energy 1/2 v^T H v decreases all the way from vf to
    vf + alpha dv: alpha = min(1, -vf^T H dv / dv^T H dv), 0 when the impulse would speed the
    motion up. Then 1/2 (vf + alpha dv)^T H (vf + alpha dv) <= 1/2 vf^T H vf."""
    hx = h00 * dv[0] + h01 * dv[1]
    hy = h01 * dv[0] + h11 * dv[1]
    dhd = dv[0] * hx + dv[1] * hy
    if not dhd > 0.0:
        return dv
    alpha = -(vf[0] * hx + vf[1] * hy) / dhd
    if alpha >= 1.0:
        return dv
    if not alpha > 0.0:
        return (0.0, 0.0)
    return (alpha * dv[0], alpha * dv[1])


@kernel
def _karnopp(w, cap, te, band_rad_per_s):
    if abs(w) > band_rad_per_s:
        return -math.copysign(cap, w)
    return -max(-cap, min(cap, te))


@kernel
def karnopp_torques(omega, torque_cap, tau_ext, band_rad_per_s):
    """Explicit Karnopp friction torques on the four brake shafts (see the module text)."""
    return (_karnopp(omega[0], torque_cap[0], tau_ext[0], band_rad_per_s),
            _karnopp(omega[1], torque_cap[1], tau_ext[1], band_rad_per_s),
            _karnopp(omega[2], torque_cap[2], tau_ext[2], band_rad_per_s),
            _karnopp(omega[3], torque_cap[3], tau_ext[3], band_rad_per_s))


@kernel
def active(a, c):
    """The brakes that can act, as (a_x, a_y, c): positive capacity, a non-zero a_i."""
    out = []
    for i in range(len(c)):
        ax, ay = a[i]
        ci = c[i]
        if ci > 0.0 and (ax != 0.0 or ay != 0.0):
            out.append((ax, ay, ci))
    return out


@kernel
def objective(h, vf, act, vx, vy):
    """f(v) of the module text over the brakes ``act`` (:func:`active`)."""
    h00, h01, h11 = h
    dx, dy = vx - vf[0], vy - vf[1]
    val = 0.5 * (h00 * dx * dx + 2.0 * h01 * dx * dy + h11 * dy * dy)
    for ax, ay, ci in act:
        val += ci * abs(ax * vx + ay * vy)
    return val


@kernel
def implicit_friction_enumerate(h, vf, a, c):
    """Exact minimiser of f(v) by evaluating every candidate (the reference solver)."""
    return _enumerate(h, vf, active(a, c))


@kernel
def _enumerate(h, vf, act):
    h00, h01, h11 = h
    vfx, vfy = vf
    if len(act) == 0:
        return vf
    best = (0.0, 0.0)
    best_f = objective(h, vf, act, 0.0, 0.0)
    px = h00 * vfx + h01 * vfy  # p = H v_f
    py = h01 * vfx + h11 * vfy
    # Lines a_i . v = 0: v = t n with n = (-a_y, a_x); f(t) = 1/2 al t^2 - be t + ga |t| + const
    for ax, ay, _ in act:
        nx, ny = -ay, ax
        al = h00 * nx * nx + 2.0 * h01 * nx * ny + h11 * ny * ny
        if al <= 0.0:
            continue
        be = nx * px + ny * py
        ga = 0.0
        for bx, by, cj in act:
            ga += cj * abs(bx * nx + by * ny)
        mag = abs(be) - ga
        if mag > 0.0:
            t = math.copysign(mag / al, be)
            vx, vy = t * nx, t * ny
            fv = objective(h, vf, act, vx, vy)
            if fv < best_f:
                best, best_f = (vx, vy), fv
    # Sectors: for a sign pattern s, v = v_f - H^-1 sum_i s_i c_i a_i
    g = [solve2(h00, h01, h11, ci * ax, ci * ay) for ax, ay, ci in act]
    n = len(g)
    for pattern in range(1 << n):
        vx, vy = vfx, vfy
        for i in range(n):
            gx, gy = g[i]
            if pattern >> i & 1:
                vx += gx
                vy += gy
            else:
                vx -= gx
                vy -= gy
        fv = objective(h, vf, act, vx, vy)
        if fv < best_f:
            best, best_f = (vx, vy), fv
    return best


@kernel
def implicit_friction(h, vf, a, c):
    """Exact minimiser of f(v) above. ``h`` = (H00, H01, H11), ``a`` four 2-vectors, ``c`` >= 0.

    Fast paths, each a sufficient optimality (KKT) condition of the convex problem, in the
    order they usually hit: all brakes slipping with the signs of v_f; all sticking (H v_f in
    the zonotope sum c_i [-1, 1] a_i); one brake sticking while the handle slides along its
    line. Anything else (e.g. parallel a_i) falls back to the full enumeration.
    """
    h00, h01, h11 = h
    vfx, vfy = vf
    act = active(a, c)
    if len(act) == 0:
        return vf
    det = h00 * h11 - h01 * h01
    # 1. all slip, signs of v_f
    sx = sy = 0.0
    for ax, ay, ci in act:
        if ax * vfx + ay * vfy >= 0.0:
            sx += ci * ax
            sy += ci * ay
        else:
            sx -= ci * ax
            sy -= ci * ay
    vx = vfx - (h11 * sx - h01 * sy) / det
    vy = vfy - (h00 * sy - h01 * sx) / det
    slip = True
    for ax, ay, _ in act:
        if (ax * vx + ay * vy > 0.0) != (ax * vfx + ay * vfy >= 0.0) or ax * vx + ay * vy == 0.0:
            slip = False
            break
    if slip:
        return (vx, vy)
    # 2. all stick: support-function test on the edge normals (exact if the a_i span R^2)
    px = h00 * vfx + h01 * vfy
    py = h01 * vfx + h11 * vfy
    lines = []
    spans = False
    inside = True
    ax0, ay0 = act[0][0], act[0][1]
    for ax, ay, _ in act:
        nx, ny = -ay, ax
        be = nx * px + ny * py
        ga = 0.0
        for bx, by, cj in act:
            ga += cj * abs(bx * nx + by * ny)
        lines.append((nx, ny, be, ga))
        if abs(be) > ga:
            inside = False
        if abs(ax0 * ay - ay0 * ax) > 1e-12 * (abs(ax0) + abs(ay0)) * (abs(ax) + abs(ay)):
            spans = True
    if inside and spans:
        return (0.0, 0.0)
    # 3. one brake sticks, the handle slides along its line (no other line parallel to it)
    for idx in range(len(lines)):
        nx, ny, be, ga = lines[idx]
        mag = abs(be) - ga
        if mag <= 0.0:
            continue
        al = h00 * nx * nx + 2.0 * h01 * nx * ny + h11 * ny * ny
        if not al > 0.0:
            continue
        t = math.copysign(mag / al, be)
        vx, vy = t * nx, t * ny
        rx = h00 * (vx - vfx) + h01 * (vy - vfy)
        ry = h01 * (vx - vfx) + h11 * (vy - vfy)
        ok = True
        for jdx in range(len(act)):
            if jdx == idx:
                continue
            ax, ay, cj = act[jdx]
            w = ax * vx + ay * vy
            if abs(w) <= 1e-12 * (abs(ax) + abs(ay)) * (abs(vx) + abs(vy)):
                ok = False  # another brake on the same line: leave it to the enumeration
                break
            if w > 0.0:
                rx += cj * ax
                ry += cj * ay
            else:
                rx -= cj * ax
                ry -= cj * ay
        if not ok:
            continue
        ax, ay, ci = act[idx]
        aa = ax * ax + ay * ay
        if not ci * aa > 0.0:
            continue
        s_i = -(rx * ax + ry * ay) / (ci * aa)
        # r must be parallel to a_i (true by the 1-D optimality) with |s_i| <= 1
        if abs(s_i) <= 1.0 + 1e-12:
            return (vx, vy)
    return _enumerate(h, vf, act)
