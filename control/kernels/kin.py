"""The 5-bar's kinematics for one pose, written once (a kernel module, :mod:`brakebench.jit`).

The formulas of paper §5 (Eqs. 10–15) on the cosines and sines of the absolute link angles
θ1, θ2, φ3 = θ1 + θ3, φ4 = θ2 + θ4 (see :mod:`brakebench.control.kinematics` for the geometry):

* the tendon map θB = M Φ and its inverse (Eqs. 10–11);
* the closure solved for θ̇3, θ̇4 (Eq. 12): D = l3 l4 sin(φ3 − φ4) and D·J_G's rows 3, 4
  (:func:`closure_terms`), the scaled handle Jacobian J̃ = D·J (:func:`jacobian`);
* the force map W = J⁻ᵀ J_Gᵀ Mᵀ (Eq. 15) as two rows of four, and the singular-pose tests
  (:func:`force_map`).

Users: the control cycle (:mod:`.cycle`), the emulator's plant, and the vectorised analysis
(:mod:`brakebench.control.kinematics`): :func:`joint_angles`, :func:`brake_angles`,
:func:`closure_terms` and :func:`jacobian` use only ``+ − × /``, so the interpreted module
evaluates them on numpy arrays (one pose per element) as well as on floats, with the same
rounding element by element. The singular-pose test of :func:`force_map` (``math.hypot``,
``max``) is the one the analysis writes again for arrays (``kinematics.brake_columns``, with
``np.sqrt``), and its force map there is the division-free form of the brake columns.
"""

from __future__ import annotations

import math

from brakebench import jit
from brakebench.jit import kernel

#: Relative tolerance below which a determinant counts as exactly singular.
SINGULAR_RTOL = 1e-12

_T27 = 134217729.0  # 2**27 + 1: Veltkamp's split of a double into two halves
_DBL_MIN = 2.2250738585072014e-308


@kernel
def cpython_hypot(x, y):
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


#: |(x, y)| as CPython's ``math.hypot`` rounds it: that function itself where the kernels run
#: interpreted, :func:`cpython_hypot` where they are compiled (every kernel that needs a
#: length from two components calls this one, so both engines compute the same floats)
hypot = math.hypot if jit.is_interpreted(globals()) else cpython_hypot



@kernel
def joint_angles(k, theta_b):
    """Φ = M⁻¹ θB (Eqs. 10–11 inverted): (θ1, θ2, θ3, θ4) from the brake-shaft angles."""
    k1, k2, k3, k4 = k
    tb1, tb2, tb3, tb4 = theta_b
    t1 = k1 * tb1
    t2 = k2 * tb2
    return (t1, t2, k3 * (tb3 - t1), k4 * (tb4 - t2))


@kernel
def brake_angles(k, theta):
    """θB = M Φ (Eqs. 10–11): θB1 = θ1/k1, θB2 = θ2/k2, θB3 = θ1 + θ3/k3, θB4 = θ2 + θ4/k4."""
    k1, k2, k3, k4 = k
    t1, t2, t3, t4 = theta
    return (t1 / k1, t2 / k2, t1 + t3 / k3, t2 + t4 / k4)


@kernel
def joint_trig(theta):
    """(sin θ1, cos θ1, sin θ2, cos θ2, sin φ3, cos φ3, sin φ4, cos φ4), φ3 = θ1 + θ3,
    φ4 = θ2 + θ4: the only trigonometry of a control cycle, shared by the pose, the
    loop-closure check and the force map."""
    t1, t2, t3, t4 = theta
    phi3 = t1 + t3
    phi4 = t2 + t4
    return (math.sin(t1), math.cos(t1), math.sin(t2), math.cos(t2), math.sin(phi3),
            math.cos(phi3), math.sin(phi4), math.cos(phi4))


@kernel
def handle(l_m, trig):
    """The handle P = l1 u(θ1) + l5 u(φ3) on link 3, from :func:`joint_trig`."""
    l1 = l_m[0]
    l5 = l_m[4]
    s1, c1, _s2, _c2, s13, c13, _s24, _c24 = trig
    return (l1 * c1 + l5 * c13, l1 * s1 + l5 * s13)


@kernel
def closure_error(l_m, trig):
    """|C from chain 1 − C from chain 2| [m]: zero for a consistent set of four joint angles
    (four encoders measure a 2-DOF mechanism: a frozen or slipping one shows up here)."""
    l1, l2, l3, l4, _l5 = l_m
    s1, c1, s2, c2, s13, c13, s24, c24 = trig
    cx = l1 * c1 + l3 * c13 - l2 * c2 - l4 * c24
    cy = l1 * s1 + l3 * s13 - l2 * s2 - l4 * s24
    return math.sqrt(cx * cx + cy * cy)


@kernel
def closure_terms(l_m, s1, c1, s2, c2, s13, c13, s24, c24):
    """D = l3 l4 sin(φ3 − φ4) and D·J_G's rows 3, 4 (a31, a32, a41, a42).

    The closure g(Φ) = l1 u1 + l3 u13 − l2 u2 − l4 u24 = 0 solved for θ̇3, θ̇4 (Eq. 12):
    K [θ̇3 θ̇4]ᵀ = r1 θ̇1 + r2 θ̇2 with K = [l3 e13 | −l4 e24] and
    adj(K) = [[−l4 c24, −l4 s24], [−l3 c13, −l3 s13]]."""
    l1, l2, l3, l4, _l5 = l_m
    D = l3 * l4 * (s13 * c24 - c13 * s24)
    r1x, r1y = l1 * s1 + l3 * s13, -(l1 * c1 + l3 * c13)
    r2x, r2y = -(l2 * s2 + l4 * s24), l2 * c2 + l4 * c24
    a31 = -l4 * (c24 * r1x + s24 * r1y)
    a32 = -l4 * (c24 * r2x + s24 * r2y)
    a41 = -l3 * (c13 * r1x + s13 * r1y)
    a42 = -l3 * (c13 * r2x + s13 * r2y)
    return D, a31, a32, a41, a42


@kernel
def jacobian(l_m, s1, c1, s13, c13, D, a31, a32):
    """J̃ = D·J (j00, j01, j10, j11) of ṗ = l1 e1 θ̇1 + l5 e13 (θ̇1 + θ̇3), e(a) = (−sin a, cos a),
    from :func:`closure_terms`."""
    l1 = l_m[0]
    l5 = l_m[4]
    e1x, e1y = -l1 * s1, l1 * c1
    e13x, e13y = -l5 * s13, l5 * c13
    return (D * (e1x + e13x) + e13x * a31, e13x * a32, D * (e1y + e13y) + e13y * a31,
            e13y * a32)


@kernel
def force_map(l_m, k, trig):
    """(wx, wy, jt, D, singular) at a pose given by :func:`joint_trig`: W's rows (handle force
    [N] per N·m on each brake shaft; NaN where singular), J̃ = D·J row-major and D.

    W = adj(J̃)ᵀ J̃_Gᵀ Mᵀ / det J̃ with J̃_Gᵀ = [[D, 0, a31, a41], [0, D, a32, a42]] and Mᵀ's
    columns (e1/k1, e2/k2, e1 + e3/k3, e2 + e4/k4). Singular: links 3 and 4 collinear
    (|D| ≤ rtol·l3·l4), or a chain stretched or folded (|det J̃| ≤ rtol·|J̃ e1|·|J̃ e2|)."""
    k1, k2, k3, k4 = k
    s1, c1, s2, c2, s13, c13, s24, c24 = trig
    D, a31, a32, a41, a42 = closure_terms(l_m, s1, c1, s2, c2, s13, c13, s24, c24)
    a, b, c, d = jacobian(l_m, s1, c1, s13, c13, D, a31, a32)
    det = a * d - b * c
    # adj(J̃)ᵀ = [[d, −c], [−b, a]];  N1 = adj(J̃)ᵀ J̃_Gᵀ
    n0x, n1x, n2x, n3x = d * D, -c * D, d * a31 - c * a32, d * a41 - c * a42
    n0y, n1y, n2y, n3y = -b * D, a * D, -b * a31 + a * a32, -b * a41 + a * a42
    scale = hypot(a, c) * hypot(b, d)
    if (abs(D) <= SINGULAR_RTOL * l_m[2] * l_m[3]
            or abs(det) <= SINGULAR_RTOL * max(scale, 1e-300)):
        nan4 = (math.nan, math.nan, math.nan, math.nan)
        return nan4, nan4, (a, b, c, d), D, True
    inv = 1.0 / det
    # · Mᵀ: columns (N1₀/k1, N1₁/k2, N1₀ + N1₂/k3, N1₁ + N1₃/k4)
    wx = (n0x / k1 * inv, n1x / k2 * inv, (n0x + n2x / k3) * inv, (n1x + n3x / k4) * inv)
    wy = (n0y / k1 * inv, n1y / k2 * inv, (n0y + n2y / k3) * inv, (n1y + n3y / k4) * inv)
    return wx, wy, (a, b, c, d), D, False


@kernel
def handle_velocity(jt, D, dtheta1, dtheta2):
    """v = J θ̇_a = J̃ θ̇_a / D at a regular pose (θ̇_a = (θ̇1, θ̇2))."""
    a, b, c, d = jt
    return ((a * dtheta1 + b * dtheta2) / D, (c * dtheta1 + d * dtheta2) / D)


def warm_up() -> None:
    """Compile the entry points on example arguments (the tuples the callers pass)."""
    l_m, k = (0.3, 0.2, 0.124, 0.291, 0.3), (1.0, 1.0, 0.1, 0.1)
    theta = joint_angles(k, (1.0, 2.0, 15.0, 5.0))
    brake_angles(k, theta)
    trig = joint_trig(theta)
    handle(l_m, trig)
    closure_error(l_m, trig)
    closure_terms(l_m, *trig)
    _wx, _wy, jt, D, _sing = force_map(l_m, k, trig)
    handle_velocity(jt, D, 0.1, -0.1)
