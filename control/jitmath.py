"""The kernels of the compiled control cycle (:mod:`brakebench.control.jitcycle`), in numba.

The formulas of :mod:`.fastmath`, :mod:`.scene` and :mod:`.shapes` (walls, circles,
polygons), :mod:`.passive`, :mod:`.approximation`, :mod:`.coercive` and ``cycle._currents``, in
the same order, on float64 arrays. All of them live in this one file: numba's on-disk cache
is keyed to the file of the function it compiled, and would not see a change to a callee in
another module.

Array layouts (float64):

* ``P`` (:data:`N_PARAMS`): l1..l5, k1..k4, closure tolerance, τ_max 1..4, stick speed, hand
  torque eps, hand force eps, handle speed eps, K_t 1..4, current max 1..4, controller code
  (0 passive, 1 approximation, 2 coercive), SINGULAR_RTOL;
* ``W`` (n, 6): per wall point x, y, normal x, y, stiffness, damping;
* ``S`` (m, 9): per shape kind (1 circle, 2 polygon), obstacle (1: ``outside``, 0:
  ``inside``), stiffness, damping, then for a circle centre x, y, radius; for a polygon its
  first row in ``E``, its edge count, bounding centre x, y, radius;
* ``E`` (edges, 7): ``Polygon.edges`` rows (ax, ay, ex, ey, nx, ny, len²);
* ``inp`` (10) of :func:`cycle_into`: θB 1..4, θ̇B 1..4, F_h x, y;
* ``out`` (:data:`N_OUT`) of :func:`cycle_into`: see the ``O_*`` indices; :func:`cycle` returns
  it as a tuple;
* ``X`` (:data:`N_EST`): the velocity estimator's state, see the ``X_*`` indices; :func:`step`
  updates it in place.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency, but the Python path must run without it
    import numba
except ImportError:  # pragma: no cover - exercised on hosts without numba
    numba = None

N_PARAMS = 28
N_OUT = 43
N_BUF = 72  #: scratch of cycle_into: W rows (8), then the controller's arrays (64)
# out: status (0 ok, 1 closure error, 2 singular, 3 non-finite), then the fields below
O_P, O_V, O_FD, O_PEN, O_TAU, O_DISP, O_GAMMA, O_ACTIVE = 1, 3, 5, 7, 8, 12, 14, 15
O_SLIP, O_PFC, O_MODE, O_SIGNS, O_CUR, O_THETA, O_WX, O_WY, O_ERR = (
    16, 20, 21, 22, 26, 30, 34, 38, 42)

TWO_PI = 2.0 * math.pi


def available() -> bool:
    return numba is not None


def _njit(fn):
    if numba is None:
        return fn
    # The GIL stays held: released for a call of microseconds it would let another thread
    # take it mid-cycle, and taking it back can wait out that thread's switch interval (5 ms).
    return numba.njit(cache=True, error_model="numpy")(fn)


@_njit
def _pinv_apply(wx, wy, fx, fy, tau):
    """passive.pinv_apply into ``tau``."""
    x0, x1, x2, x3 = wx[0], wx[1], wx[2], wx[3]
    y0, y1, y2, y3 = wy[0], wy[1], wy[2], wy[3]
    sxx = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3
    syy = y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3
    sxy = x0 * y0 + x1 * y1 + x2 * y2 + x3 * y3
    det = sxx * syy - sxy * sxy
    if not det > 1e-300 or not math.isfinite(det):
        for i in range(4):
            tau[i] = 0.0
        return
    ux = (syy * fx - sxy * fy) / det
    uy = (-sxy * fx + sxx * fy) / det
    tau[0] = x0 * ux + y0 * uy
    tau[1] = x1 * ux + y1 * uy
    tau[2] = x2 * ux + y2 * uy
    tau[3] = x3 * ux + y3 * uy


@_njit
def _allowed_signs(omega, tau_h, eps_w, eps_t, signs, slip):
    """passive.allowed_signs into ``signs`` (-1, 0, 1) and ``slip`` (0/1), both float arrays."""
    for i in range(4):
        w = omega[i]
        if w > eps_w:
            slip[i] = 1
            signs[i] = -1
        elif w < -eps_w:
            slip[i] = 1
            signs[i] = 1
        else:
            slip[i] = 0
            t = tau_h[i]
            signs[i] = -1 if t > eps_t else (1 if t < -eps_t else 0)


@_njit
def _saturate(tau, m):
    """passive.saturate in place."""
    f = 1.0
    for i in range(4):
        t = tau[i]
        a = t if t >= 0.0 else -t
        if a > m[i] and m[i] < f * a:
            f = m[i] / a
    if f < 1.0:
        for i in range(4):
            tau[i] = tau[i] * f


@_njit
def _angle_between(ax, ay, bx, by):
    na, nb = math.hypot(ax, ay), math.hypot(bx, by)
    if na == 0.0 or nb == 0.0:
        return math.nan
    ax, ay, bx, by = ax / na, ay / na, bx / nb, by / nb
    return math.atan2(abs(ax * by - ay * bx), ax * bx + ay * by)


@_njit
def _pfc(wx, wy, fdx, fdy, fhx, fhy, eps_f, w_dir, rs):
    """passive.in_pseudo_friction_cone (``rs``: room for the eight reference directions)."""
    if math.hypot(fhx, fhy) < eps_f or (fdx == 0.0 and fdy == 0.0):
        return False
    ad = math.atan2(fdy, fdx)
    pi = math.pi
    for i in range(4):
        if wx[i] == 0.0 and wy[i] == 0.0:
            return False
    for i in range(4):
        rs[2 * i] = w_dir[i]
        rs[2 * i + 1] = w_dir[i] + pi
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


@_njit
def _available(wx, wy, signs, w_dir, av):
    """approximation.available_forces into the rows of ``av`` (angle, brake, sign, |W_i|),
    sorted as Python sorts the tuples; returns the number of rows."""
    n = 0
    for i in range(4):
        nn = math.hypot(wx[i], wy[i])
        if not nn > 0.0:
            continue
        a = w_dir[i]
        s = signs[i]
        if s >= 0:
            av[n, 0], av[n, 1], av[n, 2], av[n, 3] = a % TWO_PI, i, 1.0, nn
            n += 1
        if s <= 0:
            av[n, 0], av[n, 1], av[n, 2], av[n, 3] = (a + math.pi) % TWO_PI, i, -1.0, nn
            n += 1
    # insertion sort on (angle, brake, sign): the tuple order of Python's sort
    for j in range(1, n):
        k = j
        while k > 0 and (av[k, 0] < av[k - 1, 0] or (av[k, 0] == av[k - 1, 0] and (
                av[k, 1] < av[k - 1, 1] or (av[k, 1] == av[k - 1, 1]
                                            and av[k, 2] < av[k - 1, 2])))):
            for c in range(4):
                av[k, c], av[k - 1, c] = av[k - 1, c], av[k, c]
            k -= 1
    return n


@_njit
def _approximate(fdx, fdy, av, n, tau):
    """approximation.approximate into ``tau`` (zeroed here); returns the mode code
    (1 exact, 2 approx)."""
    for i in range(4):
        tau[i] = 0.0
    if n == 0:
        return 2
    ad = math.atan2(fdy, fdx) % TWO_PI
    fmag = math.hypot(fdx, fdy)
    if n == 1:
        gap_i, gap = 0, TWO_PI
    else:
        gap_i, gap = 0, av[1, 0] - av[0, 0]
        for j in range(1, n - 1):
            g = av[j + 1, 0] - av[j, 0]
            if g > gap:
                gap_i, gap = j, g
        g = (av[0, 0] - av[n - 1, 0]) % TWO_PI
        if g > gap:
            gap_i, gap = n - 1, g
        if gap == 0.0:
            gap = TWO_PI
    lo = gap_i
    hi = (gap_i + 1) % n
    in_gap = gap >= math.pi - 1e-12 and 0.0 < (ad - av[lo, 0]) % TWO_PI < gap
    if not in_gap:
        a = b = 0
        for j in range(n):
            a, b = j, (j + 1) % n
            span = (av[b, 0] - av[a, 0]) % TWO_PI
            if span == 0.0:
                span = TWO_PI
            if (ad - av[a, 0]) % TWO_PI < span:
                break
        ax, ay = math.cos(av[a, 0]), math.sin(av[a, 0])
        bx, by = math.cos(av[b, 0]), math.sin(av[b, 0])
        det = ax * by - ay * bx
        if ad == av[a, 0] or abs(det) < 1e-12:
            c = math.cos(ad - av[a, 0])
            tau[int(av[a, 1])] += av[a, 2] * fmag * (c if c > 0.0 else 0.0) / av[a, 3]
            return 1
        alpha = (fdx * by - fdy * bx) / det
        beta = (ax * fdy - ay * fdx) / det
        tau[int(av[a, 1])] += av[a, 2] * (0.0 if 0.0 > alpha else alpha) / av[a, 3]
        tau[int(av[b, 1])] += av[b, 2] * (0.0 if 0.0 > beta else beta) / av[b, 3]
        return 1
    r = lo if (ad - av[lo, 0]) % TWO_PI <= (av[hi, 0] - ad) % TWO_PI else hi
    proj = fmag * math.cos(ad - av[r, 0])
    if proj > 0.0:
        tau[int(av[r, 1])] += av[r, 2] * proj / av[r, 3]
    return 2


@_njit
def _coercive_choice(fdx, fdy, fhx, fhy, av, n):
    """coercive.coercive_choice: the row of ``av`` chosen and its γ (-1 if none)."""
    ah = math.atan2(fhy, fhx)
    phi_d = (math.atan2(fdy, fdx) - ah) % TWO_PI
    pi = math.pi
    best = -1
    best_g = pi / 2
    for j in range(n):
        phi_r = (av[j, 0] - ah) % TWO_PI
        if phi_r > phi_d if phi_r <= pi else phi_r < phi_d:
            g = phi_r - phi_d if phi_r > phi_d else phi_d - phi_r
            if g < best_g:
                best, best_g = j, g
    return best, best_g


@_njit
def _control(P, wx, wy, omega, fdx, fdy, fhx, fhy, vx, vy, out, buf):
    """The controller named by P[26] (passive.passive_control, approximation_control,
    coercive_control) into ``out``; ``buf``: zeroed scratch (see :func:`cycle`)."""
    tau_h, signs, slip, tau = buf[0:4], buf[4:8], buf[8:12], buf[12:16]
    w_dir, tau_d, rs = buf[16:20], buf[20:24], buf[24:32]
    av = buf[32:64].reshape((8, 4))
    _pinv_apply(wx, wy, fhx, fhy, tau_h)
    _allowed_signs(omega, tau_h, P[14], P[15], signs, slip)
    for i in range(4):
        out[O_SLIP + i] = slip[i]
        out[O_SIGNS + i] = signs[i]
    ctl = P[26]
    if fdx == 0.0 and fdy == 0.0:
        mode, pfc, gamma = 0, False, math.nan
        dx = dy = 0.0
    else:
        for i in range(4):
            w_dir[i] = math.atan2(wy[i], wx[i])
        pfc = _pfc(wx, wy, fdx, fdy, fhx, fhy, P[16], w_dir, rs)
        if ctl == 0.0:  # passive
            _pinv_apply(wx, wy, fdx, fdy, tau_d)
            for i in range(4):
                t, s = tau_d[i], signs[i]
                sg = (1.0 if t > 0.0 else 0.0) - (1.0 if t < 0.0 else 0.0)
                tau[i] = t if (s == 0 or sg == s) else 0.0
            mode = 5
        elif ctl == 1.0 and math.hypot(vx, vy) > P[17] and fdx * vx + fdy * vy > 0.0:
            mode = 3  # the active region: nothing displayed
        else:
            n = _available(wx, wy, signs, w_dir, av)
            j = -1
            g = 0.0
            if ctl == 2.0 and math.hypot(fhx, fhy) >= P[16]:
                j, g = _coercive_choice(fdx, fdy, fhx, fhy, av, n)
            if j < 0:
                mode = _approximate(fdx, fdy, av, n, tau)
            else:
                i = int(av[j, 1])
                nn = math.hypot(wx[i], wy[i])
                tau[i] = av[j, 2] * math.hypot(fdx, fdy) * math.cos(g) / nn
                mode = 4
        if mode == 3:
            dx = dy = 0.0
            gamma = math.nan
        else:
            _saturate(tau, P[10:14])
            dx = wx[0] * tau[0] + wx[1] * tau[1] + wx[2] * tau[2] + wx[3] * tau[3]
            dy = wy[0] * tau[0] + wy[1] * tau[1] + wy[2] * tau[2] + wy[3] * tau[3]
            gamma = 0.0 if mode == 1 else _angle_between(fdx, fdy, dx, dy)
    active = 0
    for i in range(4):
        out[O_TAU + i] = tau[i]
        t = tau[i]
        active |= (1 << (2 * i) if t > 0.0 else 2 << (2 * i) if t < 0.0 else 0)
    out[O_DISP], out[O_DISP + 1], out[O_GAMMA] = dx, dy, gamma
    out[O_ACTIVE] = active
    out[O_PFC] = 1.0 if pfc else 0.0
    out[O_MODE] = mode
    for i in range(4):  # cycle._currents
        c = abs(tau[i]) / P[18 + i]
        out[O_CUR + i] = c if c < P[22 + i] else P[22 + i]


@_njit
def _damped(k_pen, c, vx, vy, nx, ny):
    """shapes._damped."""
    if c == 0.0:
        return k_pen
    mag = k_pen - c * (vx * nx + vy * ny)
    return mag if mag > 0.0 else 0.0


@_njit
def _nearest_normal(E, e0, ne, x, y):
    """shapes._nearest_normal (outward)."""
    smax, bx, by = -math.inf, 1.0, 0.0
    for i in range(e0, e0 + ne):
        s = (x - E[i, 0]) * E[i, 4] + (y - E[i, 1]) * E[i, 5]
        if s > smax:
            smax, bx, by = s, E[i, 4], E[i, 5]
    return bx, by


@_njit
def _shape(S, E, j, x, y, vx, vy):
    """Circle.contact or Polygon.contact of row ``j`` of ``S``: (fx, fy, penetration)."""
    obstacle = S[j, 1] != 0.0
    k, c = S[j, 2], S[j, 3]
    if S[j, 0] == 1.0:  # circle
        dx, dy = x - S[j, 4], y - S[j, 5]
        d = math.sqrt(dx * dx + dy * dy)
        if d > 0.0:
            nx, ny = dx / d, dy / d
        else:
            nx, ny = 1.0, 0.0
        if obstacle:
            pen = S[j, 6] - d
        else:
            pen = d - S[j, 6]
            nx, ny = -nx, -ny
        if pen <= 0.0:
            return 0.0, 0.0, pen
        mag = _damped(k * pen, c, vx, vy, nx, ny)
        return mag * nx, mag * ny, pen
    e0, ne = int(S[j, 4]), int(S[j, 5])
    if obstacle:
        dx, dy = x - S[j, 6], y - S[j, 7]
        d = math.sqrt(dx * dx + dy * dy)
        if d > S[j, 8]:
            return 0.0, 0.0, S[j, 8] - d
    smax = -math.inf
    qx = qy = 0.0
    d2 = math.inf
    for i in range(e0, e0 + ne):
        ax, ay, ex, ey, nx, ny, l2 = E[i, 0], E[i, 1], E[i, 2], E[i, 3], E[i, 4], E[i, 5], E[i, 6]
        rx, ry = x - ax, y - ay
        s = rx * nx + ry * ny
        if s > smax:
            smax = s
        if s >= 0.0:
            t = (rx * ex + ry * ey) / l2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            px, py = ax + t * ex, ay + t * ey
            e2 = (x - px) * (x - px) + (y - py) * (y - py)
            if e2 < d2:
                qx, qy, d2 = px, py, e2
    if smax > 0.0:
        d = math.sqrt(d2)
        if d == 0.0:
            return 0.0, 0.0, 0.0
        nx, ny = (x - qx) / d, (y - qy) / d
        if obstacle:
            return 0.0, 0.0, -d
        mag = _damped(k * d, c, vx, vy, -nx, -ny)
        return -mag * nx, -mag * ny, d
    phi = -smax
    if not obstacle:
        return 0.0, 0.0, -phi
    if phi == 0.0:
        return 0.0, 0.0, 0.0
    wsum = ux = uy = 0.0
    for i in range(e0, e0 + ne):
        nx, ny = E[i, 4], E[i, 5]
        w = 2.0 + ((x - E[i, 0]) * nx + (y - E[i, 1]) * ny) / phi
        if w > 0.0:
            wsum += w
            ux += w * nx
            uy += w * ny
    ux /= wsum
    uy /= wsum
    un = math.sqrt(ux * ux + uy * uy)
    if un > 1e-12:
        nx, ny = ux / un, uy / un
    else:
        nx, ny = _nearest_normal(E, e0, ne, x, y)
    mag = _damped(k * phi, c, vx, vy, nx, ny)
    return mag * ux, mag * uy, phi


@_njit
def scene_force(W, S, E, px, py, vx, vy):
    """scene.desired_force_tuple over the walls, then the shapes: (fx, fy, deepest)."""
    fdx = fdy = 0.0
    deepest = -math.inf
    for j in range(W.shape[0]):
        nx, ny = W[j, 2], W[j, 3]
        pen = -((px - W[j, 0]) * nx + (py - W[j, 1]) * ny)
        if pen > deepest:
            deepest = pen
        if pen <= 0.0:
            continue
        mag = W[j, 4] * pen
        if W[j, 5] != 0.0:
            mag -= W[j, 5] * (vx * nx + vy * ny)
            if mag < 0.0:
                mag = 0.0
        fdx += mag * nx
        fdy += mag * ny
    for j in range(S.shape[0]):
        sfx, sfy, pen = _shape(S, E, j, px, py, vx, vy)
        if pen > deepest:
            deepest = pen
        if pen > 0.0:
            fdx += sfx
            fdy += sfy
    if deepest == -math.inf:
        deepest = 0.0
    return fdx, fdy, deepest


@_njit
def cycle_into(P, W, S, E, inp, out, buf):
    """One :func:`~brakebench.control.cycle.compute_cycle` into ``out`` (status in out[0]);
    ``buf``: zeroed scratch of :data:`N_BUF` floats."""
    if (inp[0] * 0.0 + inp[1] * 0.0 + inp[2] * 0.0 + inp[3] * 0.0 + inp[8] * 0.0
            + inp[9] * 0.0) != 0.0 or (inp[4] * 0.0 + inp[5] * 0.0 + inp[6] * 0.0
                                       + inp[7] * 0.0) != 0.0:
        out[0] = 3.0
        return
    l1, l2, l3, l4, l5 = P[0], P[1], P[2], P[3], P[4]
    k1, k2, k3, k4 = P[5], P[6], P[7], P[8]
    # fastmath.joint_angles_f, joint_trig, handle_f, closure_error_m
    t1 = k1 * inp[0]
    t2 = k2 * inp[1]
    t3 = k3 * (inp[2] - t1)
    t4 = k4 * (inp[3] - t2)
    out[O_THETA], out[O_THETA + 1], out[O_THETA + 2], out[O_THETA + 3] = t1, t2, t3, t4
    phi3, phi4 = t1 + t3, t2 + t4
    s1, c1, s2, c2 = math.sin(t1), math.cos(t1), math.sin(t2), math.cos(t2)
    s13, c13, s24, c24 = math.sin(phi3), math.cos(phi3), math.sin(phi4), math.cos(phi4)
    px, py = l1 * c1 + l5 * c13, l1 * s1 + l5 * s13
    out[O_P], out[O_P + 1] = px, py
    cx = l1 * c1 + l3 * c13 - l2 * c2 - l4 * c24
    cy = l1 * s1 + l3 * s13 - l2 * s2 - l4 * s24
    err = math.hypot(cx, cy)
    out[O_ERR] = err
    if err > P[9]:
        out[0] = 1.0
        return
    # fastmath.closure_terms, force_map_tuple
    D = l3 * l4 * (s13 * c24 - c13 * s24)
    r1x, r1y = l1 * s1 + l3 * s13, -(l1 * c1 + l3 * c13)
    r2x, r2y = -(l2 * s2 + l4 * s24), l2 * c2 + l4 * c24
    a31 = -l4 * (c24 * r1x + s24 * r1y)
    a32 = -l4 * (c24 * r2x + s24 * r2y)
    a41 = -l3 * (c13 * r1x + s13 * r1y)
    a42 = -l3 * (c13 * r2x + s13 * r2y)
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    a = D * (e1x + e13x) + e13x * a31
    c = D * (e1y + e13y) + e13y * a31
    b = e13x * a32
    d = e13y * a32
    det = a * d - b * c
    n0x, n1x, n2x, n3x = d * D, -c * D, d * a31 - c * a32, d * a41 - c * a42
    n0y, n1y, n2y, n3y = -b * D, a * D, -b * a31 + a * a32, -b * a41 + a * a42
    scale = math.hypot(a, c) * math.hypot(b, d)
    rtol = P[27]
    if abs(D) <= rtol * l3 * l4 or abs(det) <= rtol * (1e-300 if 1e-300 > scale else scale):
        out[0] = 2.0
        return
    inv = 1.0 / det
    wx, wy = buf[0:4], buf[4:8]
    wx[0], wx[1] = n0x / k1 * inv, n1x / k2 * inv
    wx[2], wx[3] = (n0x + n2x / k3) * inv, (n1x + n3x / k4) * inv
    wy[0], wy[1] = n0y / k1 * inv, n1y / k2 * inv
    wy[2], wy[3] = (n0y + n2y / k3) * inv, (n1y + n3y / k4) * inv
    for i in range(4):
        out[O_WX + i], out[O_WY + i] = wx[i], wy[i]
    # fastmath.handle_velocity_f
    dth1, dth2 = k1 * inp[4], k2 * inp[5]
    vx, vy = (a * dth1 + b * dth2) / D, (c * dth1 + d * dth2) / D
    out[O_V], out[O_V + 1] = vx, vy
    fdx, fdy, deepest = scene_force(W, S, E, px, py, vx, vy)
    out[O_FD], out[O_FD + 1], out[O_PEN] = fdx, fdy, deepest
    _control(P, wx, wy, inp[4:8], fdx, fdy, inp[8], inp[9], vx, vy, out, buf[8:])
    out[0] = 0.0


@_njit
def cycle(P, W, S, E, b0, b1, b2, b3, w0, w1, w2, w3, fx, fy):
    """:func:`cycle_into` on θB, θ̇B and F_h as floats, returning ``out`` as a tuple shaped
    like the fields of a :class:`CycleResult` (what numba boxes in C is what the caller no
    longer unpacks in Python): status, P, v, F_d, penetration, τ, F_disp x, y, γ, active,
    slip, pfc, mode code, signs, currents, Φ, W rows x, y, loop-closure error."""
    mem = np.zeros(N_OUT + 10 + N_BUF)  # one allocation: out, inp and the scratch are views
    o, inp = mem[:N_OUT], mem[N_OUT:N_OUT + 10]
    inp[0], inp[1], inp[2], inp[3] = b0, b1, b2, b3
    inp[4], inp[5], inp[6], inp[7] = w0, w1, w2, w3
    inp[8], inp[9] = fx, fy
    cycle_into(P, W, S, E, inp, o, mem[N_OUT + 10:])
    return _boxed(o)


@_njit
def _boxed(o):
    """``out`` of :func:`cycle_into` as the tuple :func:`cycle` returns."""
    return (int(o[0]), (o[1], o[2]), (o[3], o[4]), (o[5], o[6]), o[7],
            (o[8], o[9], o[10], o[11]), o[12], o[13], o[14], int(o[15]),
            (o[16] != 0.0, o[17] != 0.0, o[18] != 0.0, o[19] != 0.0), o[20] != 0.0, int(o[21]),
            (int(o[22]), int(o[23]), int(o[24]), int(o[25])), (o[26], o[27], o[28], o[29]),
            (o[30], o[31], o[32], o[33]), (o[34], o[35], o[36], o[37]),
            (o[38], o[39], o[40], o[41]), o[42])


# --------------------------------------------------------------------- velocity estimator
#: ``X`` (:data:`N_EST`) of :func:`estimate_into`, the state of
#: :class:`brakebench.control.estimator.VelocityEstimator` for ``diff`` and ``lowpass``:
#: kind (0 diff, 1 lowpass), ω_c = −2π f_c, samples seen (0, 1, 2: at least two), last t,
#: the last angles (4), the velocities (4), the Δt of α (NaN: none yet), α
N_EST = 14
X_KIND, X_WC, X_SEEN, X_T, X_A, X_V, X_ADT, X_ALPHA = 0, 1, 2, 3, 4, 8, 12, 13


@_njit
def estimate_into(X, t_s, b0, b1, b2, b3):
    """``VelocityEstimator.update`` for ``diff`` and ``lowpass`` on ``X``, in the same order
    of operations; False for a sample whose time did not advance (the state unchanged)."""
    seen = X[X_SEEN]
    if seen > 0.0 and not t_s > X[X_T]:
        return False
    t0 = X[X_T]
    y0, y1, y2, y3 = X[X_A], X[X_A + 1], X[X_A + 2], X[X_A + 3]
    X[X_T] = t_s
    X[X_A], X[X_A + 1], X[X_A + 2], X[X_A + 3] = b0, b1, b2, b3
    if seen == 0.0:
        X[X_SEEN] = 1.0
        return True
    X[X_SEEN] = 2.0
    dt = t_s - t0
    if X[X_KIND] == 1.0:
        if not dt == X[X_ADT]:  # NaN (no α yet) compares unequal, as None does in Python
            X[X_ALPHA] = 1.0 - math.exp(X[X_WC] * dt)
            X[X_ADT] = dt
        alpha = X[X_ALPHA]
        v0, v1, v2, v3 = X[X_V], X[X_V + 1], X[X_V + 2], X[X_V + 3]
        X[X_V] = v0 + alpha * ((b0 - y0) / dt - v0)
        X[X_V + 1] = v1 + alpha * ((b1 - y1) / dt - v1)
        X[X_V + 2] = v2 + alpha * ((b2 - y2) / dt - v2)
        X[X_V + 3] = v3 + alpha * ((b3 - y3) / dt - v3)
    else:
        X[X_V] = (b0 - y0) / dt
        X[X_V + 1] = (b1 - y1) / dt
        X[X_V + 2] = (b2 - y2) / dt
        X[X_V + 3] = (b3 - y3) / dt
    return True


@_njit
def step(P, W, S, E, X, update, t_s, b0, b1, b2, b3, fx, fy):
    """One loop cycle's math in one call: the sensor check, the velocity estimate (when
    ``update``: the sample is new) and :func:`cycle`. Returns the tuple :func:`cycle` returns
    with the velocities after it; status 4 (nothing else valid, the estimator untouched)
    when an angle or a force is not finite."""
    if (b0 * 0.0 + b1 * 0.0 + b2 * 0.0 + b3 * 0.0 + fx * 0.0 + fy * 0.0) != 0.0:
        mem = np.zeros(N_OUT)
        mem[0] = 4.0
    else:
        if update:
            estimate_into(X, t_s, b0, b1, b2, b3)
        mem = np.zeros(N_OUT + 10 + N_BUF)
        inp = mem[N_OUT:N_OUT + 10]
        inp[0], inp[1], inp[2], inp[3] = b0, b1, b2, b3
        inp[4], inp[5], inp[6], inp[7] = X[X_V], X[X_V + 1], X[X_V + 2], X[X_V + 3]
        inp[8], inp[9] = fx, fy
        cycle_into(P, W, S, E, inp, mem[:N_OUT], mem[N_OUT + 10:])
    return _boxed(mem) + ((X[X_V], X[X_V + 1], X[X_V + 2], X[X_V + 3]),)
