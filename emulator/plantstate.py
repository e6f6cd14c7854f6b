"""The plant's values and its start: what :class:`brakebench.emulator.plant.Plant` steps.

* :class:`PlantConfig` (fidelity, integrator, brake lag, sensor options, engine) and
  :class:`PlantCommand` (the coil currents);
* :class:`PlantState`, an immutable value, with :class:`Kin`, the kinematics at its pose;
* :func:`params` and :func:`pieces`, the constants and the hand's piece table as the step
  kernel (:mod:`brakebench.emulator.kernels.plant`) takes them;
* :func:`start_pose` and :func:`check_start`: the working-mode pose a plant starts from, and
  the refusal of a start it could not step from.

:mod:`brakebench.emulator.plant` re-exports every name here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from brakebench.control import kinematics as K
from brakebench.control.design import Design
from brakebench.control.experiment import Fidelity
from brakebench.control.model.enums import INTEGRATORS, RESOLVED_ENGINES

from brakebench import jit

_K = jit.interpreted("brakebench.emulator.kernels.plant")
_PK = jit.interpreted("brakebench.emulator.kernels.plantkin")
_CK = jit.interpreted("brakebench.control.kernels.kin")

#: ``python``: the Python step (:meth:`brakebench.emulator.plant.Plant.step`); ``compiled``:
#: the same rigid step compiled with numba (:mod:`brakebench.emulator.kernels.plant`; implicit
#: friction only, else the Python step runs).
ENGINES = RESOLVED_ENGINES
DEFAULT_START_M = (0.28, 0.12)
#: Smallest 1 - |cos| of the closure triangle at A accepted after a step (parallel singularity).
CLOSURE_MARGIN = _K.CLOSURE_MARGIN
#: Mechanical stops: |sin theta3|, |sin theta4| never drop below this (about 0.06 degrees).
STOP_SIN = _K.STOP_SIN


class Kin(NamedTuple):
    """Kinematic quantities at one pose q = (theta1, theta2); all plain floats
    (:func:`brakebench.emulator.kernels.plantkin.kin_at`).

    ``a`` holds the rows of A = M J_G (4x2): brake-shaft velocity omega_B = A q_dot. ``g3``,
    ``g4`` are rows 3, 4 of J_G (theta3_dot, theta4_dot per q_dot); ``j`` is J (p_dot = J q_dot)
    row-major; ``px, py`` the handle; ``ax, ay``, ``bx, by`` the pins A and B.
    """

    theta3: float
    theta4: float
    px: float
    py: float
    ax: float  # pin A (end of link 1)
    ay: float
    bx: float
    by: float
    c13: float
    s13: float
    c24: float
    s24: float
    D: float  # l3 l4 sin(phi3 - phi4): zero when links 3, 4 are collinear
    g3: tuple[float, float]
    g4: tuple[float, float]
    j: tuple[float, float, float, float]
    a: tuple[tuple[float, float], ...]


_kin = Kin._make


def params(design: Design, config: PlantConfig | None = None, hand=None) -> tuple[float, ...]:
    """The plant's constants as the step kernel takes them (``kernels.plant``: ``params``);
    ``hand``: its trajectory (:func:`.hand.trajectory`) or None."""
    lim, pp = design.limits, design.plant
    config = config or PlantConfig()
    return tuple(float(v) for v in (
        *design.l_m, *design.k, *pp.link_mass_kg, pp.handle_mass_kg,
        *pp.brake_rotor_inertia_kgm2, *pp.joint_viscous_nms_per_rad,
        *lim.brake_torque_constant_nm_per_a, *lim.brake_torque_max_nm,
        1.0 if config.fidelity.brake_lag else 0.0, config.brake_time_constant_s,
        0.0 if hand is None else 1.0,
        0.0 if hand is None else hand.stiffness_n_per_m,
        0.0 if hand is None else hand.damping_ns_per_m))


def pieces(traj) -> np.ndarray | None:
    """The hand's piece table for the compiled ``advance`` (the rows of
    :mod:`brakebench.emulator.kernels.hand`, then the still target after the script), or None
    for a hand without one: a recorded hand (its targets come from Python, one step at a time)
    or a script with a ``follow_path`` piece."""
    rows = getattr(traj, "rows", None)
    if rows is None or None in rows:
        return None
    return np.array(rows, dtype=np.float64).reshape(-1, _K.N_PIECE)


def brake_angles(design: Design, theta1: float, theta2: float, theta3: float, theta4: float
                 ) -> tuple[float, float, float, float]:
    """theta_B = M Phi (``brakebench.control.kernels.kin.brake_angles``) for one pose."""
    return _CK.brake_angles(design.k, (theta1, theta2, theta3, theta4))


@dataclass(frozen=True, slots=True)
class PlantConfig:
    fidelity: Fidelity = field(default_factory=Fidelity)
    integrator: str = "implicit"
    brake_time_constant_s: float = 0.005
    karnopp_band_rad_per_s: float = 1e-3
    force_bias_n: tuple[float, float] = (0.0, 0.0)
    force_noise_n: float = 0.05  # standard deviation per axis when sensor_noise is on
    force_resolution_n: float = 0.0  # 0: no force quantisation
    engine: str = "python"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine: must be one of {list(ENGINES)}, got {self.engine!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(
                f"integrator: must be one of {list(INTEGRATORS)}, got {self.integrator!r}"
            )
        if not self.brake_time_constant_s > 0:
            raise ValueError("brake_time_constant_s: must be > 0 s")


@dataclass(frozen=True, slots=True)
class PlantCommand:
    """Amplifier output: the current each brake coil gets [A] (magnitudes)."""

    current_a: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


class PlantState(NamedTuple):
    """Immutable plant state. A NamedTuple rather than a frozen dataclass: the plant creates
    one per step and a 13-field frozen dataclass costs ~5 us to build, a quarter of a step."""

    t_s: float
    q: tuple[float, float]  # theta1, theta2 [rad]
    v: tuple[float, float]  # their rates [rad/s]
    assembly: float  # closure branch (+1 / -1), fixed at start
    kin: Kin  # kinematics at q
    torque_nm: tuple[float, float, float, float]  # brake torque capacity now
    hand_force_n: tuple[float, float]  # force of the hand on the handle
    omega_b: tuple[float, float, float, float]  # brake-shaft velocities [rad/s]
    limit_hits: int = 0
    steps: int = 0
    bend: tuple[float, float] = (1.0, 1.0)  # signs of sin(theta3), sin(theta4): working mode
    m: tuple[float, float, float] | None = None  # M(q) cache (M00, M01, M11); None: recompute

    @property
    def position_m(self) -> tuple[float, float]:
        return (self.kin.px, self.kin.py)

    @property
    def theta(self) -> tuple[float, float, float, float]:
        return (self.q[0], self.q[1], self.kin.theta3, self.kin.theta4)


def start_pose(design: Design, start_m) -> tuple[float, float, float, Kin]:
    """(theta1, theta2, assembly, kinematics) of the working-mode pose at ``start_m``.

    Raises ``ValueError`` naming ``start_m`` when the point is out of reach or when a step
    could not end there: closer to the parallel singularity than the plant's stop (closure
    margin 1 - |cos| below :data:`CLOSURE_MARGIN`) or past a mechanical stop (|sin theta3| or
    |sin theta4| below :data:`STOP_SIN`). There the force map and the inertia are (nearly)
    singular; the step would divide by (nearly) zero."""
    x, y = (float(v) for v in start_m)
    where = f"start_m: ({x!r}, {y!r}) m"
    pose = K.inverse_kinematics(design, np.asarray([(x, y)], dtype=float))
    if pose.status[0] != 0:  # named with the status words of `fme` and the API: serial_singular
        st = int(pose.status[0])
        words = ", ".join(f.name.lower() for f in K.Status if f and st & f)
        raise ValueError(f"{where} is not a working-mode pose of design {design.name!r}: "
                         f"{words} (status {st}); the plant cannot start there")
    th = pose.theta[0]
    assembly = float(K.assembly_sign(design, th[None, :])[0]) or 1.0
    P = params(design)
    cl = _PK.closure(P, float(th[0]), float(th[1]), assembly)
    margin = cl[4]
    if not margin >= CLOSURE_MARGIN:
        raise ValueError(f"{where} is too close to the parallel singularity of design "
                         f"{design.name!r}: closure margin 1 - |cos| = {max(margin, 0.0):.3g}, "
                         f"the plant needs at least {CLOSURE_MARGIN:g} (its stop); move the "
                         "start away from the singularity")
    c13, s13, c24, s24, _ = cl
    kin = _kin(_PK.kin_at(P, float(th[0]), float(th[1]), c13, s13, c24, s24))
    sin3, sin4 = abs(math.sin(kin.theta3)), abs(math.sin(kin.theta4))
    if not min(sin3, sin4) >= STOP_SIN:
        raise ValueError(f"{where} is at a mechanical stop of design {design.name!r} (links "
                         f"nearly folded: |sin theta3| = {sin3:.3g}, |sin theta4| = {sin4:.3g}, "
                         f"the plant needs at least {STOP_SIN:g}); move the start inward")
    return float(th[0]), float(th[1]), assembly, kin


def check_start(design: Design | str | dict, start_m, field: str = "hand.start_m") -> None:
    """:func:`start_pose` as a document check: ``ExperimentError`` naming ``field`` (what the
    service answers 422 with and ``brakebench run`` prints as one line before any process
    starts). ``design``: a :class:`Design`, a built-in name or file path, or a design object."""
    from brakebench.control.design import design_from_dict, load_design
    from brakebench.control.experiment import ExperimentError

    if not isinstance(design, Design):
        design = design_from_dict(design) if isinstance(design, dict) else load_design(design)
    try:
        start_pose(design, start_m)
    except ValueError as exc:
        raise ExperimentError(field, str(exc).split(": ", 1)[-1]) from None
