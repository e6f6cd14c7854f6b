"""One control cycle as a pure function: brake angles in, brake currents and a report out.

    θB → Φ (Eqs. 10–11) → P, W (Eq. 15) → v = J θ̇_a → F_d (scene) → τ (controller)
       → currents (|τ|/K_t, clamped to the profile's limits)

:func:`compute_cycle` is the plain-float fast path used by the loop; :func:`compute_cycle_numpy`
does the kinematics with the vectorised :mod:`brakebench.control.kinematics` functions (N = 1) and
exists to check and to benchmark the fast path (``bench/bench_loop.py``).
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .approximation import approximation_control
from .coercive import coercive_control
from .design import Design
from .experiment import CONTROLLERS, Wall
from .fastmath import (
    closure_error_m,
    force_map_tuple,
    handle_f,
    handle_velocity_f,
    joint_angles_f,
    joint_trig,
)
from .guide import nearest
from .kinematics import force_map, handle_position, joint_angles_from_brakes, scaled_jacobians
from .passive import ZERO4, ControlParams, Decision, passive_control
from .pathfollow import pathfollow_control
from .scene import desired_force_tuple
from .shapes import Guide
from .smooth import smooth_control

#: memoryless controllers: f(wx, wy, omega, fd, fh, v, params) -> Decision
CONTROL_FUNCTIONS = {
    "passive": passive_control,
    "approximation": approximation_control,
    "coercive": coercive_control,
}
#: controllers with a memory or a guide: f(wx, wy, omega, fd, fh, v, params, memory, t_s,
#: guide, p_m) -> (Decision, memory); ``guide`` is the nearest guide's
#: :class:`brakebench.control.guide.Nearest` at the handle position ``p_m`` (None without
#: guides), ``memory`` what the same controller returned last cycle (None at the start)
STATEFUL_FUNCTIONS = {
    "smooth": smooth_control,
    "pathfollow": pathfollow_control,
}
assert set(CONTROL_FUNCTIONS) | set(STATEFUL_FUNCTIONS) == set(CONTROLLERS)


@dataclass(frozen=True, slots=True)
class CycleConfig:
    design: Design
    controller: str = "coercive"
    params: ControlParams = field(default_factory=ControlParams)
    torque_constant_nm_per_a: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    current_max_a: tuple[float, float, float, float] = (2.0, 2.0, 2.0, 2.0)
    #: largest loop-closure mismatch of the four encoder readings before the data is refused
    closure_tol_m: float = 2e-3

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(
                f"controller: must be one of {list(CONTROLLERS)}, got {self.controller!r}")


class CycleResult(NamedTuple):
    """One cycle's outcome (a NamedTuple for the same reason as :class:`Decision`)."""

    p_m: tuple[float, float]
    v_m_per_s: tuple[float, float]
    fd_n: tuple[float, float]
    max_penetration_m: float
    decision: Decision
    current_a: tuple[float, float, float, float]
    ok: bool  #: False: singular pose or non-finite data — the loop must release and fault
    reason: str = ""
    #: joint angles Φ = (θ1, θ2, θ3, θ4) [rad] from the brake angles (Eqs. 10–11 inverted)
    theta_rad: tuple[float, float, float, float] = (math.nan,) * 4
    #: W = J⁻ᵀ J_Gᵀ Mᵀ as its two rows (wx, wy) [N per N·m]: +W_i is the reference force of
    #: brake i (None where the pose is singular or the data was refused)
    w_rows: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    #: what a controller with a memory (``smooth``) carries to the next cycle; the loop hands
    #: it back to :func:`compute_cycle` (None for the memoryless controllers)
    memory: object = None


def _currents(cfg: CycleConfig, tau) -> tuple[float, float, float, float]:
    """|τ_i| / K_t,i clamped to the current limit, brake by brake."""
    k0, k1, k2, k3 = cfg.torque_constant_nm_per_a
    m0, m1, m2, m3 = cfg.current_max_a
    c0, c1, c2, c3 = abs(tau[0]) / k0, abs(tau[1]) / k1, abs(tau[2]) / k2, abs(tau[3]) / k3
    return (c0 if c0 < m0 else m0, c1 if c1 < m1 else m1, c2 if c2 < m2 else m2,
            c3 if c3 < m3 else m3)


#: the decision of a refused cycle: no brake allowed, nothing commanded
NO_DECISION = Decision(ZERO4, 0.0, 0.0, math.nan, 0, (False,) * 4, False, "singular")


def nearest_guide(shapes, x_m: float, y_m: float):
    """:func:`brakebench.control.guide.nearest` of the guide nearest the handle (None if none)."""
    best = None
    for g in shapes:
        if type(g) is Guide:
            n = nearest(g.path, x_m, y_m)
            if best is None or n.dist_m < best.dist_m:
                best = n
    return best


def constraint_penetrated(walls, shapes, x_m: float, y_m: float) -> bool:
    """Whether the handle is inside a wall, circle or polygon of the scene (guides aside)."""
    for w in walls:
        nx, ny = w.normal
        if (x_m - w.point_m[0]) * nx + (y_m - w.point_m[1]) * ny < 0.0:
            return True
    for s in shapes:
        if type(s) is not Guide and s.contact(x_m, y_m)[2] > 0.0:
            return True
    return False


def _finish(cfg, walls, p, wx, wy, v, omega, force_n, theta, shapes=(), t_s=0.0,
            memory=None) -> CycleResult:
    fdx, fdy, pen, _contact = desired_force_tuple(walls if not shapes else (*walls, *shapes),
                                                  p[0], p[1], v[0], v[1])
    fd = (fdx, fdy)
    f = CONTROL_FUNCTIONS.get(cfg.controller)
    if f is not None:
        dec = f(wx, wy, omega, fd, force_n, v, cfg.params)
    else:
        if cfg.controller == "pathfollow":
            guide = nearest_guide(shapes, p[0], p[1])
            # the scene's other primitives keep constraining while a guide is followed
            held = guide is not None and constraint_penetrated(walls, shapes, p[0], p[1])
            dec, memory = pathfollow_control(wx, wy, omega, fd, force_n, v, cfg.params, memory,
                                             t_s, guide, p, constrained=held)
        else:
            dec, memory = STATEFUL_FUNCTIONS[cfg.controller](wx, wy, omega, fd, force_n, v,
                                                             cfg.params, memory, t_s, None, p)
    return CycleResult(p, v, fd, pen, dec, _currents(cfg, dec.tau_nm), True, "", theta, (wx, wy),
                       memory)


def sensor_finite(theta_b, force_n) -> bool:
    """All four brake angles and both force components finite (x·0 is 0 for a finite x and
    NaN for ±inf or NaN)."""
    b0, b1, b2, b3 = theta_b
    f0, f1 = force_n
    return (b0 * 0.0 + b1 * 0.0 + b2 * 0.0 + b3 * 0.0 + f0 * 0.0 + f1 * 0.0) == 0.0


def _finite(theta_b, omega_b, force_n) -> bool:
    """The sensor data and the velocity estimate all finite."""
    w0, w1, w2, w3 = omega_b
    return sensor_finite(theta_b, force_n) and (w0 * 0.0 + w1 * 0.0 + w2 * 0.0
                                                + w3 * 0.0) == 0.0


_PLAIN = frozenset((float, int))  #: what the cycle takes as it is


def _as_floats(theta_b, omega_b, force_n, t_s):
    """The cycle's inputs as Python floats (numpy scalars, 0-d arrays, ints)."""
    return (tuple(float(v) for v in theta_b), tuple(float(v) for v in omega_b),
            tuple(float(v) for v in force_n), float(t_s))


def compute_cycle(cfg: CycleConfig, walls: Sequence[Wall], theta_b, omega_b,
                  force_n, shapes: Sequence[Guide] = (), t_s: float = 0.0,
                  memory: object = None) -> CycleResult:
    """The per-cycle math on Python floats (the loop's fast path).

    ``t_s`` (the sample's plant time) and ``memory`` (the last cycle's
    :attr:`CycleResult.memory`) matter only to a controller with a memory. Numpy scalars (an
    array's elements, float32 too) are taken as the floats they hold, at this entry only: the
    plain-number path pays four type checks."""
    if (type(theta_b[0]) not in _PLAIN or type(omega_b[0]) not in _PLAIN
            or type(force_n[0]) not in _PLAIN or type(t_s) not in _PLAIN):
        theta_b, omega_b, force_n, t_s = _as_floats(theta_b, omega_b, force_n, t_s)
    if not _finite(theta_b, omega_b, force_n):
        return CycleResult((math.nan,) * 2, (math.nan,) * 2, (0.0, 0.0), 0.0, NO_DECISION, ZERO4,
                           False, "non-finite sensor data or velocity estimate")
    design = cfg.design
    theta = joint_angles_f(design, theta_b)
    trig = joint_trig(theta)  # computed once: pose, closure check and force map share it
    p_m = handle_f(design, trig)
    err = closure_error_m(design, theta, trig)
    if err > cfg.closure_tol_m:
        return CycleResult(p_m, (0.0, 0.0), (0.0, 0.0), 0.0, NO_DECISION, ZERO4, False,
                           f"encoders inconsistent: loop-closure error {err * 1e3:.1f} mm "
                           f"(> {cfg.closure_tol_m * 1e3:g} mm; a frozen or slipping encoder?)",
                           theta)
    wx, wy, jt, D, singular = force_map_tuple(design, theta, trig)
    if singular:
        return CycleResult(p_m, (0.0, 0.0), (0.0, 0.0), 0.0, NO_DECISION, ZERO4, False,
                           "singular pose: the force map is undefined", theta)
    k = design.k
    v = handle_velocity_f(jt, D, k[0] * omega_b[0], k[1] * omega_b[1])
    return _finish(cfg, walls, p_m, wx, wy, v, omega_b, force_n, theta, shapes, t_s, memory)


def compute_cycle_numpy(cfg: CycleConfig, walls: Sequence[Wall], theta_b, omega_b,
                        force_n, shapes: Sequence[Guide] = (), t_s: float = 0.0,
                        memory: object = None) -> CycleResult:
    """The same cycle with the kinematics done by the vectorised numpy code (N = 1)."""
    design = cfg.design
    tb = np.asarray(theta_b, dtype=float)[None, :]
    theta = joint_angles_from_brakes(tb, design.k)
    p = handle_position(design, theta)[0]
    fm = force_map(design, theta)
    if fm.status[0] != 0:
        return CycleResult((float(p[0]), float(p[1])), (0.0, 0.0), (0.0, 0.0), 0.0, NO_DECISION,
                           ZERO4, False, "singular pose: the force map is undefined")
    W = fm.W[0]
    sj = scaled_jacobians(design, theta)
    dth = np.array([design.k[0] * omega_b[0], design.k[1] * omega_b[1]])
    v = (sj.Jt[0] @ dth) / sj.D[0]
    return _finish(cfg, walls, (float(p[0]), float(p[1])), W[0].tolist(), W[1].tolist(),
                   (float(v[0]), float(v[1])), omega_b, force_n, tuple(theta[0].tolist()), shapes,
                   t_s, memory)


#: how the loop computes a cycle: ``python`` (:func:`compute_cycle`), ``compiled``
#: (:mod:`brakebench.control.jitcycle`, numba) or ``auto``
CYCLE_ENGINES = ("auto", "python", "compiled")


def resolve_cycle_engine(cycle_engine: str, mode: str) -> str:
    """``auto``: the compiled cycle in realtime mode where numba is installed, the Python one
    in lockstep mode (its logs are then bit-identical on every machine, and §8's results keep
    their last digit). ``compiled`` needs numba. Looks numba up without importing it."""
    if cycle_engine not in CYCLE_ENGINES:
        raise ValueError(f"cycle_engine: must be one of {list(CYCLE_ENGINES)}, "
                         f"got {cycle_engine!r}")
    has_numba = importlib.util.find_spec("numba") is not None
    if cycle_engine == "auto":
        return "compiled" if mode == "realtime" and has_numba else "python"
    if cycle_engine == "compiled" and not has_numba:
        raise ValueError("cycle_engine: 'compiled' needs numba, which is not installed")
    return cycle_engine
