"""One control cycle, written once (a kernel module, :mod:`brakebench.jit`).

    θB → Φ (Eqs. 10–11) → P, W (Eq. 15) → v = J θ̇_a → F_d (scene) → τ (controller)
       → currents (|τ|/K_t, clamped to the profile's limits)

:mod:`brakebench.control.cycle` is its entry: it packs a configuration and a scene once and
turns the tuple :func:`cycle` returns into a ``CycleResult``; the ``python`` engine runs this
module interpreted, ``compiled`` runs it through numba (:func:`cycle_flat`, :func:`step_flat`
take float64 arrays: what a compiled call unboxes cheaply).

``C``, a cycle's configuration (:func:`brakebench.control.cycle.pack_config`): (l_m (5),
k (4), closure tolerance, τ_max (4), stick speed, hand torque eps, hand force eps, handle speed
eps, K_t (4), current max (4), controller code (:data:`.control.CONTROLLER_CODES`)).
``W``, ``S``, ``E``: the scene (:mod:`.scene`).

:func:`cycle` returns (status, P, v, F_d, penetration, decision tuple, currents, Φ, W row x,
W row y, loop-closure error); status 0 ok, 1 loop-closure error, 2 singular pose, 3
non-finite data (the fields after the status are then placeholders, but for P and Φ where
known).
"""

from __future__ import annotations

import math

from brakebench import jit
from brakebench.jit import kernel

kin = jit.link("brakebench.control.kernels.kin", globals())
scene = jit.link("brakebench.control.kernels.scene", globals())
ctl = jit.link("brakebench.control.kernels.control", globals())
est = jit.link("brakebench.control.kernels.estimator", globals())
# the callees as globals of their own (a module attribute costs a lookup a call interpreted)
joint_angles, joint_trig, handle = kin.joint_angles, kin.joint_trig, kin.handle
closure_error, force_map, handle_velocity = kin.closure_error, kin.force_map, kin.handle_velocity
scene_force, control, estimate = scene.scene_force, ctl.control, est.estimate

OK, CLOSURE, SINGULAR, NONFINITE = 0, 1, 2, 3
N_CONFIG = 27  #: floats of the packed configuration array of :func:`cycle_flat`
NAN2 = (math.nan, math.nan)
NAN4 = (math.nan, math.nan, math.nan, math.nan)
ZERO2 = (0.0, 0.0)
ZERO4 = (0.0, 0.0, 0.0, 0.0)
NO_DECISION = (ZERO4, 0.0, 0.0, math.nan, 0, (False, False, False, False), False, 0, (0, 0, 0, 0))


@kernel
def sensor_finite(theta_b, force_n):
    """All four brake angles and both force components finite (x·0 is 0 for a finite x and
    NaN for ±inf or NaN)."""
    b0, b1, b2, b3 = theta_b
    f0, f1 = force_n
    return (b0 * 0.0 + b1 * 0.0 + b2 * 0.0 + b3 * 0.0 + f0 * 0.0 + f1 * 0.0) == 0.0


@kernel
def finite(theta_b, omega_b, force_n):
    """The sensor data and the velocity estimate all finite."""
    w0, w1, w2, w3 = omega_b
    return sensor_finite(theta_b, force_n) and (w0 * 0.0 + w1 * 0.0 + w2 * 0.0
                                                + w3 * 0.0) == 0.0


@kernel
def currents(tau, kt, imax):
    """|τ_i| / K_t,i clamped to the current limit, brake by brake."""
    k0, k1, k2, k3 = kt
    m0, m1, m2, m3 = imax
    c0, c1, c2, c3 = abs(tau[0]) / k0, abs(tau[1]) / k1, abs(tau[2]) / k2, abs(tau[3]) / k3
    return (c0 if c0 < m0 else m0, c1 if c1 < m1 else m1, c2 if c2 < m2 else m2,
            c3 if c3 < m3 else m3)


@kernel
def pose(l_m, k, closure_tol, theta_b, omega_b):
    """(status, P, Φ, W row x, W row y, v, loop-closure error) of one sample: the joint
    angles, the handle, the loop-closure check, the force map and the handle velocity
    (status 1: the encoders disagree by more than ``closure_tol``; 2: a singular pose)."""
    theta = joint_angles(k, theta_b)
    trig = joint_trig(theta)  # computed once: pose, closure check and force map share it
    p = handle(l_m, trig)
    err = closure_error(l_m, trig)
    if err > closure_tol:
        return CLOSURE, p, theta, NAN4, NAN4, ZERO2, err
    wx, wy, jt, D, singular = force_map(l_m, k, trig)
    if singular:
        return SINGULAR, p, theta, NAN4, NAN4, ZERO2, err
    v = handle_velocity(jt, D, k[0] * omega_b[0], k[1] * omega_b[1])
    return OK, p, theta, wx, wy, v, err


@kernel
def cycle(C, W, S, E, theta_b, omega_b, force_n):
    """One cycle of a memoryless controller on a scene of walls, circles and polygons."""
    l_m, k, closure_tol, tau_max, eps_w, eps_t, eps_f, eps_v, kt, imax, code = C
    if not finite(theta_b, omega_b, force_n):
        return (NONFINITE, NAN2, NAN2, ZERO2, 0.0, NO_DECISION, ZERO4, NAN4, NAN4, NAN4,
                math.nan)
    status, p, theta, wx, wy, v, err = pose(l_m, k, closure_tol, theta_b, omega_b)
    if status != OK:
        return status, p, ZERO2, ZERO2, 0.0, NO_DECISION, ZERO4, theta, wx, wy, err
    fdx, fdy, pen, _contact = scene_force(W, S, E, p[0], p[1], v[0], v[1])
    fd = (fdx, fdy)
    dec = control(code, wx, wy, omega_b, fd, force_n, v, tau_max, eps_w, eps_t, eps_f,
                      eps_v)
    return OK, p, v, fd, pen, dec, currents(dec[0], kt, imax), theta, wx, wy, err


# ------------------------------------------------------- the compiled engine's entry points

@kernel
def config_of(P):
    """``C`` from its packed array (:data:`N_CONFIG` floats, in the order of ``C``)."""
    return ((P[0], P[1], P[2], P[3], P[4]), (P[5], P[6], P[7], P[8]), P[9],
            (P[10], P[11], P[12], P[13]), P[14], P[15], P[16], P[17],
            (P[18], P[19], P[20], P[21]), (P[22], P[23], P[24], P[25]), int(P[26]))


@kernel
def cycle_flat(P, W, S, E, b0, b1, b2, b3, w0, w1, w2, w3, fx, fy):
    """:func:`cycle` on the packed configuration and plain floats."""
    return cycle(config_of(P), W, S, E, (b0, b1, b2, b3), (w0, w1, w2, w3), (fx, fy))


@kernel
def step_flat(P, W, S, E, X, update, t_s, b0, b1, b2, b3, fx, fy):
    """The sensor check, the velocity estimate (when ``update``: the sample is new; ``X``: the
    estimator's state as an array, updated in place) and :func:`cycle` in one call. Returns
    (the tuple of :func:`cycle`, the velocities after the estimate); status 4 (nothing else
    valid, the estimator untouched) when an angle or a force is not finite."""
    theta_b = (b0, b1, b2, b3)
    if not sensor_finite(theta_b, (fx, fy)):
        r = (4, NAN2, NAN2, ZERO2, 0.0, NO_DECISION, ZERO4, NAN4, NAN4, NAN4, math.nan)
        return r, ZERO4
    if update:
        Xt = (X[0], X[1], X[2], X[3], X[4], X[5], X[6], X[7], X[8], X[9], X[10], X[11], X[12],
              X[13])
        Xt, _updated = estimate(Xt, t_s, theta_b)
        for i in range(14):
            X[i] = Xt[i]
    v = (X[8], X[9], X[10], X[11])
    return cycle(config_of(P), W, S, E, theta_b, v, (fx, fy)), v


def warm_up() -> None:
    """Compile the compiled engine's entry points on the arrays it passes."""
    import numpy as np

    P = np.zeros(N_CONFIG)
    P[:5] = (0.3, 0.2, 0.124, 0.291, 0.3)
    P[5:9] = 1.0
    P[9], P[18:26] = 1.0, 1.0
    W = np.array([[0.3, 0.0, -1.0, 0.0, 1e4, 0.0]])
    S, E = np.zeros((0, 9)), np.zeros((0, 7))
    for code in (0.0, 1.0, 2.0):
        P[26] = code
        cycle_flat(P, W, S, E, 1.0, 2.0, 0.5, -0.5, 0.1, -0.1, 0.0, 0.0, 1.0, 0.0)
    X = np.array(est.start(True, 150.0))
    step_flat(P, W, S, E, X, True, 0.0, 1.0, 2.0, 0.5, -0.5, 1.0, 0.0)
