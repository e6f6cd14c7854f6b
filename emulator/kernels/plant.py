"""The emulator's rigid plant step, written once (a kernel module, :mod:`brakebench.jit`).

:class:`brakebench.emulator.plant.Plant` runs it interpreted (``engine="python"``, the default,
over Python floats and tuples: one step of the §8 scene costs ~10 us) or compiled with numba
(``engine="compiled"``: the same source; a realtime catch-up or a lockstep period of several
steps is one call over the float64 arrays below). Both compute the same floats: where numba
and CPython would round differently (``math.hypot``, which CPython computes with its own
algorithm), the compiled path runs CPython's algorithm written out
(:data:`brakebench.control.kernels.kin.hypot`, through :mod:`.plantkin`).

One step (see :mod:`brakebench.emulator.plant` for the model):

1. brake torque capacity T_i = min(k_t,i |I_i|, T_max,i), optionally lagged (:func:`torques`);
2. H = M + dt C + dt (B_h + dt K_h) J^T J; v_f = H^-1 (M v + dt J^T F_hand) (:func:`rigid_step`);
3. friction (:mod:`.friction`): implicit set-valued, or explicit Karnopp;
4. q <- q + dt v, refused at the closure margin and the mechanical stops (an inelastic stop);
5. v rescaled so that 1/2 v^T M v is the same under M(q_new) as under M(q_old).

Inertia and damping of the closed chain in the coordinates q = (theta1, theta2): kinetic
energy T = 1/2 q_dot^T M(q) q_dot with (defaults in ``Design.plant``, see
:class:`brakebench.control.design.PlantParams`):

* links 1, 2: uniform rods pivoting at O (I = m l^2 / 3);
* link 3: uniform rod from A of length max(l3, l5) (it carries the handle), link 4: rod from B;
  each contributes m |v_cm|^2 + I_cm phi_dot^2 with phi3_dot = (1, 0) q_dot + J_G row 3;
* the handle mass at P: m_h J^T J;
* the four brake rotors on the brake shafts: sum I_Bi a_i a_i^T, with a_i the rows of
  A = M J_G -- reflected through the tendon ratios, so a rotor behind k4 = 0.1 weighs 100x;
* joint viscous friction on the four joints Phi: sum c_j g_j g_j^T (g_j rows of J_G).

Centrifugal/Coriolis terms are not modelled: at the bench's hand speeds (<= 0.2 m/s) they are
below 0.1 N; step 5 keeps the model passive instead.

The kinematics at a pose (``kin``) is :func:`.plantkin.kin_at`'s nested tuple, in the field
order of :class:`brakebench.emulator.plant.Kin`.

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
pk = jit.link("brakebench.emulator.kernels.plantkin", globals())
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
    cl = pk.closure(P, n0, n1, assembly)
    if cl[4] >= CLOSURE_MARGIN and math.isfinite(n0) and math.isfinite(n1):
        nk = pk.kin_at(P, n0, n1, cl[0], cl[1], cl[2], cl[3])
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
    kin = pk.pose_kin(Pt, S[1], S[2], S[5])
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
