"""The emulator's rigid plant step, written once (a kernel module, :mod:`brakebench.jit`).

:class:`brakebench.emulator.plant.Plant` runs it interpreted (``engine="python"``, the default,
over Python floats and tuples: one step of the §8 scene costs ~10 us) or compiled with numba
(``engine="compiled"``: the same source; a realtime catch-up or a lockstep period of several
steps is one call over the float64 arrays below). Both compute the same floats: where numba
and CPython would round differently (``math.hypot``, which CPython computes with its own
algorithm), the compiled path runs :func:`_hypot`, CPython's algorithm written out.

One step (see :mod:`brakebench.emulator.plant` for the model):

1. brake torque capacity T_i = min(k_t,i |I_i|, T_max,i), optionally lagged (:func:`torques`);
2. H = M + dt C + dt (B_h + dt K_h) J^T J; v_f = H^-1 (M v + dt J^T F_hand) (:func:`rigid_step`);
3. friction (:mod:`.friction`): implicit set-valued, or explicit Karnopp;
4. q <- q + dt v, refused at the closure margin and the mechanical stops (an inelastic stop);
5. v rescaled so that 1/2 v^T M v is the same under M(q_new) as under M(q_old).

Kinematics at a pose (:func:`kin_at`) is a nested tuple in the field order of
:class:`brakebench.emulator.plant.Kin`: theta3, theta4, px, py, ax, ay, bx, by, c13, s13, c24,
s24, D, g3 (2), g4 (2), j (4), a (four 2-tuples).

The arrays of the compiled engine (float64), so that one call carries many steps:

* ``params`` (:data:`N_PARAMS`): l1..l5, k1..k4, link masses m1..m4, handle mass, rotor
  inertias Ib1..4, joint viscous c1..c4, torque constants kt1..4, torque limits Tmax1..4,
  brake-lag flag, lag time constant, hand flag, hand K, hand B (``plant.params``); the
  interpreted step takes the same values as a tuple;
* ``state`` (:data:`N_STATE`): t, q0, q1, v0, v1, assembly, bend0, bend1, torque1..4,
  limit_hits, steps, has_m, M00, M01, M11;
* ``inp`` (:data:`N_INPUT`): dt, currents 1..4, hand target x, y, vx, vy, press x, y;
* ``out`` (:data:`N_OUT`): status, t1, q0, q1, v0, v1, torque1..4, hand force x, y,
  omega1..4, limit_hits, steps, M00, M01, M11, then the 29 floats of the kinematics (from
  :data:`KIN_AT`). status: 0 moved, 1 refused (an inelastic stop: the old pose, kinematics
  and M stay; also where the step's inertia matrix is singular or not finite), -1 a
  non-finite current, -2 a non-finite result (the caller then runs the interpreted step,
  which raises or returns what it always did).
"""

import math

import numpy as np

from brakebench import jit
from brakebench.jit import kernel

fr = jit.link("brakebench.emulator.kernels.friction", globals())
ckin = jit.link("brakebench.control.kernels.kin", globals())
hk = jit.link("brakebench.emulator.kernels.hand", globals())

N_PARAMS = 35
N_STATE = 18
N_INPUT = 11
KIN_AT = 21  #: index in ``out`` of the first float of the kinematics
N_KIN = 29
N_OUT = KIN_AT + N_KIN
#: hand-piece table rows of :func:`advance` (``plant.pieces``, :mod:`.hand`)
N_PIECE = hk.N_PIECE
#: ``res`` of :func:`catch_up`: steps run, of them late, stopped at the watchdog trip,
#: failed; then :data:`N_SENSE` sensor values (:func:`sense`)
N_RES = 4
N_SENSE = 11
N_SAVE = N_STATE + N_OUT

#: Smallest 1 - |cos| of the closure triangle at A accepted after a step (parallel singularity).
CLOSURE_MARGIN = 1e-9
#: Mechanical stops: |sin theta3|, |sin theta4| never drop below this (about 0.06 degrees).
STOP_SIN = 1e-3

_T27 = 134217729.0  # 2**27 + 1: Veltkamp's split of a double into two halves
_DBL_MIN = 2.2250738585072014e-308


@kernel
def _hypot(x, y):
    """``math.hypot(x, y)`` of CPython 3.11 (``vector_norm`` in Modules/mathmodule.c), the
    same operations in the same order: exact squares and sums in double-double, one square
    root, one differential correction. The C library's ``hypot``, which numba calls, rounds
    differently in the last bit."""
    x = abs(x)
    y = abs(y)
    mx = 0.0
    if x > mx:
        mx = x
    if y > mx:
        mx = y
    if math.isinf(mx):
        return mx
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if mx == 0.0:
        return mx
    e = math.frexp(mx)[1]
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    frac3 = 0.0
    if e < -1023:  # a subnormal largest value: divided by it instead of scaled
        for v in (x, y):
            v = v / mx
            v = v * v
            old = csum
            csum += v
            frac1 += (old - csum) + v
        return mx * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -e)
    for v in (x, y):
        v = v * scale
        t = v * _T27
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    t = h * _T27
    hi = t - (t - h)
    lo = h - hi
    v = -hi * hi
    old = csum
    csum += v
    frac1 += (old - csum) + v
    v = -2.0 * hi * lo
    old = csum
    csum += v
    frac2 += (old - csum) + v
    v = -lo * lo
    old = csum
    csum += v
    frac3 += (old - csum) + v
    v = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + v / (2.0 * h)) / scale


#: |(x, y)|: CPython's own where the kernels run interpreted, :func:`_hypot` where compiled
hypot = math.hypot if jit.is_interpreted(globals()) else _hypot


# -- kinematics --------------------------------------------------------------------------

@kernel
def closure(P, theta1, theta2, assembly):
    """Link-3 and link-4 directions from the actuated angles (as
    ``brakebench.control.kinematics.forward_kinematics``): (c13, s13, c24, s24, cos_margin),
    cos_margin = 1 - |cos| of the angle at A of the triangle A-B-C (0 at the parallel
    singularity), -1 (and NaNs) when links 3, 4 cannot close."""
    l1, l2, l3, l4 = P[0], P[1], P[2], P[3]
    ax, ay = l1 * math.cos(theta1), l1 * math.sin(theta1)
    bx, by = l2 * math.cos(theta2), l2 * math.sin(theta2)
    dx, dy = bx - ax, by - ay
    dist = hypot(dx, dy)
    if dist == 0.0:
        return (math.nan, math.nan, math.nan, math.nan, -1.0)
    ux, uy = dx / dist, dy / dist
    ca = (l3 * l3 + dist * dist - l4 * l4) / (2.0 * l3 * dist)
    if not -1.0 <= ca <= 1.0:
        return (math.nan, math.nan, math.nan, math.nan, -1.0)
    sa = assembly * math.sqrt(1.0 - ca * ca)
    c13, s13 = ux * ca - uy * sa, uy * ca + ux * sa
    cx, cy = ax + l3 * c13 - bx, ay + l3 * s13 - by
    n = hypot(cx, cy)
    return (c13, s13, cx / n, cy / n, 1.0 - abs(ca))


@kernel
def kin_at(P, theta1, theta2, c13, s13, c24, s24):
    """All Jacobian terms at a closed pose (``_jacobian_terms`` of control.kinematics), in the
    field order of ``plant.Kin``. ``a`` holds the rows of A = M J_G (omega_B = A q_dot);
    ``g3``, ``g4`` rows 3, 4 of J_G; ``j`` is J (p_dot = J q_dot) row-major."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    k1, k2, k3, k4 = P[5], P[6], P[7], P[8]
    c1, s1, c2, s2 = math.cos(theta1), math.sin(theta1), math.cos(theta2), math.sin(theta2)
    D, a31, a32, a41, a42 = ckin.closure_terms((l1, l2, l3, l4, l5), s1, c1, s2, c2, s13, c13,
                                               s24, c24)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    inv = 1.0 / D if D != 0.0 else math.copysign(math.inf, D)
    g30, g31 = a31 * inv, a32 * inv
    g40, g41 = a41 * inv, a42 * inv
    theta3 = math.atan2(s13 * c1 - c13 * s1, c13 * c1 + s13 * s1)
    theta4 = math.atan2(s24 * c2 - c24 * s2, c24 * c2 + s24 * s2)
    ax, ay = l1 * c1, l1 * s1
    return (theta3, theta4, ax + l5 * c13, ay + l5 * s13, ax, ay, l2 * c2, l2 * s2,
            c13, s13, c24, s24, D, (g30, g31), (g40, g41),
            (e1x + e13x + e13x * g30, e13x * g31, e1y + e13y + e13y * g30, e13y * g31),
            # omega_B = M Phi_dot (Eqs. 10-11): thetaB3 = theta1 + theta3/k3, and so on
            ((1.0 / k1, 0.0), (0.0, 1.0 / k2), (1.0 + g30 / k3, g31 / k3),
             (g40 / k4, 1.0 + g41 / k4)))


@kernel
def pose_kin(P, theta1, theta2, assembly):
    """:func:`kin_at` of the pose (theta1, theta2) on the closure branch ``assembly``."""
    cl = closure(P, theta1, theta2, assembly)
    return kin_at(P, theta1, theta2, cl[0], cl[1], cl[2], cl[3])


@kernel
def inverse(P, side, px, py):
    """Working-mode inverse kinematics of one point (``control.kinematics.pose_trig``) on the
    elbow side ``side`` (+1 / -1): (True, theta1, theta2, c13, s13, c24, s24), or False and
    NaNs when the point is out of reach."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    r = hypot(px, py)
    if r == 0.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    ux, uy = px / r, py / r
    ca = (l1 * l1 + r * r - l5 * l5) / (2.0 * l1 * r)
    if not -1.0 <= ca <= 1.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    sa = side * math.sqrt(1.0 - ca * ca)
    c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
    dx, dy = px - l1 * c1, py - l1 * s1
    n = hypot(dx, dy)
    c13, s13 = dx / n, dy / n
    cx, cy = l1 * c1 + l3 * c13, l1 * s1 + l3 * s13
    rc = hypot(cx, cy)
    if rc == 0.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    vx, vy = cx / rc, cy / rc
    cb = (l2 * l2 + rc * rc - l4 * l4) / (2.0 * l2 * rc)
    if not -1.0 <= cb <= 1.0:
        return (False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    sb = -side * math.sqrt(1.0 - cb * cb)
    c2, s2 = vx * cb - vy * sb, vy * cb + vx * sb
    ex, ey = cx - l2 * c2, cy - l2 * s2
    m = hypot(ex, ey)
    return (True, math.atan2(s1, c1), math.atan2(s2, c2), c13, s13, ex / m, ey / m)


# -- dynamics ----------------------------------------------------------------------------

@kernel
def mass(P, kin):
    """(M00, M01, M11) of M(q) [kg m^2] at the kinematics ``kin`` (``plant`` describes the
    model: rods, handle mass, rotors reflected through A = M J_G)."""
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    m1, m2, m3, m4, mh = P[9], P[10], P[11], P[12], P[13]
    m00 = m1 * l1 * l1 / 3.0
    m11 = m2 * l2 * l2 / 3.0
    m01 = 0.0
    # link 3: v_cm = l1 e1 q1_dot + (L3/2) e13 phi3_dot
    L3 = max(l3, l5)
    g3 = kin[13]
    w0, w1 = 1.0 + g3[0], g3[1]
    ex, ey = -kin[9] * 0.5 * L3, kin[8] * 0.5 * L3
    c0x, c0y = -kin[5] + ex * w0, kin[4] + ey * w0
    c1x, c1y = ex * w1, ey * w1
    i3 = m3 * L3 * L3 / 12.0
    m00 += m3 * (c0x * c0x + c0y * c0y) + i3 * w0 * w0
    m01 += m3 * (c0x * c1x + c0y * c1y) + i3 * w0 * w1
    m11 += m3 * (c1x * c1x + c1y * c1y) + i3 * w1 * w1
    # link 4: v_cm = l2 e2 q2_dot + (l4/2) e24 phi4_dot
    g4 = kin[14]
    w0, w1 = g4[0], 1.0 + g4[1]
    ex, ey = -kin[11] * 0.5 * l4, kin[10] * 0.5 * l4
    c0x, c0y = ex * w0, ey * w0
    c1x, c1y = -kin[7] + ex * w1, kin[6] + ey * w1
    i4 = m4 * l4 * l4 / 12.0
    m00 += m4 * (c0x * c0x + c0y * c0y) + i4 * w0 * w0
    m01 += m4 * (c0x * c1x + c0y * c1y) + i4 * w0 * w1
    m11 += m4 * (c1x * c1x + c1y * c1y) + i4 * w1 * w1
    # handle
    j00, j01, j10, j11 = kin[15]
    m00 += mh * (j00 * j00 + j10 * j10)
    m01 += mh * (j00 * j01 + j10 * j11)
    m11 += mh * (j01 * j01 + j11 * j11)
    # brake rotors, reflected through A = M J_G
    a = kin[16]
    for i in range(4):
        ax, ay = a[i]
        ib = P[14 + i]
        m00 += ib * ax * ax
        m01 += ib * ax * ay
        m11 += ib * ay * ay
    return (m00, m01, m11)


@kernel
def energy(m, v0, v1):
    """1/2 v^T M v."""
    return 0.5 * (m[0] * v0 * v0 + 2.0 * m[1] * v0 * v1 + m[2] * v1 * v1)


@kernel
def capacity(P, c0, c1, c2, c3):
    """Brake torque [N m] for coil currents [A]: proportional, saturating, magnitude only."""
    return (min(P[22] * abs(c0), P[26]), min(P[23] * abs(c1), P[27]),
            min(P[24] * abs(c2), P[28]), min(P[25] * abs(c3), P[29]))


@kernel
def torques(P, c0, c1, c2, c3, prev, dt):
    """The brake torque over a step of ``dt`` from the torque ``prev``: :func:`capacity`,
    through the first-order lag (its exact discretisation) where the plant models one."""
    t0, t1, t2, t3 = capacity(P, c0, c1, c2, c3)
    if P[30] == 0.0:
        return (t0, t1, t2, t3)
    alpha = -math.expm1(-dt / P[31])
    p0, p1, p2, p3 = prev
    return (p0 + (t0 - p0) * alpha, p1 + (t1 - p1) * alpha, p2 + (t2 - p2) * alpha,
            p3 + (t3 - p3) * alpha)


@kernel
def rigid_step(P, q0, q1, v0, v1, assembly, bend0, bend1, kin, m, torque, dt, tx, ty, tvx,
               tvy, press, karnopp, band, omega):
    """One rigid step of ``dt`` from the pose (q0, q1) (kinematics ``kin``, inertia ``m``)
    moving at (v0, v1), with the brake torque ``torque`` over the step and, where the plant
    has a hand (``P[32]``), its target (tx, ty), (tvx, tvy) and press at the step's end.
    ``karnopp``: the explicit Karnopp friction (band ``band``, the brake shafts' velocities
    ``omega`` at the step's start) instead of the implicit solve.

    Returns (status, q0, q1, v0, v1, kin, m, hand force x, y, omega): status 0 moved, 1
    refused (an inelastic stop: the old pose, ``kin`` and ``m`` stay, v = 0)."""
    g30, g31 = kin[13]
    g40, g41 = kin[14]
    j00, j01, j10, j11 = kin[15]
    c1, c2, c3, c4 = P[18], P[19], P[20], P[21]  # joint viscous friction in q coordinates
    cd0 = c1 + c3 * g30 * g30 + c4 * g40 * g40
    cd1 = c3 * g30 * g31 + c4 * g40 * g41
    cd2 = c2 + c3 * g31 * g31 + c4 * g41 * g41
    h00, h01, h11 = m[0] + dt * cd0, m[1] + dt * cd1, m[2] + dt * cd2
    r0 = m[0] * v0 + m[1] * v1
    r1 = m[1] * v0 + m[2] * v1
    if P[32] != 0.0:  # the hand's impedance, implicit (linearised p(q + dt v))
        kh, bh = P[33], P[34]
        fx = kh * (tx - kin[2]) + bh * tvx + press[0]
        fy = kh * (ty - kin[3]) + bh * tvy + press[1]
        w = dt * (bh + dt * kh)
        h00 += w * (j00 * j00 + j10 * j10)
        h01 += w * (j00 * j01 + j10 * j11)
        h11 += w * (j01 * j01 + j11 * j11)
        r0 += dt * (j00 * fx + j10 * fy)
        r1 += dt * (j01 * fx + j11 * fy)
    else:
        kh = bh = fx = fy = 0.0
    if not fr.solvable(h00, h01, h11):  # a singular or non-finite inertia: refused, a stop
        return (1, q0, q1, 0.0, 0.0, kin, m, fx, fy, (0.0, 0.0, 0.0, 0.0))
    vf = fr.solve2(h00, h01, h11, r0, r1)
    a = kin[16]
    if not karnopp:
        nv = fr.implicit_friction((h00, h01, h11), vf, a, (dt * torque[0], dt * torque[1],
                                                           dt * torque[2], dt * torque[3]))
    else:
        te = [0.0, 0.0, 0.0, 0.0]
        for i in range(4):
            ax, ay = a[i]
            gx, gy = fr.solve2(h00, h01, h11, ax, ay)
            te[i] = (ax * vf[0] + ay * vf[1]) / (dt * (ax * gx + ay * gy))
        tau = fr.karnopp_torques(omega, torque, (te[0], te[1], te[2], te[3]), band)
        gx = 0.0
        gy = 0.0
        for i in range(4):
            gx += a[i][0] * tau[i]
        for i in range(4):
            gy += a[i][1] * tau[i]
        dv = fr.karnopp_limit(h00, h01, h11, vf, fr.solve2(h00, h01, h11, dt * gx, dt * gy))
        nv = (vf[0] + dv[0], vf[1] + dv[1])
    # hand force actually applied over the step (implicit: uses the end-of-step velocity)
    nv0, nv1 = nv
    pvx, pvy = j00 * nv0 + j01 * nv1, j10 * nv0 + j11 * nv1
    hfx, hfy = fx - (bh + dt * kh) * pvx, fy - (bh + dt * kh) * pvy
    n0, n1 = q0 + dt * nv0, q1 + dt * nv1
    cl = closure(P, n0, n1, assembly)
    if cl[4] >= CLOSURE_MARGIN and math.isfinite(n0) and math.isfinite(n1):
        nk = kin_at(P, n0, n1, cl[0], cl[1], cl[2], cl[3])
        # mechanical stops keep both chains bent to their working-mode side: the handle
        # cannot pass through the reach boundary into the other working mode
        if not (math.sin(nk[0]) * bend0 < STOP_SIN or math.sin(nk[1]) * bend1 < STOP_SIN):
            e_old = energy(m, nv0, nv1)
            mn = mass(P, nk)
            e_new = energy(mn, nv0, nv1)
            if e_new > 0.0:
                scale = math.sqrt(e_old / e_new)
                nv0, nv1 = nv0 * scale, nv1 * scale
            na = nk[16]
            return (0, n0, n1, nv0, nv1, nk, mn, hfx, hfy,
                    (na[0][0] * nv0 + na[0][1] * nv1, na[1][0] * nv0 + na[1][1] * nv1,
                     na[2][0] * nv0 + na[2][1] * nv1, na[3][0] * nv0 + na[3][1] * nv1))
    # inelastic stop: refuse the move, lose the kinetic energy
    return (1, q0, q1, 0.0, 0.0, kin, m, hfx, hfy, (0.0, 0.0, 0.0, 0.0))


# -- the compiled engine's arrays ----------------------------------------------------------

@kernel
def _ptuple(P):
    """The ``params`` array as the tuple the step takes."""
    return (P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7], P[8], P[9], P[10], P[11], P[12],
            P[13], P[14], P[15], P[16], P[17], P[18], P[19], P[20], P[21], P[22], P[23], P[24],
            P[25], P[26], P[27], P[28], P[29], P[30], P[31], P[32], P[33], P[34])


@kernel
def _put_kin(out, k):
    """The kinematics ``k`` into ``out[KIN_AT:]``."""
    (out[21], out[22], out[23], out[24], out[25], out[26], out[27], out[28], out[29], out[30],
     out[31], out[32], out[33]) = k[:13]
    out[34], out[35] = k[13]
    out[36], out[37] = k[14]
    out[38], out[39], out[40], out[41] = k[15]
    a = k[16]
    out[42], out[43] = a[0]
    out[44], out[45] = a[1]
    out[46], out[47] = a[2]
    out[48], out[49] = a[3]


@kernel
def array_step(Pt, S, inp, out):
    """One :func:`rigid_step` (implicit friction) from the state ``S`` with the input ``inp``
    into ``out`` (``Pt``: the params as :func:`_ptuple`)."""
    dt = inp[0]
    c0, c1, c2, c3 = inp[1], inp[2], inp[3], inp[4]
    if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)
            and math.isfinite(c3)):
        out[0] = -1.0
        return
    torque = torques(Pt, c0, c1, c2, c3, (S[8], S[9], S[10], S[11]), dt)
    kin = pose_kin(Pt, S[1], S[2], S[5])
    m = (S[15], S[16], S[17]) if S[14] != 0.0 else mass(Pt, kin)
    st, q0, q1, v0, v1, nk, nm, hfx, hfy, om = rigid_step(
        Pt, S[1], S[2], S[3], S[4], S[5], S[6], S[7], kin, m, torque, dt, inp[5], inp[6],
        inp[7], inp[8], (inp[9], inp[10]), False, 0.0, (0.0, 0.0, 0.0, 0.0))
    out[0] = float(st)
    out[1] = S[0] + dt
    out[2], out[3], out[4], out[5] = q0, q1, v0, v1
    out[6], out[7], out[8], out[9] = torque
    out[10], out[11] = hfx, hfy
    out[12], out[13], out[14], out[15] = om
    out[16] = S[12] + float(st)
    out[17] = S[13] + 1.0
    out[18], out[19], out[20] = nm
    _put_kin(out, nk)
    for i in range(1, KIN_AT):
        if not math.isfinite(out[i]):
            out[0] = -2.0
            return


@kernel
def _store(S, out):
    """The state ``out`` holds into ``S``."""
    S[0] = out[1]
    S[1], S[2], S[3], S[4] = out[2], out[3], out[4], out[5]
    S[8], S[9], S[10], S[11] = out[6], out[7], out[8], out[9]
    S[12], S[13] = out[16], out[17]
    S[14], S[15], S[16], S[17] = 1.0, out[18], out[19], out[20]


@kernel
def _target(pc, t, inp):
    """The hand's target at ``t`` >= 0 from the piece table ``pc`` (``plant.pieces``) into
    ``inp[5:11]``."""
    n = pc.shape[0]
    if t >= pc[n - 1, 0]:
        i = n - 1
    else:
        i = 0
        while i + 1 < n - 1 and pc[i + 1, 0] <= t:
            i += 1
    inp[5], inp[6], inp[7], inp[8], inp[9], inp[10] = hk.piece_target(pc[i], t - pc[i, 0])


@kernel
def advance(P, S, inp, out, n, pc):
    """``n`` steps of :func:`array_step` from ``S`` (updated in place) with the currents and
    dt of ``inp``; the hand target from the piece table ``pc`` (rows > 0) at each step's end.
    Returns the steps done (fewer than ``n`` if one had status < 0: ``out[0]`` says which).
    ``out`` holds the last step."""
    Pt = _ptuple(P)
    for k in range(n):
        if pc.shape[0] > 0:
            _target(pc, S[0] + inp[0], inp)
        array_step(Pt, S, inp, out)
        if out[0] < 0.0:
            return k
        _store(S, out)
    return n


@kernel
def catch_up(P, S, inp, out, pc, wall, trip_at, late_after, dt, coarse_s, save, res):
    """:meth:`brakebench.emulator.rig.EmulatedRig.advance_to`'s loop in one call: steps of
    :func:`array_step` from ``S`` while a step of ``dt`` ends by plant time ``wall`` (+1 ns),
    each of ``dt`` unless the backlog ``wall - t`` exceeds ``late_after``, then of
    ``min(max(dt, backlog - late_after), coarse_s)`` (counted late when the backlog after it
    still exceeds ``late_after``); the hand target from ``pc`` as in :func:`advance`.

    Stops before a step that starts after ``trip_at`` (``res[2] = 1``: the caller ticks the
    watchdog there and calls again with the amplifier's new output). A step with status < 0
    restores ``S`` and ``out`` to what they held at the call and sets ``res[3] = 1`` (the
    caller runs its Python loop, which says what it always did). ``res[0]``, ``res[1]``: steps
    run and of them late; ``res[4:]``: :func:`sense` of the final state."""
    Pt = _ptuple(P)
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
        array_step(Pt, S, inp, out)
        if out[0] < 0.0:
            S[:] = save[:N_STATE]
            out[:] = save[N_STATE:]
            res[3] = 1.0
            res[0] = 0.0
            res[1] = 0.0
            return
        _store(S, out)
        if wall - S[0] > late_after:
            late += 1
        ran += 1
    res[0] = ran
    res[1] = late
    sense(P, S, out, res[N_RES:])


@kernel
def sense(P, S, out, sv):
    """What :mod:`brakebench.emulator.sensors` reads of the state ``S``/``out`` into ``sv``:
    the brake-shaft angles theta_B = M Phi (4), the hand's force on the handle (2), the coil
    currents behind the torque (4), plant time."""
    sv[0], sv[1], sv[2], sv[3] = ckin.brake_angles((P[5], P[6], P[7], P[8]),
                                                   (S[1], S[2], out[KIN_AT], out[KIN_AT + 1]))
    sv[4] = out[10]
    sv[5] = out[11]
    for i in range(4):
        k = P[22 + i]
        sv[6 + i] = S[8 + i] / k if k > 0 else 0.0
    sv[10] = S[0]


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`advance` and :func:`catch_up` now, not in
    the first request."""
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
