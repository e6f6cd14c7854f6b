"""The control cycle compiled with numba: :func:`brakebench.control.cycle.compute_cycle` for
the memoryless controllers (``passive``, ``approximation``, ``coercive``) on a scene of walls,
circles and polygons.

The same formulas, in the same order, as the pure-Python path (the kernels are in
:mod:`.jitmath`), compiled once per machine (numba's on-disk cache;
``python -m brakebench.control.jitcycle`` fills it, ``make install`` runs that) and called once
per cycle. It exists for the cost of a cycle after a wake-up, when the Python cycle's code and
data must come back through cold caches (figures: docs/control.md, "The compiled cycle").

Not bit-identical to the Python path: ``math.hypot`` is CPython's own correctly-rounded
algorithm in Python and the C library's in numba, which may differ in the last bit (sin, cos,
atan2, sqrt and the float ``%`` are the same C functions, or the same algorithm, in both).
``tests/integration/test_jitcycle.py`` checks agreement to :data:`REL_TOL`. A decision can therefore
differ only where a quantity computed with ``hypot`` lies within one rounding of its
threshold: the loop-closure tolerance, the singular-pose test, ``hand_force_eps_n``,
``handle_speed_eps_m_per_s``. Lockstep runs keep the Python path (their logs are bit-identical
on every machine); :func:`brakebench.control.cycle.resolve_cycle_engine` chooses.

:class:`CompiledCycle` is a drop-in for ``compute_cycle`` (same arguments, same
:class:`~brakebench.control.cycle.CycleResult`); it hands a scene with a guide, or a
controller with a memory (``smooth``, ``pathfollow``), to the Python path.
"""

from __future__ import annotations

import math

import numpy as np

from .cycle import CONTROL_FUNCTIONS, CycleConfig, CycleResult, compute_cycle, sensor_finite
from .estimator import VelocityFilter
from .experiment import Wall
from .jitmath import (
    N_EST,
    N_PARAMS,
    X_ADT,
    X_KIND,
    X_V,
    X_WC,
    available,
    cycle,
    estimate_into,
    numba,
    step,
)
from .kinematics import SINGULAR_RTOL
from .passive import Decision
from .shapes import Circle, Polygon

__all__ = ["ESTIMATOR_KINDS", "REL_TOL", "CompiledCycle", "CompiledEstimator", "available",
           "cycle", "cycle_function", "entry_point", "warm_up"]

#: agreement of every float of a compiled cycle with the Python one (relative; absolute on
#: the scale of the quantity near zero), from ``hypot``'s last-bit difference propagated
#: through the force map and the controllers
REL_TOL = 1e-9

CONTROLLER_CODES = {"passive": 0.0, "approximation": 1.0, "coercive": 2.0}
assert set(CONTROLLER_CODES) == set(CONTROL_FUNCTIONS)
MODES = ("free", "exact", "approx", "active", "coercive", "passive")


def pack_params(cfg: CycleConfig) -> np.ndarray:
    """The ``P`` array of a cycle configuration with a memoryless controller."""
    d, p = cfg.design, cfg.params
    return np.array([*d.l_m, *d.k, cfg.closure_tol_m, *p.tau_max_nm, p.stick_speed_rad_per_s,
                     p.hand_torque_eps_nm, p.hand_force_eps_n, p.handle_speed_eps_m_per_s,
                     *cfg.torque_constant_nm_per_a, *cfg.current_max_a,
                     CONTROLLER_CODES[cfg.controller], SINGULAR_RTOL], dtype=np.float64)


def pack_walls(walls) -> np.ndarray | None:
    """The ``W`` array of a scene's walls (None if an element is not a :class:`Wall`)."""
    rows = []
    for w in walls:
        if type(w) is not Wall:
            return None
        rows.append((*w.point_m, *w.normal, w.stiffness_n_per_m, w.damping_ns_per_m))
    return np.array(rows, dtype=np.float64).reshape(-1, 6)


def pack_shapes(shapes) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``S`` and ``E`` arrays of a scene's circles and polygons (None if it has another
    shape: a guide)."""
    rows, edges = [], []
    for s in shapes:
        if type(s) is not Circle and type(s) is not Polygon:
            return None
        obstacle = 1.0 if s.side == "outside" else 0.0
        if type(s) is Circle:
            rows.append((1.0, obstacle, s.stiffness_n_per_m, s.damping_ns_per_m, *s.center_m,
                         s.radius_m, 0.0, 0.0))
        elif type(s) is Polygon:
            rows.append((2.0, obstacle, s.stiffness_n_per_m, s.damping_ns_per_m, len(edges),
                         len(s.edges), *s.bound))
            edges.extend(s.edges)
    return (np.array(rows, dtype=np.float64).reshape(-1, 9),
            np.array(edges, dtype=np.float64).reshape(-1, 7))


def pack_scene(walls, shapes) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``W``, ``S``, ``E`` of a scene, or None where the compiled cycle does not cover it."""
    w, s = pack_walls(walls), pack_shapes(shapes)
    return None if w is None or s is None else (w, *s)


_BAD = Decision((0.0,) * 4, 0.0, 0.0, math.nan, 0, (False,) * 4, False, "singular")
_NAN2 = (math.nan, math.nan)
_ZERO2 = (0.0, 0.0)
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


#: the velocity filters :class:`CompiledEstimator` computes (``window`` keeps its history in
#: Python: :class:`~brakebench.control.estimator.VelocityEstimator`)
ESTIMATOR_KINDS = ("diff", "lowpass")


class CompiledEstimator:
    """:class:`~brakebench.control.estimator.VelocityEstimator` for four channels and the
    ``diff`` and ``lowpass`` filters, its state in one float64 array that the compiled step
    (:meth:`CompiledCycle.step`) updates in place. The same operations in the same order as the
    Python estimator (``tests/integration/test_jitcycle.py`` checks them bit for bit)."""

    __slots__ = ("cfg", "n", "X")

    def __init__(self, cfg: VelocityFilter | None = None, n: int = 4):
        self.cfg = cfg or VelocityFilter()
        if self.cfg.kind not in ESTIMATOR_KINDS or n != 4:
            raise ValueError(f"CompiledEstimator: four channels and a filter of "
                             f"{list(ESTIMATOR_KINDS)}, got {n} and {self.cfg.kind!r}")
        self.n = n
        self.X = np.zeros(N_EST)
        self.reset()

    def reset(self) -> None:
        X = self.X
        X[:] = 0.0
        X[X_KIND] = 1.0 if self.cfg.kind == "lowpass" else 0.0
        X[X_WC] = -2.0 * math.pi * self.cfg.cutoff_hz
        X[X_ADT] = math.nan

    @property
    def velocity(self) -> list[float]:
        return self.X[X_V:X_V + 4].tolist()

    def update(self, t_s: float, angles) -> list[float] | None:
        b0, b1, b2, b3 = angles
        if not estimate_into(self.X, t_s, b0, b1, b2, b3):
            return None
        return self.velocity


class CompiledCycle:
    """``compute_cycle`` with the compiled cycle where it covers the scene and the controller.

    One per caller (it keeps the packed configuration and scene of the last call, recognised
    by identity: the loop replaces its walls and shapes tuples, never mutates them).
    :attr:`compiled_calls` and :attr:`python_calls` count which path ran."""

    def __init__(self) -> None:
        if numba is None:
            raise RuntimeError("the compiled cycle needs numba, which is not installed")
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
            self._P = pack_params(cfg) if cfg.controller in CONTROLLER_CODES else None
        self._walls, self._shapes = walls, shapes
        packed = pack_scene(walls, shapes) if self._P is not None else None
        if packed is None:
            self._call = self._step = None
            return
        self._W, self._S, self._E = packed
        self._call = entry_point(self._P, *packed)
        self._step = step_entry_point(self._P, *packed)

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
                                   w2, w3, fx, fy))

    def step(self, cfg: CycleConfig, walls, shapes, est: CompiledEstimator, update: bool,
             theta_b, force_n, t_s: float, memory: object = None) -> CycleResult | None:
        """The sensor check, the velocity estimate (``update``: the sample is new) and the
        cycle in one compiled call where the cycle covers the scene and the controller, else
        the same in Python. None (the estimator untouched) when the data is not finite, as
        :func:`~brakebench.control.cycle.sensor_finite` decides."""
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
        r = fn(self._P, self._W, self._S, self._E, est.X, update, t_s, b0, b1, b2, b3, fx, fy)
        return None if r[0] == 4 else result_of(cfg, r)


def entry_point(P, W, S, E):
    """What to call for :func:`cycle` on these arrays: the compiled overload's own entry point
    where one matches their types exactly, else the dispatcher (which compiles one).

    The dispatcher looks the overload up from the argument types on every call (~0.6 µs of a
    cycle); the arrays' types are fixed per scene, so the loop looks it up once. The entry point
    checks nothing about an array's type (a 2-D array given for a 1-D one would be misread),
    hence the exact match; its float arguments accept any real number, as the dispatcher's
    float64 overload does."""
    sig = tuple(numba.typeof(a) for a in (P, W, S, E)) + (numba.float64,) * 10
    ov = cycle.overloads.get(sig)
    return ov.entry_point if ov is not None else cycle


def step_entry_point(P, W, S, E):
    """:func:`entry_point` for :func:`~brakebench.control.jitmath.step`."""
    sig = (tuple(numba.typeof(a) for a in (P, W, S, E, np.zeros(N_EST))) + (numba.boolean,)
           + (numba.float64,) * 7)
    ov = step.overloads.get(sig)
    return ov.entry_point if ov is not None else step


_new = tuple.__new__  # a NamedTuple from a tuple without its __new__'s argument handling
assert len(CycleResult._fields) == 11 and len(Decision._fields) == 9  # what result_of fills


def result_of(cfg: CycleConfig, r: tuple) -> CycleResult:
    """The :class:`CycleResult` of the tuple :func:`cycle` returns."""
    status = r[0]
    if status == 0:
        return _new(CycleResult, (r[1], r[2], r[3], r[4],
                                  _new(Decision, (r[5], r[6], r[7], r[8], r[9], r[10], r[11],
                                                  MODES[r[12]], r[13])),
                                  r[14], True, "", r[15], (r[16], r[17]), None))
    if status == 3:
        return CycleResult(_NAN2, _NAN2, _ZERO2, 0.0, _BAD, _ZERO4, False,
                           "non-finite sensor data or velocity estimate")
    if status == 1:
        return CycleResult(r[1], _ZERO2, _ZERO2, 0.0, _BAD, _ZERO4, False,
                           f"encoders inconsistent: loop-closure error {r[18] * 1e3:.1f} mm "
                           f"(> {cfg.closure_tol_m * 1e3:g} mm; a frozen or slipping encoder?)",
                           r[15])
    return CycleResult(r[1], _ZERO2, _ZERO2, 0.0, _BAD, _ZERO4, False,
                       "singular pose: the force map is undefined", r[15])


def cycle_function():
    """A warmed :class:`CompiledCycle` (what the loop calls when the engine is ``compiled``)."""
    warm_up()
    return CompiledCycle()


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`cycle` now, not in the first armed cycle."""
    if numba is None:
        return
    P = np.zeros(N_PARAMS)
    P[:5] = (0.3, 0.2, 0.124, 0.291, 0.3)
    P[5:9] = 1.0
    P[9], P[18:26] = 1.0, 1.0
    W, S, E = np.zeros((1, 6)), np.zeros((0, 9)), np.zeros((0, 7))
    cycle(P, W, S, E, 1.0, 2.0, 0.5, -0.5, 0.1, -0.1, 0.0, 0.0, 1.0, 0.0)
    step(P, W, S, E, CompiledEstimator().X, True, 0.0, 1.0, 2.0, 0.5, -0.5, 1.0, 0.0)


if __name__ == "__main__":  # `python -m brakebench.control.jitcycle`: fill numba's cache
    import time as _time

    _t = _time.perf_counter()
    warm_up()
    print(f"brakebench.control.jitcycle: {'compiled' if available() else 'numba not installed'}"
          f" in {_time.perf_counter() - _t:.1f} s")
