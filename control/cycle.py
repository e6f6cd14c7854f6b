"""One control cycle as a pure function: brake angles in, brake currents and a report out.

    θB → Φ (Eqs. 10–11) → P, W (Eq. 15) → v = J θ̇_a → F_d (scene) → τ (controller)
       → currents (|τ|/K_t, clamped to the profile's limits)

The formulas are the kernel modules of :mod:`brakebench.control.kernels`, written once and
run two ways (:mod:`brakebench.jit`): :func:`compute_cycle` runs them interpreted (the
``python`` engine), :class:`CompiledCycle` compiled by numba (``compiled``). This module is
their entry: it packs a configuration and a scene into the tuples (or, compiled, the float64
arrays) the kernels take, once per configuration and scene, and turns what they return into a
:class:`CycleResult`. Controllers with a memory (``smooth``, ``pathfollow``) and scenes with a
guide take the kinematics kernel (:func:`brakebench.control.kernels.cycle.pose`) and finish in
Python.

The two engines differ only where ``math.hypot`` rounds differently in CPython and in the C
library numba calls (last bits, in about one call in 800; see
:mod:`brakebench.control.kernels.control`): a decision can differ only where such a quantity
lies within one rounding of its threshold. Lockstep runs keep the Python engine (their logs
are bit-identical on every machine); :func:`resolve_cycle_engine` chooses.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from brakebench import jit

from .approximation import approximation_control
from .coercive import coercive_control
from .design import Design
from .estimator import VelocityFilter
from .guide import nearest
from .model.enums import CONTROLLERS, ENGINES
from .model.scene import Wall
from .passive import ZERO4, ControlParams, Decision, passive_control
from .pathfollow import pathfollow_control
from .scene import desired_force_tuple
from .shapes import Circle, Guide, Polygon
from .smooth import smooth_control

_K = jit.interpreted("brakebench.control.kernels.cycle")
_ctl = jit.interpreted("brakebench.control.kernels.control")
_est = jit.interpreted("brakebench.control.kernels.estimator")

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
CONTROLLER_CODES = _ctl.CONTROLLER_CODES
assert set(CONTROLLER_CODES) == set(CONTROL_FUNCTIONS)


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


#: the decision of a refused cycle: no brake allowed, nothing commanded
NO_DECISION = Decision(ZERO4, 0.0, 0.0, math.nan, 0, (False,) * 4, False, "singular")
_NAN2 = (math.nan, math.nan)
_ZERO2 = (0.0, 0.0)
_NONFINITE = "non-finite sensor data or velocity estimate"
_SINGULAR = "singular pose: the force map is undefined"


def _currents(cfg: CycleConfig, tau) -> tuple[float, float, float, float]:
    """|τ_i| / K_t,i clamped to the current limit, brake by brake."""
    return _K.currents(tau, cfg.torque_constant_nm_per_a, cfg.current_max_a)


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
    """The scene and the controller in Python: a guide, or a controller with a memory."""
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


sensor_finite = _K.sensor_finite  #: all four brake angles and both forces finite


_PLAIN = frozenset((float, int))  #: what the cycle takes as it is


def _as_floats(theta_b, omega_b, force_n, t_s):
    """The cycle's inputs as Python floats (numpy scalars, 0-d arrays, ints)."""
    return (tuple(float(v) for v in theta_b), tuple(float(v) for v in omega_b),
            tuple(float(v) for v in force_n), float(t_s))


# ----------------------------------------------------------------- packing for the kernels

def pack_config(cfg: CycleConfig) -> tuple:
    """The kernels' ``C`` of a configuration (:mod:`brakebench.control.kernels.cycle`); the
    controller code is -1 for a controller with a memory."""
    d, p = cfg.design, cfg.params
    return (tuple(float(x) for x in d.l_m), tuple(float(x) for x in d.k),
            float(cfg.closure_tol_m), tuple(p.tau_max_nm), p.stick_speed_rad_per_s,
            p.hand_torque_eps_nm, p.hand_force_eps_n, p.handle_speed_eps_m_per_s,
            tuple(cfg.torque_constant_nm_per_a), tuple(cfg.current_max_a),
            CONTROLLER_CODES.get(cfg.controller, -1))


def pack_config_array(cfg: CycleConfig) -> np.ndarray:
    """``C`` as the float64 array :func:`brakebench.control.kernels.cycle.config_of` reads."""
    (l_m, k, tol, tau_max, eps_w, eps_t, eps_f, eps_v, kt, imax, code) = pack_config(cfg)
    P = np.array([*l_m, *k, tol, *tau_max, eps_w, eps_t, eps_f, eps_v, *kt, *imax, code],
                 dtype=np.float64)
    assert P.shape == (_K.N_CONFIG,)
    return P


def pack_scene(walls, shapes, arrays: bool = False):
    """``(W, S, E)`` of a scene (:mod:`brakebench.control.kernels.scene`): tuples of rows, or
    with ``arrays`` float64 arrays; None where a primitive is not a wall, a circle or a
    polygon (a guide)."""
    W, S, E = [], [], []
    for w in walls:
        if type(w) is not Wall:
            return None
        W.append((*w.point_m, *w.normal, w.stiffness_n_per_m, w.damping_ns_per_m))
    for s in shapes:
        if type(s) is Circle:
            S.append((1.0, 1.0 if s.side == "outside" else 0.0, s.stiffness_n_per_m,
                      s.damping_ns_per_m, *s.center_m, s.radius_m, 0.0, 0.0))
        elif type(s) is Polygon:
            S.append((2.0, 1.0 if s.side == "outside" else 0.0, s.stiffness_n_per_m,
                      s.damping_ns_per_m, len(E), len(s.edges), *s.bound))
            E.extend(s.edges)
        else:
            return None
    if arrays:
        return (np.array(W, dtype=np.float64).reshape(-1, 6),
                np.array(S, dtype=np.float64).reshape(-1, 9),
                np.array(E, dtype=np.float64).reshape(-1, 7))
    return tuple(W), tuple(S), tuple(E)


_new = tuple.__new__  # a NamedTuple from a tuple without its __new__'s argument handling
assert len(CycleResult._fields) == 11 and len(Decision._fields) == 9  # what result_of fills
_MODES = _ctl.MODES


def result_of(cfg: CycleConfig, r: tuple, memory: object = None) -> CycleResult:
    """The :class:`CycleResult` of the tuple :func:`brakebench.control.kernels.cycle.cycle`
    returns."""
    status = r[0]
    if status == 0:
        d = r[5]
        return _new(CycleResult, (r[1], r[2], r[3], r[4], _new(Decision, (
            d[0], d[1], d[2], d[3], d[4], d[5], d[6], _MODES[d[7]], d[8])), r[6], True, "",
            r[7], (r[8], r[9]), memory))
    return _refused(cfg, status, r[1], r[7], r[10])


def _refused(cfg: CycleConfig, status: int, p_m, theta, err: float) -> CycleResult:
    if status == _K.CLOSURE:
        return CycleResult(p_m, _ZERO2, _ZERO2, 0.0, NO_DECISION, ZERO4, False,
                           f"encoders inconsistent: loop-closure error {err * 1e3:.1f} mm "
                           f"(> {cfg.closure_tol_m * 1e3:g} mm; a frozen or slipping encoder?)",
                           theta)
    if status == _K.SINGULAR:
        return CycleResult(p_m, _ZERO2, _ZERO2, 0.0, NO_DECISION, ZERO4, False, _SINGULAR,
                           theta)
    return CycleResult(_NAN2, _NAN2, _ZERO2, 0.0, NO_DECISION, ZERO4, False, _NONFINITE)


# the last configuration and scene and what they pack to, recognised by identity (the loop
# replaces its configuration and its walls and shapes tuples, never mutates them; a list is
# packed anew): (cfg, walls, shapes, C, (W, S, E) or None)
_last: tuple = (None, None, None, None, None)
_cycle = _K.cycle


def compute_cycle(cfg: CycleConfig, walls: Sequence[Wall], theta_b, omega_b,
                  force_n, shapes: Sequence[Guide] = (), t_s: float = 0.0,
                  memory: object = None) -> CycleResult:
    """The per-cycle math on Python floats (the ``python`` engine).

    ``t_s`` (the sample's plant time) and ``memory`` (the last cycle's
    :attr:`CycleResult.memory`) matter only to a controller with a memory. Numpy scalars (an
    array's elements, float32 too) are taken as the floats they hold, at this entry only: the
    plain-number path pays four type checks."""
    global _last
    if (type(theta_b[0]) not in _PLAIN or type(omega_b[0]) not in _PLAIN
            or type(force_n[0]) not in _PLAIN or type(t_s) not in _PLAIN):
        theta_b, omega_b, force_n, t_s = _as_floats(theta_b, omega_b, force_n, t_s)
    last = _last
    if last[0] is cfg and last[1] is walls and last[2] is shapes:
        C, packed = last[3], last[4]
    else:
        C = last[3] if last[0] is cfg else pack_config(cfg)
        packed = pack_scene(walls, shapes)
        if type(walls) is tuple and type(shapes) is tuple:
            _last = (cfg, walls, shapes, C, packed)
    if packed is not None and C[10] >= 0:
        W, S, E = packed
        return result_of(cfg, _cycle(C, W, S, E, theta_b, omega_b, force_n), memory)
    if not _K.finite(theta_b, omega_b, force_n):
        return _refused(cfg, _K.NONFINITE, _NAN2, None, math.nan)
    status, p_m, theta, wx, wy, v, err = _K.pose(C[0], C[1], C[2], theta_b, omega_b)
    if status != 0:
        return _refused(cfg, status, p_m, theta, err)
    return _finish(cfg, walls, p_m, wx, wy, v, omega_b, force_n, theta, shapes, t_s, memory)


# ------------------------------------------------------------------------ the compiled engine

#: the velocity filters :class:`CompiledEstimator` computes (``window`` keeps its history in
#: Python: :class:`~brakebench.control.estimator.VelocityEstimator`)
ESTIMATOR_KINDS = ("diff", "lowpass")


def _kernels():
    """The compiled kernel module of the cycle (imports numba)."""
    if not jit.available():
        raise RuntimeError("the compiled cycle needs numba, which is not installed")
    return jit.compiled("brakebench.control.kernels.cycle")


class CompiledEstimator:
    """:class:`~brakebench.control.estimator.VelocityEstimator` for four channels and the
    ``diff`` and ``lowpass`` filters, its state (the kernel's) in one float64 array that the
    compiled step (:meth:`CompiledCycle.step`) updates in place."""

    __slots__ = ("cfg", "n", "X", "_estimate")

    def __init__(self, cfg: VelocityFilter | None = None, n: int = 4):
        self.cfg = cfg or VelocityFilter()
        if self.cfg.kind not in ESTIMATOR_KINDS or n != 4:
            raise ValueError(f"CompiledEstimator: four channels and a filter of "
                             f"{list(ESTIMATOR_KINDS)}, got {n} and {self.cfg.kind!r}")
        self.n = n
        self._estimate = _kernels().est.estimate
        self.X = np.zeros(_est.N_STATE)
        self.reset()

    def reset(self) -> None:
        self.X[:] = _est.start(self.cfg.kind == "lowpass", self.cfg.cutoff_hz)

    @property
    def velocity(self) -> list[float]:
        return self.X[_est.S_V:_est.S_V + 4].tolist()

    def update(self, t_s: float, angles) -> list[float] | None:
        x, ok = self._estimate(tuple(self.X.tolist()), float(t_s),
                               tuple(float(a) for a in angles))
        if not ok:
            return None
        self.X[:] = x
        return self.velocity


def _entry(fn, args: tuple):
    """What to call for the compiled kernel ``fn`` on ``args``: its overload's own entry point
    where one matches their types exactly, else ``fn`` (the dispatcher, which looks the
    overload up on every call, ~0.6 µs of a cycle, or compiles one). The entry point checks
    nothing about an array's type (a 2-D array given for a 1-D one would be misread), hence
    the exact match."""
    import numba

    ov = fn.overloads.get(tuple(numba.typeof(a) for a in args))
    return ov.entry_point if ov is not None else fn


class CompiledCycle:
    """``compute_cycle`` with the compiled kernels where they cover the scene and the
    controller, else :func:`compute_cycle`.

    One per caller (it keeps the packed configuration and scene of the last call, recognised
    by identity: the loop replaces its walls and shapes tuples, never mutates them).
    :attr:`compiled_calls` and :attr:`python_calls` count which path ran."""

    def __init__(self) -> None:
        self._k = _kernels()
        self._cfg: CycleConfig | None = None
        self._walls: object = None
        self._shapes: object = None
        self._P: np.ndarray | None = None
        self._W = self._S = self._E = None
        self._call = None  #: what computes the cycle for this configuration and scene
        self._step = None  #: the same for :meth:`step`
        self.compiled_calls = 0
        self.python_calls = 0

    def covers(self, cfg: CycleConfig, walls, shapes=()) -> bool:
        """True when the compiled cycle computes this controller on this scene."""
        return cfg.controller in CONTROLLER_CODES and pack_scene(walls, shapes) is not None

    def _prepare(self, cfg: CycleConfig, walls, shapes) -> None:
        if cfg is not self._cfg:
            self._cfg = cfg
            self._P = pack_config_array(cfg) if cfg.controller in CONTROLLER_CODES else None
        self._walls, self._shapes = walls, shapes
        packed = pack_scene(walls, shapes, arrays=True) if self._P is not None else None
        if packed is None:
            self._call = self._step = None
            return
        self._W, self._S, self._E = packed
        arrays = (self._P, *packed)
        self._call = _entry(self._k.cycle_flat, arrays + (0.0,) * 10)
        self._step = _entry(self._k.step_flat, arrays + (np.zeros(_est.N_STATE), True)
                            + (0.0,) * 7)

    def __call__(self, cfg: CycleConfig, walls, theta_b, omega_b, force_n, shapes=(),
                 t_s: float = 0.0, memory: object = None) -> CycleResult:
        if cfg is not self._cfg or walls is not self._walls or shapes is not self._shapes:
            self._prepare(cfg, walls, shapes)
        call = self._call
        if call is None:
            self.python_calls += 1
            return compute_cycle(cfg, walls, theta_b, omega_b, force_n, shapes, t_s, memory)
        self.compiled_calls += 1
        b0, b1, b2, b3 = theta_b
        w0, w1, w2, w3 = omega_b
        fx, fy = force_n
        return result_of(cfg, call(self._P, self._W, self._S, self._E, b0, b1, b2, b3, w0, w1,
                                   w2, w3, fx, fy), memory)

    def step(self, cfg: CycleConfig, walls, shapes, est, update: bool, theta_b, force_n,
             t_s: float, memory: object = None) -> CycleResult | None:
        """The sensor check, the velocity estimate (``update``: the sample is new) and the
        cycle in one compiled call where the cycle covers the scene and the controller, else
        the same in Python. None (the estimator untouched) when the data is not finite, as
        :func:`sensor_finite` decides."""
        if cfg is not self._cfg or walls is not self._walls or shapes is not self._shapes:
            self._prepare(cfg, walls, shapes)
        fn = self._step
        if fn is None:
            if not sensor_finite(theta_b, force_n):
                return None
            if update:
                est.update(t_s, theta_b)
            self.python_calls += 1
            return compute_cycle(cfg, walls, theta_b, est.velocity, force_n, shapes, t_s,
                                 memory)
        self.compiled_calls += 1
        b0, b1, b2, b3 = theta_b
        fx, fy = force_n
        r, _v = fn(self._P, self._W, self._S, self._E, est.X, update, t_s, b0, b1, b2, b3, fx,
                   fy)
        return None if r[0] == 4 else result_of(cfg, r, memory)


def warm_up() -> None:
    """Compile (or load from numba's cache) the compiled cycle's kernels now, not in the first
    armed cycle."""
    jit.warm_up([m for m in jit.KERNEL_MODULES if m.startswith("brakebench.control.kernels.")])


def compiled_functions() -> list:
    """The compiled entry points of the cycle (what :func:`brakebench.jit.compile_notice`
    checks numba's cache for)."""
    k = _kernels()
    return [k.cycle_flat, k.step_flat]


def cycle_function() -> CompiledCycle:
    """A warmed :class:`CompiledCycle` (what the loop calls when the engine is ``compiled``)."""
    warm_up()
    return CompiledCycle()


#: how the loop computes a cycle: ``python`` (:func:`compute_cycle`: the kernels interpreted),
#: ``compiled`` (:class:`CompiledCycle`: the same kernels through numba) or ``auto``
CYCLE_ENGINES = ENGINES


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
