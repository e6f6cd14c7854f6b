"""The rigid plant step compiled with numba: the realtime emulator's engine.

The same formulas, in the same order, as the pure-Python step (:meth:`Plant._step_rigid` with
the implicit friction solver, :mod:`.kin`, :mod:`.dynamics`, :mod:`.friction`), compiled once
per machine (numba's on-disk cache) and called once per plant step. It exists for cost: on the
project's 2-vCPU guest one pure-Python step of the §8 scene takes ~100 us, four of them per
control period at the realtime default of 0.25 ms, which is 40 % of a core for a test double;
the compiled step takes a few microseconds, most of it the call itself.

Not bit-identical to the Python step: ``math.hypot`` is CPython's own correctly-rounded
algorithm in Python and the C library's in numba, which may differ in the last bit. Tested to
agree to 1e-9 relative per step (``tests/test_emulator_jitplant.py``). Lockstep runs therefore
keep the Python step (their logs are bit-identical on every machine); realtime runs, which are
not deterministic anyway, use this one when numba is installed (``--plant-engine``).

Layout of the arrays (float64), so that one call carries one step:

* ``params`` (:data:`N_PARAMS`): l1..l5, k1..k4, link masses m1..m4, handle mass, rotor
  inertias Ib1..4, joint viscous c1..c4, torque constants kt1..4, torque limits Tmax1..4,
  brake-lag flag, lag time constant, hand flag, hand K, hand B (see :func:`params`);
* ``state`` (:data:`N_STATE`): t, q0, q1, v0, v1, assembly, bend0, bend1, torque1..4,
  limit_hits, steps, has_m, M00, M01, M11;
* ``inp`` (:data:`N_INPUT`): dt, currents 1..4, hand target x, y, vx, vy, press x, y;
* ``out`` (:data:`N_OUT`): status, t1, q0, q1, v0, v1, torque1..4, hand force x, y,
  omega1..4, limit_hits, steps, M00, M01, M11, then the 29 floats of a :class:`.kin.Kin`
  (theta3, theta4, px, py, ax, ay, bx, by, c13, s13, c24, s24, D, g3 (2), g4 (2), j (4),
  a (8)). status: 0 moved, 1 refused (inelastic stop: the old pose and kinematics stay; also
  where the step's inertia matrix is singular or not finite),
  -1 a non-finite current, -2 a non-finite result (the caller runs the Python step, which
  raises or returns what it always did).
"""

from __future__ import annotations

import math

import numpy as np
from brakebench.device.jitcodec import _njit, available, entry_point, numba

__all__ = ["available", "catch_up", "entry_point", "numba", "rigid_step", "sense"]

N_PARAMS = 35
N_STATE = 18
N_INPUT = 11
KIN_AT = 21  # index in ``out`` of the first Kin field
N_KIN = 29
N_OUT = KIN_AT + N_KIN

#: Mirrors of plant.CLOSURE_MARGIN and plant.STOP_SIN (checked equal by the tests).
CLOSURE_MARGIN = 1e-9
STOP_SIN = 1e-3


@_njit
def _solve2(h00, h01, h11, x, y):
    """friction._solve2: NaNs when H is singular or not finite."""
    det = h00 * h11 - h01 * h01
    if det == 0.0 or not math.isfinite(det):
        return math.nan, math.nan
    return (h11 * x - h01 * y) / det, (h00 * y - h01 * x) / det


@_njit
def _solvable(h00, h01, h11):
    """friction.solvable: H finite and positive definite."""
    det = h00 * h11 - h01 * h01
    return h00 > 0.0 and det > 0.0 and math.isfinite(det) and math.isfinite(h00 + h11)


@_njit
def _objective(h00, h01, h11, vfx, vfy, act, n, vx, vy):
    dx, dy = vx - vfx, vy - vfy
    val = 0.5 * (h00 * dx * dx + 2.0 * h01 * dx * dy + h11 * dy * dy)
    for i in range(n):
        val += act[i, 2] * abs(act[i, 0] * vx + act[i, 1] * vy)
    return val


@_njit
def _enumerate(h00, h01, h11, vfx, vfy, act, n):
    """friction.implicit_friction_enumerate over the ``n`` active rows of ``act``."""
    bestx, besty = 0.0, 0.0
    best_f = _objective(h00, h01, h11, vfx, vfy, act, n, 0.0, 0.0)
    px = h00 * vfx + h01 * vfy
    py = h01 * vfx + h11 * vfy
    for i in range(n):
        ax, ay = act[i, 0], act[i, 1]
        nx, ny = -ay, ax
        al = h00 * nx * nx + 2.0 * h01 * nx * ny + h11 * ny * ny
        if al <= 0.0:
            continue
        be = nx * px + ny * py
        ga = 0.0
        for j in range(n):
            ga += act[j, 2] * abs(act[j, 0] * nx + act[j, 1] * ny)
        mag = abs(be) - ga
        if mag > 0.0:
            t = math.copysign(mag / al, be)
            vx, vy = t * nx, t * ny
            fv = _objective(h00, h01, h11, vfx, vfy, act, n, vx, vy)
            if fv < best_f:
                bestx, besty, best_f = vx, vy, fv
    g = np.empty((4, 2))
    for i in range(n):
        ci = act[i, 2]
        g[i, 0], g[i, 1] = _solve2(h00, h01, h11, ci * act[i, 0], ci * act[i, 1])
    for pattern in range(1 << n):
        vx, vy = vfx, vfy
        for i in range(n):
            if pattern >> i & 1:
                vx += g[i, 0]
                vy += g[i, 1]
            else:
                vx -= g[i, 0]
                vy -= g[i, 1]
        fv = _objective(h00, h01, h11, vfx, vfy, act, n, vx, vy)
        if fv < best_f:
            bestx, besty, best_f = vx, vy, fv
    return bestx, besty


@_njit
def _implicit_friction(h00, h01, h11, vfx, vfy, a, c):
    """friction.implicit_friction; ``a`` (4, 2), ``c`` (4,) impulse capacities."""
    act = np.empty((4, 3))
    n = 0
    for i in range(4):
        if c[i] > 0.0 and (a[i, 0] != 0.0 or a[i, 1] != 0.0):
            act[n, 0], act[n, 1], act[n, 2] = a[i, 0], a[i, 1], c[i]
            n += 1
    if n == 0:
        return vfx, vfy
    det = h00 * h11 - h01 * h01
    # 1. all slip, signs of v_f
    sx = sy = 0.0
    for i in range(n):
        ax, ay, ci = act[i, 0], act[i, 1], act[i, 2]
        if ax * vfx + ay * vfy >= 0.0:
            sx += ci * ax
            sy += ci * ay
        else:
            sx -= ci * ax
            sy -= ci * ay
    vx = vfx - (h11 * sx - h01 * sy) / det
    vy = vfy - (h00 * sy - h01 * sx) / det
    ok = True
    for i in range(n):
        ax, ay = act[i, 0], act[i, 1]
        if (ax * vx + ay * vy > 0.0) != (ax * vfx + ay * vfy >= 0.0) or ax * vx + ay * vy == 0.0:
            ok = False
            break
    if ok:
        return vx, vy
    # 2. all stick: support-function test on the edge normals
    px = h00 * vfx + h01 * vfy
    py = h01 * vfx + h11 * vfy
    lines = np.empty((4, 4))
    spans = False
    inside = True
    ax0, ay0 = act[0, 0], act[0, 1]
    for i in range(n):
        ax, ay = act[i, 0], act[i, 1]
        nx, ny = -ay, ax
        be = nx * px + ny * py
        ga = 0.0
        for j in range(n):
            ga += act[j, 2] * abs(act[j, 0] * nx + act[j, 1] * ny)
        lines[i, 0], lines[i, 1], lines[i, 2], lines[i, 3] = nx, ny, be, ga
        if abs(be) > ga:
            inside = False
        if abs(ax0 * ay - ay0 * ax) > 1e-12 * (abs(ax0) + abs(ay0)) * (abs(ax) + abs(ay)):
            spans = True
    if inside and spans:
        return 0.0, 0.0
    # 3. one brake sticks, the handle slides along its line
    for idx in range(n):
        nx, ny, be, ga = lines[idx, 0], lines[idx, 1], lines[idx, 2], lines[idx, 3]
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
        for jdx in range(n):
            if jdx == idx:
                continue
            ax, ay, cj = act[jdx, 0], act[jdx, 1], act[jdx, 2]
            w = ax * vx + ay * vy
            if abs(w) <= 1e-12 * (abs(ax) + abs(ay)) * (abs(vx) + abs(vy)):
                ok = False
                break
            if w > 0.0:
                rx += cj * ax
                ry += cj * ay
            else:
                rx -= cj * ax
                ry -= cj * ay
        if not ok:
            continue
        ax, ay, ci = act[idx, 0], act[idx, 1], act[idx, 2]
        aa = ax * ax + ay * ay
        if not ci * aa > 0.0:
            continue
        s_i = -(rx * ax + ry * ay) / (ci * aa)
        if abs(s_i) <= 1.0 + 1e-12:
            return vx, vy
    return _enumerate(h00, h01, h11, vfx, vfy, act, n)


@_njit
def _kin(P, q0, q1, assembly, kin):
    """kin.closure then kin.kin_at into ``kin`` (27 floats); returns the closure's cos margin,
    or -1.0 when links 3, 4 cannot close."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    ax, ay = l1 * math.cos(q0), l1 * math.sin(q0)
    bx, by = l2 * math.cos(q1), l2 * math.sin(q1)
    dx, dy = bx - ax, by - ay
    dist = math.hypot(dx, dy)
    if dist == 0.0:
        return -1.0
    ux, uy = dx / dist, dy / dist
    ca = (l3 * l3 + dist * dist - l4 * l4) / (2.0 * l3 * dist)
    if not -1.0 <= ca <= 1.0:
        return -1.0
    sa = assembly * math.sqrt(1.0 - ca * ca)
    c13, s13 = ux * ca - uy * sa, uy * ca + ux * sa
    cx, cy = ax + l3 * c13 - bx, ay + l3 * s13 - by
    nn = math.hypot(cx, cy)
    c24, s24 = cx / nn, cy / nn
    margin = 1.0 - abs(ca)
    # kin_at
    k1, k2, k3, k4 = P[5], P[6], P[7], P[8]
    c1, s1, c2, s2 = math.cos(q0), math.sin(q0), math.cos(q1), math.sin(q1)
    D = l3 * l4 * (s13 * c24 - c13 * s24)
    r1x, r1y = l1 * s1 + l3 * s13, -(l1 * c1 + l3 * c13)
    r2x, r2y = -(l2 * s2 + l4 * s24), l2 * c2 + l4 * c24
    a31 = -l4 * (c24 * r1x + s24 * r1y)
    a32 = -l4 * (c24 * r2x + s24 * r2y)
    a41 = -l3 * (c13 * r1x + s13 * r1y)
    a42 = -l3 * (c13 * r2x + s13 * r2y)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    inv = 1.0 / D
    g30, g31 = a31 * inv, a32 * inv
    g40, g41 = a41 * inv, a42 * inv
    kin[0] = math.atan2(s13 * c1 - c13 * s1, c13 * c1 + s13 * s1)
    kin[1] = math.atan2(s24 * c2 - c24 * s2, c24 * c2 + s24 * s2)
    pax, pay = l1 * c1, l1 * s1
    kin[2], kin[3] = pax + l5 * c13, pay + l5 * s13
    kin[4], kin[5] = pax, pay
    kin[6], kin[7] = l2 * c2, l2 * s2
    kin[8], kin[9], kin[10], kin[11] = c13, s13, c24, s24
    kin[12] = D
    kin[13], kin[14], kin[15], kin[16] = g30, g31, g40, g41
    kin[17] = e1x + e13x + e13x * g30
    kin[18] = e13x * g31
    kin[19] = e1y + e13y + e13y * g30
    kin[20] = e13y * g31
    kin[21], kin[22] = 1.0 / k1, 0.0
    kin[23], kin[24] = 0.0, 1.0 / k2
    kin[25], kin[26] = 1.0 + g30 / k3, g31 / k3
    kin[27], kin[28] = g40 / k4, 1.0 + g41 / k4
    return margin


@_njit
def _mass(P, kin, m):
    """dynamics.mass_matrix into ``m`` (3 floats)."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    m1, m2, m3, m4, mh = P[9], P[10], P[11], P[12], P[13]
    m00 = m1 * l1 * l1 / 3.0
    m11 = m2 * l2 * l2 / 3.0
    m01 = 0.0
    L3 = max(l3, l5)
    w0, w1 = 1.0 + kin[13], kin[14]
    ex, ey = -kin[9] * 0.5 * L3, kin[8] * 0.5 * L3
    c0x, c0y = -kin[5] + ex * w0, kin[4] + ey * w0
    c1x, c1y = ex * w1, ey * w1
    i3 = m3 * L3 * L3 / 12.0
    m00 += m3 * (c0x * c0x + c0y * c0y) + i3 * w0 * w0
    m01 += m3 * (c0x * c1x + c0y * c1y) + i3 * w0 * w1
    m11 += m3 * (c1x * c1x + c1y * c1y) + i3 * w1 * w1
    w0, w1 = kin[15], 1.0 + kin[16]
    ex, ey = -kin[11] * 0.5 * l4, kin[10] * 0.5 * l4
    c0x, c0y = ex * w0, ey * w0
    c1x, c1y = -kin[7] + ex * w1, kin[6] + ey * w1
    i4 = m4 * l4 * l4 / 12.0
    m00 += m4 * (c0x * c0x + c0y * c0y) + i4 * w0 * w0
    m01 += m4 * (c0x * c1x + c0y * c1y) + i4 * w0 * w1
    m11 += m4 * (c1x * c1x + c1y * c1y) + i4 * w1 * w1
    j00, j01, j10, j11 = kin[17], kin[18], kin[19], kin[20]
    m00 += mh * (j00 * j00 + j10 * j10)
    m01 += mh * (j00 * j01 + j10 * j11)
    m11 += mh * (j01 * j01 + j11 * j11)
    for i in range(4):
        ax, ay, ib = kin[21 + 2 * i], kin[22 + 2 * i], P[14 + i]
        m00 += ib * ax * ax
        m01 += ib * ax * ay
        m11 += ib * ay * ay
    m[0], m[1], m[2] = m00, m01, m11


@_njit
def rigid_step(P, S, inp, out):
    """One :meth:`Plant._step_rigid` (implicit friction) from ``S`` with ``inp`` into ``out``."""
    dt = inp[0]
    # torques: Plant.torque_capacity, then the optional first-order lag
    torque = np.empty(4)
    for i in range(4):
        cur = inp[1 + i]
        if not math.isfinite(cur):
            out[0] = -1.0
            return
        torque[i] = min(P[22 + i] * abs(cur), P[26 + i])
    if P[30] != 0.0:
        alpha = -math.expm1(-dt / P[31])
        for i in range(4):
            t0 = S[8 + i]
            torque[i] = t0 + (torque[i] - t0) * alpha
    kin = np.empty(29)
    _kin(P, S[1], S[2], S[5], kin)
    m = np.empty(3)
    if S[14] != 0.0:
        m[0], m[1], m[2] = S[15], S[16], S[17]
    else:
        _mass(P, kin, m)
    c1, c2, c3, c4 = P[18], P[19], P[20], P[21]
    g30, g31, g40, g41 = kin[13], kin[14], kin[15], kin[16]
    cd0 = c1 + c3 * g30 * g30 + c4 * g40 * g40
    cd1 = c3 * g30 * g31 + c4 * g40 * g41
    cd2 = c2 + c3 * g31 * g31 + c4 * g41 * g41
    v0, v1 = S[3], S[4]
    j00, j01, j10, j11 = kin[17], kin[18], kin[19], kin[20]
    h00, h01, h11 = m[0] + dt * cd0, m[1] + dt * cd1, m[2] + dt * cd2
    r0 = m[0] * v0 + m[1] * v1
    r1 = m[1] * v0 + m[2] * v1
    t1 = S[0] + dt
    if P[32] != 0.0:
        kh, bh = P[33], P[34]
        fx = kh * (inp[5] - kin[2]) + bh * inp[7] + inp[9]
        fy = kh * (inp[6] - kin[3]) + bh * inp[8] + inp[10]
        w = dt * (bh + dt * kh)
        h00 += w * (j00 * j00 + j10 * j10)
        h01 += w * (j00 * j01 + j10 * j11)
        h11 += w * (j01 * j01 + j11 * j11)
        r0 += dt * (j00 * fx + j10 * fy)
        r1 += dt * (j01 * fx + j11 * fy)
    else:
        kh = bh = fx = fy = 0.0
    if not _solvable(h00, h01, h11):  # singular or non-finite inertia: refused, a stop
        out[0] = 1.0
        out[1] = t1
        out[2], out[3], out[4], out[5] = S[1], S[2], 0.0, 0.0
        for i in range(4):
            out[6 + i] = torque[i]
            out[12 + i] = 0.0
        out[10], out[11] = fx, fy
        out[16], out[17] = S[12] + 1.0, S[13] + 1.0
        out[18], out[19], out[20] = m[0], m[1], m[2]
        for i in range(1, KIN_AT):
            if not math.isfinite(out[i]):
                out[0] = -2.0
        return
    vfx, vfy = _solve2(h00, h01, h11, r0, r1)
    a = np.empty((4, 2))
    c = np.empty(4)
    for i in range(4):
        a[i, 0], a[i, 1] = kin[21 + 2 * i], kin[22 + 2 * i]
        c[i] = dt * torque[i]
    nv0, nv1 = _implicit_friction(h00, h01, h11, vfx, vfy, a, c)
    pvx, pvy = j00 * nv0 + j01 * nv1, j10 * nv0 + j11 * nv1
    out[1] = t1
    for i in range(4):
        out[6 + i] = torque[i]
    out[10] = fx - (bh + dt * kh) * pvx
    out[11] = fy - (bh + dt * kh) * pvy
    out[17] = S[13] + 1.0
    q0, q1 = S[1] + dt * nv0, S[2] + dt * nv1
    nk = out[KIN_AT:]
    moved = False
    if math.isfinite(q0) and math.isfinite(q1):
        margin = _kin(P, q0, q1, S[5], nk)
        if margin >= CLOSURE_MARGIN:
            moved = not (math.sin(nk[0]) * S[6] < STOP_SIN or math.sin(nk[1]) * S[7] < STOP_SIN)
    if not moved:  # inelastic stop: the caller keeps the old pose, kinematics and M
        out[0] = 1.0
        out[2], out[3], out[4], out[5] = S[1], S[2], 0.0, 0.0
        for i in range(4):
            out[12 + i] = 0.0
        out[16] = S[12] + 1.0
        out[18], out[19], out[20] = m[0], m[1], m[2]
    else:
        e_old = 0.5 * (m[0] * nv0 * nv0 + 2.0 * m[1] * nv0 * nv1 + m[2] * nv1 * nv1)
        mn = np.empty(3)
        _mass(P, nk, mn)
        e_new = 0.5 * (mn[0] * nv0 * nv0 + 2.0 * mn[1] * nv0 * nv1 + mn[2] * nv1 * nv1)
        if e_new > 0.0:
            scale = math.sqrt(e_old / e_new)
            nv0, nv1 = nv0 * scale, nv1 * scale
        out[0] = 0.0
        out[2], out[3], out[4], out[5] = q0, q1, nv0, nv1
        for i in range(4):
            out[12 + i] = nk[21 + 2 * i] * nv0 + nk[22 + 2 * i] * nv1
        out[16] = S[12]
        out[18], out[19], out[20] = mn[0], mn[1], mn[2]
    for i in range(1, KIN_AT):
        if not math.isfinite(out[i]):
            out[0] = -2.0
            return


def params(design, config, hand) -> np.ndarray:
    """The ``params`` array of a plant (``hand``: its :class:`.hand.HandTrajectory` or None)."""
    lim, pp = design.limits, design.plant
    return np.array(
        [*design.l_m, *design.k, *pp.link_mass_kg, pp.handle_mass_kg,
         *pp.brake_rotor_inertia_kgm2, *pp.joint_viscous_nms_per_rad,
         *lim.brake_torque_constant_nm_per_a, *lim.brake_torque_max_nm,
         1.0 if config.fidelity.brake_lag else 0.0, config.brake_time_constant_s,
         0.0 if hand is None else 1.0,
         0.0 if hand is None else hand.stiffness_n_per_m,
         0.0 if hand is None else hand.damping_ns_per_m],
        dtype=np.float64)


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`rigid_step` now, not in the first request."""
    if numba is None:
        return
    P = np.zeros(N_PARAMS)
    P[:5] = (0.3, 0.2, 0.124, 0.291, 0.3)
    P[5:9] = 1.0
    S = np.zeros(N_STATE)
    S[1], S[2], S[5], S[6], S[7] = 0.5, 2.0, 1.0, 1.0, 1.0
    inp = np.zeros(N_INPUT)
    inp[0] = 1e-4
    out = np.zeros(N_OUT)
    advance(P, S, inp, out, 1, np.zeros((1, N_PIECE)))
    catch_up(P, S, inp, out, np.zeros((1, N_PIECE)), 2e-4, math.inf, 0.05, 1e-4, 1e-3,
             np.empty(N_SAVE), np.empty(N_RES + N_SENSE))


#: Hand-piece kinds the compiled step evaluates itself (``hand.HandTrajectory`` pieces).
PIECE_KINDS = {"hold": 0.0, "line": 1.0, "circle": 2.0}
N_PIECE = 15


def pieces(traj) -> np.ndarray | None:
    """The hand's piece table for :func:`advance`, or None if a piece is of a kind it lacks.

    Rows: t0, t1, kind, x0, y0, vx, vy, cx, cy, r, phi0, w, press x, press y, side press (a
    circle's press toward its centre); a last row holds the target after the script (kind 3:
    still, no press). ``follow_path`` pieces have no compiled form (None).
    """
    rows = []
    if not isinstance(getattr(traj, "_pieces", None), tuple):
        return None  # a recorded hand: its targets come from Python, one step at a time
    for p in traj._pieces:
        kind = PIECE_KINDS.get(p.kind)
        if kind is None:
            return None
        rows.append((p.t0, p.t1, kind, p.x0, p.y0, p.vx, p.vy, p.cx, p.cy, p.r, p.phi0, p.w,
                     p.press[0], p.press[1], getattr(p, "side_n", 0.0)))
    ex, ey = traj._end
    rows.append((traj.duration_s, math.inf, 3.0, ex, ey, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                 0.0, 0.0))
    return np.array(rows, dtype=np.float64).reshape(-1, N_PIECE)


@_njit
def _target(pc, t, inp):
    """HandTrajectory.at(t) into inp[5:11] (t >= 0)."""
    n = pc.shape[0]
    if t >= pc[n - 1, 0]:
        i = n - 1
    else:
        i = 0
        while i + 1 < n - 1 and pc[i + 1, 0] <= t:
            i += 1
    kind = pc[i, 2]
    tau = t - pc[i, 0]
    if kind == 1.0:
        inp[5], inp[6] = pc[i, 3] + pc[i, 5] * tau, pc[i, 4] + pc[i, 6] * tau
        inp[7], inp[8] = pc[i, 5], pc[i, 6]
    elif kind == 2.0:
        phi = pc[i, 10] + pc[i, 11] * tau
        c, s = math.cos(phi), math.sin(phi)
        r, w = pc[i, 9], pc[i, 11]
        inp[5], inp[6] = pc[i, 7] + r * c, pc[i, 8] + r * s
        inp[7], inp[8] = -r * w * s, r * w * c
        side = pc[i, 14]
        if side != 0.0:
            inp[9], inp[10] = pc[i, 12] - side * c, pc[i, 13] - side * s
            return
    else:
        inp[5], inp[6] = pc[i, 3], pc[i, 4]
        inp[7], inp[8] = 0.0, 0.0
    inp[9], inp[10] = pc[i, 12], pc[i, 13]


@_njit
def advance(P, S, inp, out, n, pc):
    """``n`` steps of :func:`rigid_step` from ``S`` (updated in place) with the currents and
    dt of ``inp``; the hand target from the piece table ``pc`` (rows > 0) at each step's end.
    Returns the steps done (fewer than ``n`` if one had status < 0: ``out[0]`` says which).
    ``out`` holds the last step, with the kinematics of the final pose."""
    for k in range(n):
        if pc.shape[0] > 0:
            _target(pc, S[0] + inp[0], inp)
        rigid_step(P, S, inp, out)
        if out[0] < 0.0:
            return k
        S[0] = out[1]
        S[1], S[2], S[3], S[4] = out[2], out[3], out[4], out[5]
        S[8], S[9], S[10], S[11] = out[6], out[7], out[8], out[9]
        S[12], S[13] = out[16], out[17]
        S[14], S[15], S[16], S[17] = 1.0, out[18], out[19], out[20]
    if n > 0 and out[0] == 1.0:  # refused last step: the kinematics of the kept pose
        _kin(P, S[1], S[2], S[5], out[KIN_AT:])
    return n


#: ``res`` of :func:`catch_up`: steps run, of them late, stopped at the watchdog trip,
#: failed; then :data:`N_SENSE` sensor values (:func:`sense`)
N_RES = 4
N_SENSE = 11
N_SAVE = N_STATE + N_OUT


@_njit
def catch_up(P, S, inp, out, pc, wall, trip_at, late_after, dt, coarse_s, save, res):
    """:meth:`brakebench.emulator.rig.EmulatedRig.advance_to`'s loop in one call: steps of
    :func:`rigid_step` from ``S`` while a step of ``dt`` ends by plant time ``wall`` (+1 ns),
    each of ``dt`` unless the backlog ``wall - t`` exceeds ``late_after``, then of
    ``min(max(dt, backlog - late_after), coarse_s)`` (counted late when the backlog after it
    still exceeds ``late_after``); the hand target from ``pc`` as in :func:`advance`.

    Stops before a step that starts after ``trip_at`` (``res[2] = 1``: the caller ticks the
    watchdog there and calls again with the amplifier's new output). A step with status < 0
    restores ``S`` and ``out`` to what they held at the call and sets ``res[3] = 1`` (the
    caller runs its Python loop, which says what it always did). ``res[0]``, ``res[1]``: steps
    run and of them late; ``res[4:]``: :func:`sense` of the final state."""
    save[:N_STATE] = S
    save[N_STATE:] = out
    ran = 0
    late = 0
    res[2] = 0.0
    res[3] = 0.0
    while S[0] + dt <= wall + 1e-9:
        t = S[0]
        if t > trip_at:
            res[2] = 1.0
            break
        behind = wall - t
        h = dt if behind <= late_after else min(max(dt, behind - late_after), coarse_s)
        inp[0] = h
        if pc.shape[0] > 0:
            _target(pc, S[0] + h, inp)
        rigid_step(P, S, inp, out)
        if out[0] < 0.0:
            S[:] = save[:N_STATE]
            out[:] = save[N_STATE:]
            res[3] = 1.0
            res[0] = 0.0
            res[1] = 0.0
            return
        S[0] = out[1]
        S[1], S[2], S[3], S[4] = out[2], out[3], out[4], out[5]
        S[8], S[9], S[10], S[11] = out[6], out[7], out[8], out[9]
        S[12], S[13] = out[16], out[17]
        S[14], S[15], S[16], S[17] = 1.0, out[18], out[19], out[20]
        if out[0] == 1.0:  # refused: the kinematics of the kept pose (as advance leaves them)
            _kin(P, S[1], S[2], S[5], out[KIN_AT:])
        if wall - S[0] > late_after:
            late += 1
        ran += 1
    res[0] = ran
    res[1] = late
    sense(P, S, out, res[N_RES:])


@_njit
def sense(P, S, out, sv):
    """What :mod:`brakebench.emulator.sensors` reads of the state ``S``/``out`` into ``sv``:
    the brake-shaft angles theta_B = M Phi (4), the hand's force on the handle (2), the coil
    currents behind the torque (4), plant time; the same operations in the same order as the
    Python functions, so the same floats."""
    th1, th2 = S[1], S[2]
    th3, th4 = out[KIN_AT], out[KIN_AT + 1]
    sv[0] = th1 / P[5]
    sv[1] = th2 / P[6]
    sv[2] = th1 + th3 / P[7]
    sv[3] = th2 + th4 / P[8]
    sv[4] = out[10]
    sv[5] = out[11]
    for i in range(4):
        k = P[22 + i]
        sv[6 + i] = S[8 + i] / k if k > 0 else 0.0
    sv[10] = S[0]


if __name__ == "__main__":  # `python -m brakebench.emulator.jitplant`: fill numba's cache
    import time as _time

    _t = _time.perf_counter()
    warm_up()
    print(f"brakebench.emulator.jitplant: {'compiled' if available() else 'numba not installed'}"
          f" in {_time.perf_counter() - _t:.1f} s")
