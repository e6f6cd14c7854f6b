"""The whole lockstep cycle in one compiled call per block of cycles (a kernel module,
:mod:`brakebench.jit`).

What :func:`brakebench.runtime.inprocess.run_point` does with a thread, a device, a rig and a
log writer, cycle by cycle, over the kernels that each of those runs (no formula here is
written again):

* the device's command: each current clamped (:func:`codec.clamp`) and rounded to its
  register's resolution, as :class:`~brakebench.runtime.inprocess.InProcessDevice` does;
* the rig: the amplifier's command, its tick and report (:mod:`.amplifier`), one lockstep
  period of plant steps on a valid command with the hand's script (:func:`plant.advance`),
  the sensors (:func:`plant.sense`, :func:`sensors.reading`);
* the device's reply: the forces through float32, the currents to their register's
  resolution, the encoder counts and the plant time unwrapped (:func:`codec.count_step`,
  :func:`codec.time_step`, :func:`codec.angle`);
* the loop: the measured-current watch, the amplifier's fault bits, the force limit, the
  sensor check, the velocity estimate and the cycle (:func:`cycle.step_flat`), the command
  check (the loop's predicates, :mod:`brakebench.control.kernels.account`), the latch
  (brakes released at once: one more valid command), the run's states (running, stopping
  for ``release_cycles``, faulted for as many) and its summary figures (the loop's
  ``account`` kernel on views of ``U`` and ``F``), and one log row per cycle in
  :data:`LOG_COLUMNS` order.

The arrays (float64 unless said; the driver is :mod:`brakebench.runtime.fused`):

* plant: ``P``, ``S``, ``inp``, ``out``, ``pc`` as :mod:`brakebench.emulator.kernels.plant`
  takes them, ``sv`` (:data:`~brakebench.emulator.kernels.plant.N_SENSE`);
* amplifier: its state tuple ``a`` (passed in and returned) and inputs ``c``;
* cycle: ``Pc``, ``W``, ``Sh``, ``E`` (:func:`brakebench.control.cycle.pack_config_array`,
  :func:`~brakebench.control.cycle.pack_scene`), the estimator's state ``X``;
* ``D``: the constants (indices ``D_*``); ``U`` (int64) and ``F``: the loop's, the device's
  and the run's state (``U_*``, ``F_*``); ``M``: the hand script's motion intervals (n, 2);
* ``L``: the log rows (rows, 43).

Timing columns (``lateness_us`` .. ``period_us``) are NaN: a fused cycle has no wake-up, no
exchange and no compute time of its own.
"""

from __future__ import annotations

import math

import numpy as np

from brakebench.jit import kernel, link

codec = link("brakebench.device.kernels.codec", globals())
cyc = link("brakebench.control.kernels.cycle", globals())
ctl = link("brakebench.control.kernels.control", globals())
amplifier = link("brakebench.emulator.kernels.amplifier", globals())
sensors = link("brakebench.emulator.kernels.sensors", globals())
plant = link("brakebench.emulator.kernels.plant", globals())
acc = link("brakebench.control.kernels.account", globals())

N_COLUMNS = 43
# loop states (loopstate.STATE_CODES)
IDLE, RUNNING, STOPPING, FAULTED = 0, 2, 3, 4
#: the decision's mode code of a refused cycle (loopstate.MODE_CODES["singular"])
MODE_SINGULAR = 6

# D: constants
D_CMD_SCALE = 0  # 4: the command registers' current resolution [A]
D_IN_SCALE = 4  # 4: the measured-current registers' resolution [A]
D_CMAX = 8  # 4: the profile's current limits (the device's clamp) [A]
D_CPR = 12  # the rig's encoder counts per revolution
D_ENC_SCALE = 13  # the device's 2π / counts per revolution
D_ENC_SIGN = 14  # 4
D_ENC_OFF = 18  # 4
D_FORCE_SCALE = 22  # 2
D_BIAS = 24  # 2: the force sensor's bias [N]
D_RESOLUTION = 26  # the force sensor's quantum [N] (0: none)
D_TOL = 27  # the measured-current tolerance [A] (inf: none)
D_CUR_LIM = 28  # cycles of disagreement before a latch
D_FORCE_MAX2 = 29  # the profile's force limit squared [N²] (inf: none)
D_DURATION = 30  # the experiment's duration [s]
D_EPS_V = 31  # ControlParams.handle_speed_eps_m_per_s
D_EPS_F = 32  # ControlParams.hand_force_eps_n
D_NSUB = 33  # plant steps per lockstep period
D_DT = 34  # their step [s]
D_LIM = 35  # 4: the cycle's current limits [A]
D_WALL = 39  # 1.0: the experiment has a wall (distance along the first)
D_WALL_P = 40  # 2: its point
D_WALL_N = 42  # 2: its normal
D_RELEASE = 44  # release cycles
N_D = 45

# U: int64 state
U_HB = 0  # the loop's heartbeat
U_COUNTER = 1  # the rig's sample counter
U_STATE = 2
U_RELEASE = 3  # release cycles left
U_CUR_BAD = 4
U_ACC = 5  # 4: the device's unwrapped counts
U_RAW = 9  # 4: its last raw counts
U_TIME_US = 13  # its unwrapped plant time [µs]
U_TIME_RAW = 14
U_HAVE = 15  # the device has had a frame
U_CYCLE = 16  # the loop's cycle count
U_FAULT = 17  # why it latched: FAULT_*
U_AUX = 18  # a detail of it (a status, the fault bits, a brake)
U_RUN = 19  # 3: the run's integer figures (the account kernel's N_*)
U_CYCLES = U_RUN + acc.N_CYCLES  # the run's cycles
U_STOP_HITS = U_RUN + acc.N_STOP_HITS
U_SEEN = U_RUN + acc.N_SEEN  # the reference forces used (bits)
U_ENABLE = 22  # the command's ENABLE
U_DONE = 23  # 1: the run ended (completed), 2: ended faulted
U_ERROR = 24  # ERR_*: what the fused cycle cannot compute (the run stops there)
U_STARTED = 25  # the run has begun (the start cycle came)
U_FAULT_CUR_BAD = 26  # the disagreeing cycles when it latched
U_FAULT_CYCLE = 27  # the loop cycle of the latch
N_U = 28

# F: float state
F_CMD = 0  # 4: the command's currents [A]
F_T0 = 4  # the run's first sample time (NaN: none yet)
F_T = 5  # the run's time
F_RUN = 6  # 11: the run's float figures (the account kernel's A_*)
F_MAX_GAMMA = F_RUN + acc.A_MAX_GAMMA
F_STUCK = F_RUN + acc.A_STUCK
F_STUCK_MOVING = F_RUN + acc.A_STUCK_MOVING
F_JAMMED = F_RUN + acc.A_JAMMED
F_JAMMED_MOVING = F_RUN + acc.A_JAMMED_MOVING
F_MAX_PEN = F_RUN + acc.A_MAX_PEN
F_DIST = F_RUN + acc.A_DIST
F_M = 17  # 4: the measured currents of the latch's frame
F_C = 21  # 4: the command they were compared with
F_TAU = 25  # 4: the refused torque
F_CUR = 29  # 4: the refused currents
F_FORCE = 33  # 2: the frame's force
F_P = 35  # 2: the handle position of a refused cycle
F_THETA = 37  # 4
F_ERR = 41  # the loop-closure error
F_NOW = 42  # the rig's clock (plant time of the commands) [s]
N_F = 43

FAULT_CURRENT, FAULT_AMP, FAULT_FORCE, FAULT_NONFINITE, FAULT_CYCLE, FAULT_REFUSED = (
    1, 2, 3, 4, 5, 6)
ERR_PLANT, ERR_READING, ERR_REGISTERS = 1, 2, 3
_F32_MAX = 3.4028234663852886e38


@kernel
def _command(P, S, inp, out, pc, a, c, D, U, F, bits, hb, c0, c1, c2, c3):
    """The rig takes a command (the amplifier's, then a lockstep period of plant steps when
    it is valid); returns the amplifier's state (``U[U_ERROR]`` set when a step failed)."""
    a, valid, _ = amplifier.command(a, c, bits, hb, (c0, c1, c2, c3), F[F_NOW])
    if valid:
        o0, o1, o2, o3 = amplifier.output(a)
        inp[0] = D[D_DT]
        inp[1] = o0
        inp[2] = o1
        inp[3] = o2
        inp[4] = o3
        n = int(D[D_NSUB])
        if plant.advance(P, S, inp, out, n, pc) < n:
            U[U_ERROR] = ERR_PLANT
        U[U_COUNTER] += 1
    return a


@kernel
def exchange(P, S, inp, out, pc, sv, a, c, D, U, F):
    """One cycle's FC23 with the command ``F[F_CMD:]`` (``U[U_ENABLE]``, ``U[U_HB]``):
    (amplifier state, brake angles, force, status, faults, counter, plant time, measured
    currents); ``U[U_ERROR]`` set where the registers would not carry a value."""
    k0 = round(codec.clamp(F[0], D[D_CMAX]) / D[D_CMD_SCALE])
    k1 = round(codec.clamp(F[1], D[D_CMAX + 1]) / D[D_CMD_SCALE + 1])
    k2 = round(codec.clamp(F[2], D[D_CMAX + 2]) / D[D_CMD_SCALE + 2])
    k3 = round(codec.clamp(F[3], D[D_CMAX + 3]) / D[D_CMD_SCALE + 3])
    if not (0 <= k0 <= 0xFFFF and 0 <= k1 <= 0xFFFF and 0 <= k2 <= 0xFFFF
            and 0 <= k3 <= 0xFFFF):
        U[U_ERROR] = ERR_REGISTERS
    bits = 1 if U[U_ENABLE] else 0
    a = _command(P, S, inp, out, pc, a, c, D, U, F, bits, U[U_HB], k0 * D[D_CMD_SCALE],
                 k1 * D[D_CMD_SCALE + 1], k2 * D[D_CMD_SCALE + 2], k3 * D[D_CMD_SCALE + 3])
    a = amplifier.tick(a, c, F[F_NOW])  # the read's
    status, faults, echo = amplifier.report(a, c, True)
    plant.sense(P, S, out, sv)
    ok, v, _counts = sensors.reading(
        status, faults, echo, 0, U[U_COUNTER], sv[10], sv[4], sv[5],
        (sv[0], sv[1], sv[2], sv[3]), (sv[6], sv[7], sv[8], sv[9]),
        (D[D_CPR], D[D_BIAS], D[D_BIAS + 1], D[D_RESOLUTION]), False, 0.0, 0.0, 0, (0, 0, 0, 0))
    st, ft, _echo, _late, counter, t_raw, fx, fy, e0, e1, e2, e3, i0, i1, i2, i3 = v
    if not ok or not (-_F32_MAX <= fx <= _F32_MAX and -_F32_MAX <= fy <= _F32_MAX):
        U[U_ERROR] = ERR_READING
        return a, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0), 0, 0, 0, 0.0, (0.0, 0.0, 0.0, 0.0)
    fx = np.float64(np.float32(fx))
    fy = np.float64(np.float32(fy))
    n0 = round(i0 / D[D_IN_SCALE])
    n1 = round(i1 / D[D_IN_SCALE + 1])
    n2 = round(i2 / D[D_IN_SCALE + 2])
    n3 = round(i3 / D[D_IN_SCALE + 3])
    if not (0 <= n0 <= 0xFFFF and 0 <= n1 <= 0xFFFF and 0 <= n2 <= 0xFFFF
            and 0 <= n3 <= 0xFFFF):
        U[U_ERROR] = ERR_REGISTERS
    raw = (e0, e1, e2, e3)
    if U[U_HAVE] == 0:
        for i in range(4):
            U[U_ACC + i] = raw[i]
        U[U_TIME_US] = t_raw
        U[U_HAVE] = 1
    else:
        for i in range(4):
            U[U_ACC + i] = codec.count_step(U[U_ACC + i], U[U_RAW + i], raw[i])
        U[U_TIME_US] = codec.time_step(U[U_TIME_US], U[U_TIME_RAW], t_raw)
    for i in range(4):
        U[U_RAW + i] = raw[i]
    U[U_TIME_RAW] = t_raw
    sc = D[D_ENC_SCALE]
    theta = (codec.angle(D[D_ENC_SIGN], U[U_ACC], sc, D[D_ENC_OFF]),
             codec.angle(D[D_ENC_SIGN + 1], U[U_ACC + 1], sc, D[D_ENC_OFF + 1]),
             codec.angle(D[D_ENC_SIGN + 2], U[U_ACC + 2], sc, D[D_ENC_OFF + 2]),
             codec.angle(D[D_ENC_SIGN + 3], U[U_ACC + 3], sc, D[D_ENC_OFF + 3]))
    return (a, theta, (fx * D[D_FORCE_SCALE], fy * D[D_FORCE_SCALE + 1]), st, ft, counter,
            U[U_TIME_US] * 1e-6,
            (n0 * D[D_IN_SCALE], n1 * D[D_IN_SCALE + 1], n2 * D[D_IN_SCALE + 2],
             n3 * D[D_IN_SCALE + 3]))


@kernel
def latch(P, S, inp, out, pc, a, c, D, U, F, code, aux):
    """``ControlLoop._latch``: the command released, written at once (one more valid
    command, so one more lockstep period), FAULTED, the run's release cycles."""
    F[0] = F[1] = F[2] = F[3] = 0.0
    U[U_ENABLE] = 0
    U[U_HB] = (U[U_HB] + 1) & 0xFFFF
    a = _command(P, S, inp, out, pc, a, c, D, U, F, 0, U[U_HB], 0.0, 0.0, 0.0, 0.0)
    if U[U_STATE] != FAULTED and U[U_FAULT] == 0:
        U[U_FAULT] = code
        U[U_AUX] = aux
        U[U_FAULT_CYCLE] = U[U_CYCLE]
        U[U_FAULT_CUR_BAD] = U[U_CUR_BAD]
        U[U_RELEASE] = int(D[D_RELEASE])
    U[U_STATE] = FAULTED
    return a


@kernel
def _row(L, n, cycle, t_s, state, theta_b, force, omega, r, cmd):
    """One log row (loopstate.log_row) of the cycle tuple ``r``."""
    status, p, v, fd, pen, d, _cur, th, _wx, _wy, _err = r
    tau = d[0]
    sl = d[5]
    R = L[n]
    R[0] = cycle
    R[1] = t_s
    R[2] = state
    R[3], R[4], R[5], R[6] = theta_b
    R[7], R[8], R[9], R[10] = th
    R[11], R[12], R[13], R[14] = omega
    R[15], R[16] = p
    R[17], R[18] = v
    R[19], R[20] = force
    R[21], R[22] = fd
    R[23], R[24] = d[1], d[2]
    R[25], R[26], R[27], R[28] = tau
    R[29], R[30], R[31], R[32] = cmd
    R[33] = d[3]
    R[34] = d[4]
    R[35] = 1.0 if d[6] else 0.0
    R[36] = ((1 if sl[0] else 0) | (2 if sl[1] else 0) | (4 if sl[2] else 0)
             | (8 if sl[3] else 0))
    R[37] = d[7] if status == 0 else MODE_SINGULAR
    R[38] = pen
    R[39] = R[40] = R[41] = R[42] = math.nan


@kernel
def step(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X, D, U, F, M, L, n):
    """One loop cycle (``ControlLoop._cycle`` and ``_process``) while a run is on: returns
    (the amplifier's state, the log rows written: 0 or 1, into ``L[n]``)."""
    state = U[U_STATE]
    if state != FAULTED:  # lockstep: a faulted bench repeats its heartbeat (the plant holds)
        U[U_HB] = (U[U_HB] + 1) & 0xFFFF
    c0, c1, c2, c3 = F[0], F[1], F[2], F[3]  # the command this reply answers
    a, theta_b, force, _status, faults, _counter, t_s, m = exchange(
        P, S, inp, out, pc, sv, a, c, D, U, F)
    U[U_CYCLE] += 1
    if U[U_ERROR] != 0:
        return a, 0
    # the measured currents against the command
    tol = D[D_TOL]
    lim = (D[D_LIM], D[D_LIM + 1], D[D_LIM + 2], D[D_LIM + 3])
    if acc.current_disagrees(m, (c0, c1, c2, c3), tol):
        U[U_CUR_BAD] += 1
        if U[U_STATE] != FAULTED:
            over = acc.current_over(m, lim, tol, U[U_CUR_BAD])
            if over != 0 or U[U_CUR_BAD] >= D[D_CUR_LIM]:
                F[F_M], F[F_M + 1], F[F_M + 2], F[F_M + 3] = m
                F[F_C], F[F_C + 1], F[F_C + 2], F[F_C + 3] = c0, c1, c2, c3
                a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_CURRENT, over)
    else:
        U[U_CUR_BAD] = 0
    if faults != 0 and U[U_STATE] != FAULTED:
        a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_AMP, faults)
    f0, f1 = force
    if acc.force_over(f0, f1, D[D_FORCE_MAX2]) and U[U_STATE] != FAULTED:  # running/stopping
        F[F_FORCE], F[F_FORCE + 1] = f0, f1
        a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_FORCE, 0)
    b0, b1, b2, b3 = theta_b
    r, _v = cyc.step_flat(Pc, W, Sh, E, X, True, t_s, b0, b1, b2, b3, f0, f1)
    if r[0] == 4:  # not finite: no row, the run ends at once
        if U[U_STATE] != FAULTED:
            a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_NONFINITE, 0)
        U[U_DONE] = 2
        return a, 0
    status = r[0]
    cur = r[6]
    st = U[U_STATE]
    if st == RUNNING:
        t0, t1, t2, t3 = r[5][0]
        if status != 0:
            F[F_P], F[F_P + 1] = r[1]
            F[F_THETA], F[F_THETA + 1], F[F_THETA + 2], F[F_THETA + 3] = r[7]
            F[F_ERR] = r[10]
            a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_CYCLE, status)
        elif acc.command_ok(cur, lim, r[5][0]):
            F[0], F[1], F[2], F[3] = cur
            U[U_ENABLE] = 1
        else:
            F[F_CUR], F[F_CUR + 1], F[F_CUR + 2], F[F_CUR + 3] = cur
            F[F_TAU], F[F_TAU + 1], F[F_TAU + 2], F[F_TAU + 3] = t0, t1, t2, t3
            a = latch(P, S, inp, out, pc, a, c, D, U, F, FAULT_REFUSED, 0)
    elif st == STOPPING:
        F[0] = F[1] = F[2] = F[3] = 0.0
        U[U_ENABLE] = 1
        U[U_RELEASE] -= 1
        if U[U_RELEASE] <= 0:
            U[U_STATE] = IDLE
            U[U_DONE] = 1
            return a, 0
    elif st == FAULTED:
        F[0] = F[1] = F[2] = F[3] = 0.0
        U[U_ENABLE] = 0
        U[U_RELEASE] -= 1
        if U[U_RELEASE] <= 0:
            U[U_DONE] = 2
            return a, 0
    if st == RUNNING and status == 0:
        if math.isnan(F[F_T0]):
            F[F_T0] = t_s
        dt = t_s - F[F_T0] - F[F_T]
        F[F_T] = t_s - F[F_T0]
        d = r[5]
        acc.account(U[U_RUN:U_RUN + acc.N_N], F[F_RUN:F_RUN + acc.N_A], M, F[F_T], dt, d[7],
                    d[3], d[6], d[4], r[4], r[2], force, cur, r[1], D[D_WALL] != 0.0,
                    (D[D_WALL_P], D[D_WALL_P + 1]), (D[D_WALL_N], D[D_WALL_N + 1]),
                    D[D_EPS_V], D[D_EPS_F])
        if F[F_T] >= D[D_DURATION] and U[U_STATE] == RUNNING:
            U[U_STATE] = STOPPING
            U[U_RELEASE] = int(D[D_RELEASE])
            F[0] = F[1] = F[2] = F[3] = 0.0
            U[U_ENABLE] = 1
    _row(L, n, U[U_CYCLE], t_s, U[U_STATE], theta_b, force, (X[8], X[9], X[10], X[11]), r,
         (F[0], F[1], F[2], F[3]))
    return a, 1


@kernel
def prelude(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, Xs, D, U, F, idle_cycles):
    """The loop's idle cycles before the start (the first command is valid: one period of
    plant steps; a repeated heartbeat holds the plant), each with its cycle (``Xs``: a
    scratch estimator state, the start resets it). Returns (the amplifier's state, the last
    cycle's status, the last frame's fault bits): what the start's arm check reads (the
    refused cycle's position, angles and closure error in ``F``). The driver then starts the
    run (``U[U_STATE]`` RUNNING)."""
    status = 0
    faults = 0
    for _ in range(idle_cycles):
        a, theta_b, force, _st, faults, _counter, t_s, _m = exchange(
            P, S, inp, out, pc, sv, a, c, D, U, F)
        U[U_CYCLE] += 1
        b0, b1, b2, b3 = theta_b
        r, _v = cyc.step_flat(Pc, W, Sh, E, Xs, True, t_s, b0, b1, b2, b3, force[0],
                              force[1])
        status = r[0]
        if status == 1 or status == 2:
            F[F_P], F[F_P + 1] = r[1]
            F[F_THETA], F[F_THETA + 1], F[F_THETA + 2], F[F_THETA + 3] = r[7]
            F[F_ERR] = r[10]
    return a, status, faults


@kernel
def run_block(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X, D, U, F, M, L, nmax):
    """Cycles of :func:`step` until ``nmax`` rows are in ``L`` or the run ends
    (``U[U_DONE]``) or a value is not computed (``U[U_ERROR]``): (amplifier state, rows)."""
    n = 0
    while n < nmax and U[U_DONE] == 0 and U[U_ERROR] == 0:
        a, k = step(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X, D, U, F, M, L, n)
        n += k
    return a, n


def warm_up() -> None:
    """Compile :func:`prelude` and :func:`run_block` on the driver's types (a wall scene, a
    hand of one hold piece, three cycles)."""
    est = link("brakebench.control.kernels.estimator", globals())
    P = np.zeros(plant.N_PARAMS)
    P[:5] = (0.3, 0.2, 0.124, 0.291, 0.3)
    P[5:9] = 1.0
    P[9:14] = 0.05
    P[22:30] = 1.0
    S = np.zeros(plant.N_STATE)
    S[1], S[2], S[5], S[6], S[7] = 1.2, 0.3, 1.0, 1.0, -1.0
    inp, out = np.zeros(plant.N_INPUT), np.zeros(plant.N_OUT)
    pc = np.zeros((1, plant.N_PIECE))
    pc[0, 2] = 3.0
    sv = np.zeros(plant.N_SENSE)
    a = amplifier.IDLE
    c = (3.0, 3.0, 3.0, 3.0, False, 0.05, False, False)
    Pc = np.zeros(cyc.N_CONFIG)
    Pc[:5] = (0.3, 0.2, 0.124, 0.291, 0.3)
    Pc[5:9] = 1.0
    Pc[9], Pc[18:26] = 1.0, 1.0
    W = np.array([[0.3, 0.0, -1.0, 0.0, 1e4, 0.0]])
    Sh, E = np.zeros((0, 9)), np.zeros((0, 7))
    X = np.array(est.start(True, 150.0))
    D = np.zeros(N_D)
    D[D_CMD_SCALE:D_CMD_SCALE + 8] = 1e-3
    D[D_CMAX:D_CMAX + 4] = 2.0
    D[D_CPR], D[D_ENC_SCALE] = 20000.0, 2 * math.pi / 20000.0
    D[D_ENC_SIGN:D_ENC_SIGN + 4] = 1.0
    D[D_FORCE_SCALE:D_FORCE_SCALE + 2] = 1.0
    D[D_TOL], D[D_CUR_LIM], D[D_FORCE_MAX2], D[D_DURATION] = 0.25, 30.0, math.inf, 0.002
    D[D_NSUB], D[D_DT], D[D_RELEASE] = 1.0, 1e-3, 5.0
    D[D_LIM:D_LIM + 4] = 2.0
    U, F = np.zeros(N_U, dtype=np.int64), np.zeros(N_F)
    F[F_T0] = math.nan
    M = np.zeros((0, 2))
    L = np.zeros((4, N_COLUMNS))
    a, _, _ = prelude(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X.copy(), D, U, F, 1)
    U[U_STATE] = RUNNING
    run_block(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X, D, U, F, M, L, 4)
