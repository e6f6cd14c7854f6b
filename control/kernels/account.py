"""A running cycle's book-keeping and the loop's per-cycle safety predicates (a kernel module,
:mod:`brakebench.jit`).

Written once, for both callers: the loop (:func:`brakebench.control.loopstate.account`,
:class:`brakebench.control.loop.ControlLoop`) calls them interpreted, on Python floats,
tuples and lists; the fused lockstep cycle (:mod:`brakebench.runtime.kernels.lockstep`)
compiled, on its arrays. The predicates return codes; the loop's functions word the fault
reasons (:mod:`brakebench.control.loop.supervision`).

The run's figures live in two mutable sequences (lists in the loop, views of the fused
cycle's state arrays there), indexed by ``N_*`` (integers) and ``A_*`` (floats).
"""

from __future__ import annotations

import math

from brakebench.jit import kernel, link

ctl = link("brakebench.control.kernels.control", globals())
hypot = ctl.hypot  #: CPython's math.hypot in both engines

#: a jam: the handle at rest (below 10 handle_speed_eps) while the hand pushes it at least this
#: hard [N] and every brake current is commanded zero, so that nothing the controller does
#: holds it: a mechanical stop (the reach boundary, the parallel singularity) or a jammed
#: mechanism. Counted once it has lasted JAM_MIN_S [s]: a released brake's torque takes a few
#: milliseconds to go, and the handle a few to start.
JAM_FORCE_N = 1.0
JAM_MIN_S = 0.05

# N: the run's integer figures
N_CYCLES = 0  # running cycles accounted
N_STOP_HITS = 1  # jams
N_SEEN = 2  # the reference forces used (bit j: fme.LABELS[j])
N_N = 3
# A: the run's float figures
A_MAX_GAMMA = 0
A_STUCK = 1
A_STUCK_MOVING = 2
A_JAMMED = 3
A_JAMMED_MOVING = 4
A_JAM_RUN = 5  # the jam condition's current stretch [s]
A_JAM_RUN_MOVING = 6  # ... of it while the hand script moves
A_MAX_PEN = 7
A_DIST = 8  # distance along the first wall
A_LAST_POS = 9  # the last position along it (valid when A_HAS_LAST is 1.0)
A_HAS_LAST = 10
N_A = 11


@kernel
def moving(M, t):
    """The hand script moves its target at run time ``t``: ``t0 < t <= t1`` for one of its
    motion intervals ``M`` (rows (t0, t1))."""
    for iv in M:
        if iv[0] < t <= iv[1]:
            return True
    return False


@kernel
def account(N, A, M, t, dt, mode, gamma, pfc, active, pen, v, force, cur, p, wall, wp, wn,
            eps_v, eps_f):
    """Add one running cycle to the run's figures ``N``, ``A``: its time ``t`` and step
    ``dt``, the decision's mode code (control/kernels/control.py's, loopstate.MODE_CODES),
    γ, pfc and active bits, the deepest penetration, the handle's velocity ``v``, the hand
    force, the commanded currents ``cur``, the handle position ``p``; ``wall`` true: the
    distance along the wall at ``wp`` with normal ``wn``;
    ``eps_v``, ``eps_f``: ControlParams' handle-speed and hand-force thresholds."""
    N[N_CYCLES] += 1
    if mode != ctl.FREE and mode != ctl.ACTIVE and not math.isnan(gamma):
        if gamma > A[A_MAX_GAMMA]:
            A[A_MAX_GAMMA] = gamma
    if pen > A[A_MAX_PEN]:
        A[A_MAX_PEN] = pen
    speed = hypot(v[0], v[1])
    push = hypot(force[0], force[1])
    if pfc and speed < 10 * eps_v and push >= eps_f:
        A[A_STUCK] += dt  # held in a pseudo friction cone against the hand's push
        if moving(M, t):  # ... while the hand tries to move it (not in a hold)
            A[A_STUCK_MOVING] += dt
    if (speed < 10 * eps_v and push >= JAM_FORCE_N
            and cur[0] == 0.0 and cur[1] == 0.0 and cur[2] == 0.0 and cur[3] == 0.0):
        mv = dt if moving(M, t) else 0.0
        if A[A_JAM_RUN] >= JAM_MIN_S:
            A[A_JAMMED] += dt
            A[A_JAMMED_MOVING] += mv
        elif A[A_JAM_RUN] + dt >= JAM_MIN_S:  # a jam now: its whole stretch counts
            N[N_STOP_HITS] += 1
            A[A_JAMMED] += A[A_JAM_RUN] + dt
            A[A_JAMMED_MOVING] += A[A_JAM_RUN_MOVING] + mv
        A[A_JAM_RUN] += dt
        A[A_JAM_RUN_MOVING] += mv
    elif A[A_JAM_RUN] != 0.0:
        A[A_JAM_RUN] = 0.0
        A[A_JAM_RUN_MOVING] = 0.0
    N[N_SEEN] |= active
    if wall:
        pos = (p[0] - wp[0]) * -wn[1] + (p[1] - wp[1]) * wn[0]
        if pen > -2e-3:  # on or near the wall surface
            if A[A_HAS_LAST] != 0.0:
                A[A_DIST] += abs(pos - A[A_LAST_POS])
            A[A_LAST_POS] = pos
            A[A_HAS_LAST] = 1.0
        else:
            A[A_HAS_LAST] = 0.0


@kernel
def current_disagrees(m, c, tol):
    """A measured current ``m`` differs from the command ``c`` by more than ``tol``."""
    return (abs(m[0] - c[0]) > tol or abs(m[1] - c[1]) > tol or abs(m[2] - c[2]) > tol
            or abs(m[3] - c[3]) > tol)


@kernel
def current_over(m, lim, tol, bad):
    """The first brake (1..4) whose measured current is above its limit by more than ``tol``
    with ``bad`` (≥ 2) disagreeing cycles in a row, else 0."""
    if bad >= 2:
        for j in range(4):
            if m[j] > lim[j] + tol:
                return j + 1
    return 0


@kernel
def current_worst(m, c):
    """The brake (0..3) whose measured current differs most from its command (the first)."""
    j = 0
    worst = abs(m[0] - c[0])
    for k in range(1, 4):
        d = abs(m[k] - c[k])
        if d > worst:
            worst = d
            j = k
    return j


@kernel
def force_over(f0, f1, max2):
    """The handle force (f0, f1) is above the limit whose square is ``max2`` [N²]."""
    return f0 * f0 + f1 * f1 > max2


@kernel
def command_ok(c, lim, tau):
    """A computed current command may be sent: each current within [0, its limit] (NaN,
    ±inf and any current past the limit fail) and every torque finite."""
    return (0.0 <= c[0] <= lim[0] and 0.0 <= c[1] <= lim[1] and 0.0 <= c[2] <= lim[2]
            and 0.0 <= c[3] <= lim[3]
            and tau[0] * 0.0 + tau[1] * 0.0 + tau[2] * 0.0 + tau[3] * 0.0 == 0.0)


def warm_up() -> None:
    """Compile the entry points on the fused cycle's types."""
    import numpy as np

    N, A, M = np.zeros(N_N, dtype=np.int64), np.zeros(N_A), np.zeros((1, 2))
    t4 = (0.0, 0.0, 0.0, 0.0)
    account(N, A, M, 0.001, 0.001, 1, 0.1, True, 1, 0.0, (0.0, 0.0), (1.0, 0.0), t4,
            (0.1, 0.1), True, (0.0, 0.0), (1.0, 0.0), 1e-3, 0.1)
    current_disagrees(t4, t4, 0.25)
    current_over(t4, t4, 0.25, 2)
    current_worst(t4, t4)
    force_over(1.0, 0.0, 4.0)
    command_ok(t4, t4, t4)
