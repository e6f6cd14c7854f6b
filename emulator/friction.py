"""Dry friction of four brakes on two degrees of freedom.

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
"""

from __future__ import annotations

import math

Vec2 = tuple[float, float]


def _solve2(h00: float, h01: float, h11: float, x: float, y: float) -> Vec2:
    """H^-1 (x, y) for the symmetric 2x2 H; NaNs (never an exception) when H is singular or
    not finite, which the plant step refuses as a stop (:meth:`Plant._step_rigid`)."""
    det = h00 * h11 - h01 * h01
    if det == 0.0 or not math.isfinite(det):
        return (math.nan, math.nan)
    return ((h11 * x - h01 * y) / det, (h00 * y - h01 * x) / det)


def solvable(h00: float, h01: float, h11: float) -> bool:
    """H is finite and positive definite: the step's linear solves are defined."""
    det = h00 * h11 - h01 * h01
    return h00 > 0.0 and det > 0.0 and math.isfinite(det) and math.isfinite(h00 + h11)


def karnopp_limit(h00: float, h01: float, h11: float, vf: Vec2, dv: Vec2) -> Vec2:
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


def _objective(h, vf, active):
    h00, h01, h11 = h
    vfx, vfy = vf

    def f(vx: float, vy: float) -> float:
        dx, dy = vx - vfx, vy - vfy
        val = 0.5 * (h00 * dx * dx + 2.0 * h01 * dx * dy + h11 * dy * dy)
        for ax, ay, ci in active:
            val += ci * abs(ax * vx + ay * vy)
        return val

    return f


def _active(a, c) -> list[tuple[float, float, float]]:
    """The brakes that can act: positive capacity and a non-zero direction a_i."""
    return [
        (ax, ay, ci)
        for (ax, ay), ci in zip(a, c, strict=True)
        if ci > 0.0 and (ax != 0.0 or ay != 0.0)
    ]


def implicit_friction_enumerate(h: tuple[float, float, float], vf: Vec2, a, c) -> Vec2:
    """Exact minimiser of f(v) by evaluating every candidate (the reference solver)."""
    h00, h01, h11 = h
    vfx, vfy = vf
    active = _active(a, c)
    if not active:
        return vf
    f = _objective(h, vf, active)
    best = (0.0, 0.0)
    best_f = f(0.0, 0.0)
    px = h00 * vfx + h01 * vfy  # p = H v_f
    py = h01 * vfx + h11 * vfy
    # Lines a_i . v = 0: v = t n with n = (-a_y, a_x); f(t) = 1/2 al t^2 - be t + ga |t| + const
    for ax, ay, _ in active:
        nx, ny = -ay, ax
        al = h00 * nx * nx + 2.0 * h01 * nx * ny + h11 * ny * ny
        if al <= 0.0:
            continue
        be = nx * px + ny * py
        ga = 0.0
        for bx, by, cj in active:
            ga += cj * abs(bx * nx + by * ny)
        mag = abs(be) - ga
        if mag > 0.0:
            t = math.copysign(mag / al, be)
            vx, vy = t * nx, t * ny
            fv = f(vx, vy)
            if fv < best_f:
                best, best_f = (vx, vy), fv
    # Sectors: for a sign pattern s, v = v_f - H^-1 sum_i s_i c_i a_i
    g = [_solve2(h00, h01, h11, ci * ax, ci * ay) for ax, ay, ci in active]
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
        fv = f(vx, vy)
        if fv < best_f:
            best, best_f = (vx, vy), fv
    return best


def implicit_friction(h: tuple[float, float, float], vf: Vec2, a, c) -> Vec2:
    """Exact minimiser of f(v) above. ``h`` = (H00, H01, H11), ``a`` four 2-vectors, ``c`` >= 0.

    Fast paths, each a sufficient optimality (KKT) condition of the convex problem, in the
    order they usually hit: all brakes slipping with the signs of v_f; all sticking (H v_f in
    the zonotope sum c_i [-1, 1] a_i); one brake sticking while the handle slides along its
    line. Anything else (e.g. parallel a_i) falls back to the full enumeration.
    """
    h00, h01, h11 = h
    vfx, vfy = vf
    active = _active(a, c)
    if not active:
        return vf
    det = h00 * h11 - h01 * h01
    # 1. all slip, signs of v_f
    sx = sy = 0.0
    for ax, ay, ci in active:
        if ax * vfx + ay * vfy >= 0.0:
            sx += ci * ax
            sy += ci * ay
        else:
            sx -= ci * ax
            sy -= ci * ay
    vx = vfx - (h11 * sx - h01 * sy) / det
    vy = vfy - (h00 * sy - h01 * sx) / det
    for ax, ay, _ in active:
        if (ax * vx + ay * vy > 0.0) != (ax * vfx + ay * vfy >= 0.0) or ax * vx + ay * vy == 0.0:
            break
    else:
        return (vx, vy)
    # 2. all stick: support-function test on the edge normals (exact if the a_i span R^2)
    px = h00 * vfx + h01 * vfy
    py = h01 * vfx + h11 * vfy
    lines = []
    spans = False
    inside = True
    ax0, ay0 = active[0][0], active[0][1]
    for ax, ay, _ in active:
        nx, ny = -ay, ax
        be = nx * px + ny * py
        ga = 0.0
        for bx, by, cj in active:
            ga += cj * abs(bx * nx + by * ny)
        lines.append((nx, ny, be, ga))
        if abs(be) > ga:
            inside = False
        if abs(ax0 * ay - ay0 * ax) > 1e-12 * (abs(ax0) + abs(ay0)) * (abs(ax) + abs(ay)):
            spans = True
    if inside and spans:
        return (0.0, 0.0)
    # 3. one brake sticks, the handle slides along its line (no other line parallel to it)
    for idx, (nx, ny, be, ga) in enumerate(lines):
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
        for jdx, (ax, ay, cj) in enumerate(active):
            if jdx == idx:
                continue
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
        ax, ay, ci = active[idx]
        aa = ax * ax + ay * ay
        if not ci * aa > 0.0:
            continue
        s_i = -(rx * ax + ry * ay) / (ci * aa)
        # r must be parallel to a_i (true by the 1-D optimality) with |s_i| <= 1
        if abs(s_i) <= 1.0 + 1e-12:
            return (vx, vy)
    return implicit_friction_enumerate(h, vf, a, c)


def karnopp_torques(omega, torque_cap, tau_ext, band_rad_per_s: float):
    """Explicit Karnopp friction torques on the brake shafts (see module docstring)."""
    out = []
    for w, cap, te in zip(omega, torque_cap, tau_ext, strict=True):
        if abs(w) > band_rad_per_s:
            out.append(-math.copysign(cap, w))
        else:
            out.append(-max(-cap, min(cap, te)))
    return out
