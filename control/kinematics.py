"""Kinematics of the brake-actuated 5-bar with tendon coupling (paper §5, Eqs. 10–15).

Geometry adopted by the project (the paper's copy has no figures; see ``docs/mechanism.md``)::

    A = l1 u(θ1),  B = l2 u(θ2),               u(a) = (cos a, sin a), O at the origin
    C = A + l3 u(θ1 + θ3) = B + l4 u(θ2 + θ4)   (pin joining links 3 and 4: the closure)
    P = A + l5 u(θ1 + θ3)                       (the handle, on link 3)

θ1, θ2 are absolute angles of links 1 and 2 about the common base axis O; θ3 (θ4) is the angle
of link 3 (4) relative to link 1 (2). Working mode: the two chains bend to opposite sides.
``elbow1 = +1`` puts A counter-clockwise of the ray O→P and B clockwise of the ray O→C
(for l3 = l5 and equal links this is the rhombus O-A-P-B). The other closures are never chosen.

Brakes sit at the base; their shaft angles are (Eqs. 10–11 with k1 = k2 = 1 by default)::

    θB1 = θ1/k1,  θB2 = θ2/k2,  θB3 = θ1 + θ3/k3,  θB4 = θ2 + θ4/k4     i.e.  θB = M Φ

By virtual work the joint torques are τ = Mᵀ τ_B, τ_a = J_Gᵀ τ (Eq. 13) and the handle force is
F = J⁻ᵀ J_Gᵀ Mᵀ τ_B (Eqs. 14–15): a 2×4 map whose ±columns are the eight reference forces.

Numerics. ``J_G`` has the factor 1/D with D = l3 l4 sin(φ3 − φ4) (links 3 and 4 collinear:
the parallel singularity), and ``J⁻ᵀ`` the factor 1/det J (reach boundary: the serial
singularity). We carry the *scaled* matrices J̃ = D·J and J̃_G = D·J_G, which are polynomials in
sines and cosines and finite everywhere; the force map is then adj(J̃)ᵀ J̃_Gᵀ Mᵀ / det(J̃), the
D's cancel exactly, and reference-force *directions* need no division at all. Poses where a
direction is undefined are flagged with :class:`Status` bits, never dropped.

Speed. :func:`pose_trig` solves the inverse kinematics without trigonometric calls (law of
cosines and rotations give directly the cosines and sines the Jacobians need), and
:func:`brake_columns` writes the 2×4 map out entry by entry; angles are only formed where a
caller asks for them (:meth:`PoseTrig.theta`, the passive-FME regions).

Every function takes arrays with a leading batch axis of N configurations. The per-pose
formulas (tendon map, closure terms, Jacobian, singular tests) are those of the kernel module
:mod:`brakebench.control.kernels.kin`, evaluated here on arrays (its interpreted module: they
use only arithmetic, so one call computes every pose).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from brakebench import jit

from .design import Design

_kin = jit.interpreted("brakebench.control.kernels.kin")

TWO_PI = 2.0 * np.pi
#: Relative tolerance below which a determinant counts as exactly singular.
SINGULAR_RTOL = _kin.SINGULAR_RTOL


class Status(enum.IntFlag):
    """Why a configuration is not a valid working-mode pose. 0 means valid."""

    OK = 0
    NONFINITE = 1  #: NaN or inf in the input
    UNREACHABLE_CHAIN1 = 2  #: |P| outside [|l1 − l5|, l1 + l5]
    UNREACHABLE_CHAIN2 = 4  #: |C| outside [|l2 − l4|, l2 + l4]
    PARALLEL_SINGULAR = 8  #: links 3 and 4 collinear (D = 0)
    SERIAL_SINGULAR = 16  #: det J = 0 (a chain stretched or folded: reach boundary)
    DEGENERATE_FORCE = 32  #: a reference force has zero length: its direction is undefined


def wrap_angle(a):
    """Wrap angles to [−π, π)."""
    return (np.asarray(a, dtype=float) + np.pi) % TWO_PI - np.pi


def _u(a):
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def tendon_matrix(k) -> np.ndarray:
    """M (4×4) with θB = M Φ, Φ = (θ1, θ2, θ3, θ4) (Eqs. 10–11)."""
    k1, k2, k3, k4 = (float(v) for v in k)
    return np.array(
        [
            [1.0 / k1, 0.0, 0.0, 0.0],
            [0.0, 1.0 / k2, 0.0, 0.0],
            [1.0, 0.0, 1.0 / k3, 0.0],
            [0.0, 1.0, 0.0, 1.0 / k4],
        ]
    )


def brake_angles(theta, k) -> np.ndarray:
    """Brake-shaft angles θB (N×4) from joint angles Φ (N×4)."""
    th = np.asarray(theta, dtype=float)
    k = tuple(float(v) for v in k)
    return np.stack(_kin.brake_angles(k, (th[..., 0], th[..., 1], th[..., 2], th[..., 3])),
                    axis=-1)


def joint_angles_from_brakes(theta_b, k) -> np.ndarray:
    """Invert the tendon map: Φ = M⁻¹ θB (N×4). Exact, M is triangular with k > 0."""
    tb = np.asarray(theta_b, dtype=float)
    k = tuple(float(v) for v in k)
    return np.stack(_kin.joint_angles(k, (tb[..., 0], tb[..., 1], tb[..., 2], tb[..., 3])),
                    axis=-1)


@dataclass(frozen=True, slots=True)
class Pose:
    """Result of inverse kinematics for N handle positions."""

    theta: np.ndarray  #: (N, 4) joint angles Φ [rad], θ1, θ2 absolute, θ3, θ4 relative, wrapped
    status: np.ndarray  #: (N,) int, a combination of :class:`Status` bits (0 = valid)

    @property
    def valid(self) -> np.ndarray:
        return self.status == 0


@dataclass(frozen=True, slots=True)
class PoseTrig:
    """A pose as cosines and sines of the absolute link angles θ1, θ2, φ3 = θ1+θ3, φ4 = θ2+θ4.

    This is what the Jacobians need; inverse kinematics produces it without any trigonometric
    call (law of cosines + rotations), which is most of the analysis' speed.
    """

    c1: np.ndarray
    s1: np.ndarray
    c2: np.ndarray
    s2: np.ndarray
    c13: np.ndarray
    s13: np.ndarray
    c24: np.ndarray
    s24: np.ndarray
    status: np.ndarray  #: (N,) reachability bits (NONFINITE, UNREACHABLE_CHAIN1/2)
    reach_excess_m: np.ndarray  #: (N,) distance outside the chains' annuli [m], 0 if reachable

    def theta(self) -> np.ndarray:
        """Φ (N×4) wrapped to [−π, π)."""
        th1 = np.arctan2(self.s1, self.c1)
        th2 = np.arctan2(self.s2, self.c2)
        # relative angles from the rotation between absolute directions (no wrap needed)
        th3 = np.arctan2(self.s13 * self.c1 - self.c13 * self.s1,
                         self.c13 * self.c1 + self.s13 * self.s1)
        th4 = np.arctan2(self.s24 * self.c2 - self.c24 * self.s2,
                         self.c24 * self.c2 + self.s24 * self.s2)
        return wrap_angle(np.stack([th1, th2, th3, th4], axis=-1))


def _as_points(p) -> np.ndarray:
    arr = np.asarray(p, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points: need an (N, 2) array of [x, y] in metres, got shape {arr.shape}")
    return arr


def _unit(x, y):
    """Normalise (x, y); a zero vector becomes (1, 0) (only reached at flagged poses)."""
    n = np.sqrt(x * x + y * y)
    zero = n == 0
    n = np.where(zero, 1.0, n)
    return np.where(zero, 1.0, x / n), y / n


def _elbow(ux, uy, dist, l_near, l_far, side):
    """Direction of the first link of a two-link chain reaching a target at ``dist`` along
    (ux, uy), bent to ``side`` (±1), by the law of cosines. Returns (c, s, bad)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ca = (l_near * l_near + dist * dist - l_far * l_far) / (2.0 * l_near * dist)
    bad = ~(np.abs(ca) <= 1.0 + 1e-12)  # also catches dist = 0 (inf/NaN)
    ca = np.clip(np.where(bad & ~np.isfinite(ca), 1.0, ca), -1.0, 1.0)
    sa = side * np.sqrt(1.0 - ca * ca)
    return ux * ca - uy * sa, uy * ca + ux * sa, bad


def pose_trig(design: Design, p) -> PoseTrig:
    """Working-mode inverse kinematics for handle positions ``p`` (N×2, metres), as cos/sin.

    Chain 1 (O→A→P, lengths l1, l5) bends to ``elbow1``; the pin C = A + l3 u(φ3) then fixes
    chain 2 (O→B→C, lengths l2, l4), bent to the opposite side.
    """
    p = _as_points(p)
    l1, l2, l3, l4, l5 = design.l_m
    side = float(design.elbow1)
    px, py = p[:, 0], p[:, 1]
    status = np.zeros(p.shape[0], dtype=np.int64)
    nonfinite = ~(np.isfinite(px) & np.isfinite(py))
    if nonfinite.any():
        status[nonfinite] |= Status.NONFINITE
        px = np.where(nonfinite, 0.5 * (l1 + l5), px)
        py = np.where(nonfinite, 0.0, py)
    r = np.sqrt(px * px + py * py)
    ux, uy = _unit(px, py)
    c1, s1, bad1 = _elbow(ux, uy, r, l1, l5, side)
    c13, s13 = _unit(px - l1 * c1, py - l1 * s1)
    cx, cy = l1 * c1 + l3 * c13, l1 * s1 + l3 * s13
    rc = np.sqrt(cx * cx + cy * cy)
    vx, vy = _unit(cx, cy)
    c2, s2, bad2 = _elbow(vx, vy, rc, l2, l4, -side)  # opposite side: the working mode
    c24, s24 = _unit(cx - l2 * c2, cy - l2 * s2)
    # The fold |P| = 0 with l1 = l5 is reachable (link 3 folded back onto link 1, A anywhere
    # on its circle): a serial singularity with an undetermined pose, not an unreachable point.
    fold = (r == 0.0) & (abs(l1 - l5) <= 1e-12 * max(l1, l5)) & ~nonfinite
    bad1 &= ~nonfinite & ~fold
    status[fold] |= Status.SERIAL_SINGULAR
    status[bad1] |= Status.UNREACHABLE_CHAIN1
    status[bad2 & ~nonfinite & ~bad1 & ~fold] |= Status.UNREACHABLE_CHAIN2  # fold: undetermined
    excess = (np.maximum(0.0, np.maximum(r - (l1 + l5), abs(l1 - l5) - r))
              + np.maximum(0.0, np.maximum(rc - (l2 + l4), abs(l2 - l4) - rc)))
    return PoseTrig(c1, s1, c2, s2, c13, s13, c24, s24, status, excess)


def trig_from_theta(theta) -> PoseTrig:
    """:class:`PoseTrig` of joint vectors Φ (N×4); no reachability information (status 0)."""
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    t1, t2 = th[:, 0], th[:, 1]
    phi3, phi4 = t1 + th[:, 2], t2 + th[:, 3]
    zero = np.zeros(th.shape[0])
    return PoseTrig(np.cos(t1), np.sin(t1), np.cos(t2), np.sin(t2), np.cos(phi3), np.sin(phi3),
                    np.cos(phi4), np.sin(phi4), zero.astype(np.int64), zero)


def inverse_kinematics(design: Design, p) -> Pose:
    """Joint angles of the working mode for handle positions ``p`` (N×2, metres)."""
    t = pose_trig(design, p)
    return Pose(theta=t.theta(), status=t.status)


def assembly_sign(design: Design, theta) -> np.ndarray:
    """Side of the pin C relative to the line A→B: +1 / −1 (0 when links 3, 4 are collinear)."""
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    l1, l2, l3, l4, _ = design.l_m
    a = l1 * _u(th[:, 0])
    b = l2 * _u(th[:, 1])
    c = a + l3 * _u(th[:, 0] + th[:, 2])
    ab, ac = b - a, c - a
    return np.sign(ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])


def forward_kinematics(
    design: Design, theta12, assembly
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Handle position from the actuated angles (θ1, θ2) (N×2) for a closure ``assembly`` (±1).

    Returns ``(p (N×2), theta (N×4), ok (N,))``; ``ok`` is False where links 1, 2 are placed
    so that links 3 and 4 cannot close.
    """
    t = np.atleast_2d(np.asarray(theta12, dtype=float))
    l1, l2, l3, l4, l5 = design.l_m
    c1, s1, c2, s2 = np.cos(t[:, 0]), np.sin(t[:, 0]), np.cos(t[:, 1]), np.sin(t[:, 1])
    ax, ay, bx, by = l1 * c1, l1 * s1, l2 * c2, l2 * s2
    dist = np.sqrt((bx - ax) ** 2 + (by - ay) ** 2)
    ux, uy = _unit(bx - ax, by - ay)
    # link 3 turns from A→B by the angle at A of the triangle A-B-C (law of cosines)
    side = np.broadcast_to(np.asarray(assembly, dtype=float), dist.shape)
    c13, s13, bad = _elbow(ux, uy, dist, l3, l4, side)
    cx, cy = ax + l3 * c13, ay + l3 * s13
    c24, s24 = _unit(cx - bx, cy - by)
    p = np.stack([ax + l5 * c13, ay + l5 * s13], axis=-1)
    tr = PoseTrig(c1, s1, c2, s2, c13, s13, c24, s24, np.zeros(dist.shape, np.int64), 0 * dist)
    theta = tr.theta()
    theta[:, :2] = t[:, :2]
    return p, theta, ~bad


def handle_position(design: Design, theta) -> np.ndarray:
    """P from the full joint vector Φ (N×4) — the serial path through link 1 and link 3."""
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    l1, _, _, _, l5 = design.l_m
    return l1 * _u(th[:, 0]) + l5 * _u(th[:, 0] + th[:, 2])


@dataclass(frozen=True, slots=True)
class ScaledJacobians:
    """D, J̃ = D·J (N×2×2) and J̃_G = D·J_G (N×4×2); finite at every pose."""

    D: np.ndarray
    Jt: np.ndarray
    JGt: np.ndarray

    @property
    def J(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.Jt / self.D[:, None, None]

    @property
    def JG(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.JGt / self.D[:, None, None]


def _jacobian_terms(l_m, t: PoseTrig):
    """Entries of D, J̃_G rows 3–4 and J̃ (all scaled by D), as (N,) arrays.

    Closure g(Φ) = l1 u1 + l3 u13 − l2 u2 − l4 u24 = 0 solved for θ̇3, θ̇4 (Eq. 12), and
    ṗ = l1 e1 θ̇1 + l5 e13 (θ̇1 + θ̇3), with e(a) = (−sin a, cos a).
    """
    D, a31, a32, a41, a42 = _kin.closure_terms(l_m, t.s1, t.c1, t.s2, t.c2, t.s13, t.c13,
                                               t.s24, t.c24)
    j00, j01, j10, j11 = _kin.jacobian(l_m, t.s1, t.c1, t.s13, t.c13, D, a31, a32)
    return D, a31, a32, a41, a42, j00, j01, j10, j11


def scaled_jacobians(design: Design, theta) -> ScaledJacobians:
    """The closure's Jacobians, each multiplied by D = l3 l4 sin(φ3 − φ4)."""
    t = trig_from_theta(theta)
    D, a31, a32, a41, a42, j00, j01, j10, j11 = _jacobian_terms(design.l_m, t)
    n = D.shape[0]
    JGt = np.zeros((n, 4, 2))
    JGt[:, 0, 0] = D
    JGt[:, 1, 1] = D
    JGt[:, 2, 0], JGt[:, 2, 1] = a31, a32
    JGt[:, 3, 0], JGt[:, 3, 1] = a41, a42
    Jt = np.empty((n, 2, 2))
    Jt[:, 0, 0], Jt[:, 0, 1], Jt[:, 1, 0], Jt[:, 1, 1] = j00, j01, j10, j11
    return ScaledJacobians(D=D, Jt=Jt, JGt=JGt)


@dataclass(frozen=True, slots=True)
class BrakeColumns:
    """The four brake columns of the force map, each multiplied by D²·k_i/det-sign-free.

    ``x[i], y[i]`` (4, N) is k_i · adj(J̃)ᵀ J̃_Gᵀ Mᵀ e_i: parallel to the handle force of brake i
    alone when ``det > 0``, anti-parallel when ``det < 0``. Scaling by k_i > 0 keeps k → 0 finite
    (column i of Mᵀ carries 1/k_i).
    """

    x: np.ndarray
    y: np.ndarray
    det: np.ndarray  #: (N,) det J̃
    status: np.ndarray  #: (N,) PARALLEL_SINGULAR / SERIAL_SINGULAR / DEGENERATE_FORCE bits


def brake_columns(design: Design, t: PoseTrig) -> BrakeColumns:
    """Division-free brake columns of F = J⁻ᵀ J_Gᵀ Mᵀ τ_B (Eq. 15) with explicit 2×2/2×4 algebra."""
    _k1, _k2, k3, k4 = design.k
    D, a31, a32, a41, a42, j00, j01, j10, j11 = _jacobian_terms(design.l_m, t)
    # k_i · (J̃_Gᵀ Mᵀ) e_i: Mᵀ e3 = e1 + e3/k3, Mᵀ e4 = e2 + e4/k4 (the tendon loads joint 1, 2)
    gx = (D, None, k3 * D + a31, a41)
    gy = (None, D, a32, k4 * D + a42)
    n = D.shape[0]
    x = np.empty((4, n))
    y = np.empty((4, n))
    # adj(J̃)ᵀ g = (j11 gx − j10 gy, −j01 gx + j00 gy)
    x[0], y[0] = j11 * D, -j01 * D
    x[1], y[1] = -j10 * D, j00 * D
    for i in (2, 3):
        x[i] = j11 * gx[i] - j10 * gy[i]
        y[i] = j00 * gy[i] - j01 * gx[i]
    # kernels.kin.singular for arrays (np.sqrt for math.hypot: equal to rounding)
    det = j00 * j11 - j01 * j10
    status = np.zeros(n, dtype=np.int64)
    status[np.abs(D) <= SINGULAR_RTOL * design.l_m[2] * design.l_m[3]] |= Status.PARALLEL_SINGULAR
    scale = np.sqrt((j00 * j00 + j10 * j10) * (j01 * j01 + j11 * j11))
    status[np.abs(det) <= SINGULAR_RTOL * np.maximum(scale, 1e-300)] |= Status.SERIAL_SINGULAR
    norm2 = x * x + y * y
    ref2 = norm2.max(axis=0)
    degenerate = (norm2.min(axis=0) <= 1e-24 * ref2) | (ref2 == 0)
    status[degenerate] |= Status.DEGENERATE_FORCE
    return BrakeColumns(x=x, y=y, det=det, status=status)


@dataclass(frozen=True, slots=True)
class ForceMap:
    """The brake-torque → handle-force map F = W τ_B (Eq. 15 with τ = Mᵀ τ_B)."""

    numerator: np.ndarray  #: (N, 2, 4) adj(J̃)ᵀ J̃_Gᵀ Mᵀ — finite wherever k_i > 0
    det: np.ndarray  #: (N,) det J̃; W = numerator / det
    status: np.ndarray  #: (N,) Status bits for singular poses

    @property
    def W(self) -> np.ndarray:
        """(N, 2, 4) newtons per newton-metre of brake-shaft torque; inf/NaN where singular."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.numerator / self.det[:, None, None]


def force_map(design: Design, theta) -> ForceMap:
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    t = trig_from_theta(th)
    bc = brake_columns(design, t)
    k = np.asarray(design.k, dtype=float)
    numerator = np.stack([bc.x.T, bc.y.T], axis=1) / k[None, None, :]
    status = bc.status.copy()
    status[~np.all(np.isfinite(th), axis=1)] |= Status.NONFINITE
    return ForceMap(numerator=numerator, det=bc.det, status=status)
