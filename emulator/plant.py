"""The rig as a pure function: ``Plant.step(state, command, dt) -> state``.

Time is passed in, never read from a clock; a :class:`Plant` holds only constants (design,
hand trajectory, configuration), a :class:`PlantState` is an immutable value, so the same
seed, script and commands give bit-identical trajectories.

Fidelity (:class:`brakebench.control.experiment.Fidelity`):

* ``kinematic`` - the handle follows the hand target exactly (inverse kinematics each step);
  the force sensor reads the press plus the (quasi-static) reaction of the slipping brakes.
  For FME maps and UI demos; costs one IK per step.
* ``rigid`` - 2-DOF closed-chain dynamics (:mod:`brakebench.emulator.dynamics`), brakes with dry
  friction (:mod:`brakebench.emulator.friction`), the hand as an impedance
  (:mod:`brakebench.emulator.hand`).
  Options: ``brake_lag`` (first-order lag of the brake torque,
  ``PlantConfig.brake_time_constant_s``), ``encoder_quantisation`` and ``sensor_noise``
  (:mod:`brakebench.emulator.sensors`).

One rigid step (semi-implicit Euler, all stiff parts implicit):

1. brake torque capacity T_i = min(k_t,i |I_i|, T_max,i), optionally lagged (exact
   discretisation of the first-order lag);
2. H = M + dt C + dt (B_h + dt K_h) J^T J (hand impedance implicit, linearised p(q+dt v));
   v_f = H^-1 (M v + dt J^T (K_h (x_t - p) + B_h v_t + press));
3. friction: the implicit set-valued solve (default, ``integrator="implicit"``) or explicit
   Karnopp (``integrator="karnopp"``);
4. q <- q + dt v; links 3, 4 must still close and both chains stay bent to their working-mode
   side (mechanical stops at the reach boundary, |sin theta3|, |sin theta4| >= STOP_SIN); else
   the step is refused and v = 0 (an inelastic stop, counted in ``limit_hits``);
5. v is rescaled so that 1/2 v^T M v is the same under M(q_new) as under M(q_old): the change
   of inertia with pose does no work (the role of the Coriolis terms, which are not modelled).
   With the hand released every step therefore satisfies T_new <= T_old (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from brakebench.control import kinematics as K
from brakebench.control.design import Design
from brakebench.control.experiment import Fidelity, HandScript, RecordedHand

from . import kin as kn
from .dynamics import damping_matrix, energy, mass_matrix
from .friction import _solve2, implicit_friction, karnopp_limit, karnopp_torques, solvable
from .hand import trajectory

INTEGRATORS = ("implicit", "karnopp")
#: ``python``: the step below; ``compiled``: the same rigid step compiled with numba
#: (:mod:`brakebench.emulator.jitplant`; implicit friction only, else the Python step runs).
ENGINES = ("python", "compiled")
DEFAULT_START_M = (0.28, 0.12)
#: Smallest 1 - |cos| of the closure triangle at A accepted after a step (parallel singularity).
CLOSURE_MARGIN = 1e-9
#: Mechanical stops: |sin theta3|, |sin theta4| never drop below this (about 0.06 degrees).
STOP_SIN = 1e-3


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
    kin: kn.Kin  # kinematics at q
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


def start_pose(design: Design, start_m) -> tuple[float, float, float, kn.Kin]:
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
    cl = kn.closure(design.l_m, float(th[0]), float(th[1]), assembly)
    margin = -1.0 if cl is None else cl[4]
    if not margin >= CLOSURE_MARGIN:
        raise ValueError(f"{where} is too close to the parallel singularity of design "
                         f"{design.name!r}: closure margin 1 - |cos| = {max(margin, 0.0):.3g}, "
                         f"the plant needs at least {CLOSURE_MARGIN:g} (its stop); move the "
                         "start away from the singularity")
    c13, s13, c24, s24, _ = cl
    kin = kn.kin_at(design, float(th[0]), float(th[1]), c13, s13, c24, s24)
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


class Plant:
    """Constants of one emulated rig. Methods are pure."""

    def __init__(
        self, design: Design, hand: HandScript | RecordedHand | None = None,
        config: PlantConfig | None = None,
    ):
        self.design = design
        self.config = config or PlantConfig()
        self.hand = trajectory(hand) if hand is not None else None
        lim = design.limits
        self._kt = lim.brake_torque_constant_nm_per_a
        self._tmax = lim.brake_torque_max_nm
        self.kinematic = self.config.fidelity.level == "kinematic"
        self.lag = self.config.fidelity.brake_lag
        self._jit = None
        if (self.config.engine == "compiled" and not self.kinematic
                and self.config.integrator == "implicit"):
            from . import jitplant

            if not jitplant.available():
                raise ValueError("engine: 'compiled' needs numba, which is not installed")
            no_pieces = np.empty((0, jitplant.N_PIECE))
            pc = no_pieces if self.hand is None else jitplant.pieces(self.hand)
            self._no_pieces = no_pieces
            self._jit = (jitplant.advance, jitplant.params(design, self.config, self.hand),
                         np.empty(jitplant.N_STATE), np.zeros(jitplant.N_INPUT),
                         np.zeros(jitplant.N_OUT), pc)
            self._catch_up = jitplant.catch_up
            self._catch_up_entry = None
            self._entry_point = jitplant.entry_point
            self._save = np.empty(jitplant.N_SAVE)
            self._res = np.zeros(jitplant.N_RES + jitplant.N_SENSE)
            self._sense = self._res[jitplant.N_RES:]  # a view: what catch_up's sense wrote
        self._jit_last: PlantState | None = None
        #: the compiled engine knows the hand's targets: :meth:`catch_up` applies
        self.can_catch_up = self._jit is not None and self._jit[5] is not None

    @property
    def engine(self) -> str:
        """The engine that runs :meth:`step`: ``compiled`` only where it applies."""
        return "compiled" if self._jit is not None else "python"

    # -- set-up ---------------------------------------------------------------------------
    def initial_state(self, start_m: tuple[float, float] | None = None) -> PlantState:
        """At rest at ``start_m`` (default: the hand script's start, else DEFAULT_START_M).
        A start the plant could not step from (:func:`start_pose`) raises ``ValueError``."""
        if start_m is None:
            start_m = self.hand.script.start_m if self.hand is not None else DEFAULT_START_M
        th0, th1, assembly, kin = start_pose(self.design, start_m)
        bend = (math.copysign(1.0, math.sin(kin.theta3)), math.copysign(1.0, math.sin(kin.theta4)))
        th = (th0, th1)
        return PlantState(
            0.0,
            (float(th[0]), float(th[1])),
            (0.0, 0.0),
            assembly,
            kin,
            (0.0, 0.0, 0.0, 0.0),
            (0.0, 0.0),
            (0.0, 0.0, 0.0, 0.0),
            bend=bend,
        )

    # -- helpers --------------------------------------------------------------------------
    def torque_capacity(self, current_a) -> tuple[float, float, float, float]:
        """Brake torque [N m] for coil currents [A]: proportional, saturating, magnitude only.

        A NaN or infinite current is refused: min() would pass a NaN through, and with the
        brake lag that NaN would stay in the torque state for good.
        """
        if not all(map(math.isfinite, current_a)):
            raise ValueError(f"command.current_a: must be finite amperes, got {current_a!r}")
        return tuple(
            min(kt * abs(i), tm) for kt, i, tm in zip(self._kt, current_a, self._tmax, strict=True)
        )  # type: ignore[return-value]

    def kinetic_energy(self, state: PlantState) -> float:
        m = state.m if state.m is not None else mass_matrix(self.design, state.kin)
        return energy(m, state.v[0], state.v[1])

    def _torques(self, state: PlantState, command: PlantCommand, dt: float):
        target = self.torque_capacity(command.current_a)
        if not self.lag:
            return target
        alpha = -math.expm1(-dt / self.config.brake_time_constant_s)
        return tuple(t0 + (t1 - t0) * alpha for t0, t1 in zip(state.torque_nm, target, strict=True))

    # -- the step -------------------------------------------------------------------------
    def rest_step(self, s: PlantState, command: PlantCommand, dt: float) -> PlantState | None:
        """:meth:`step` for a plant with no hand whose handle is at rest, or None otherwise.

        With no hand nothing pushes the handle, so at rest the brakes have nothing to resist
        and only time and the brake torque (its lag, if modelled) change. Equal, field by field,
        to what :meth:`step` returns (tested); it costs ~1 us instead of ~30 us, which is what
        keeps an idle realtime emulator cheap.
        """
        if self.hand is not None or s.v[0] != 0.0 or s.v[1] != 0.0:
            return None
        return s._replace(t_s=s.t_s + dt, torque_nm=self._torques(s, command, dt),
                          hand_force_n=(0.0, 0.0), omega_b=(0.0, 0.0, 0.0, 0.0),
                          v=(0.0, 0.0), steps=s.steps + 1)

    def step(self, state: PlantState, command: PlantCommand, dt: float) -> PlantState:
        if not dt > 0:
            raise ValueError(f"dt: must be > 0 s, got {dt!r}")
        if self.kinematic:
            return self._step_kinematic(state, command, dt)
        if self._jit is not None:
            return self._advance_compiled(state, command, dt, 1)
        return self._step_rigid(state, command, dt)

    def advance(self, state: PlantState, command: PlantCommand, dt: float, n: int) -> PlantState:
        """``n`` steps of :meth:`step` with one command: what a realtime catch-up runs.

        The compiled engine does all ``n`` in one call (the hand's target too, for the hand
        pieces it knows); the Python engine loops over :meth:`step`.
        """
        if self._jit is None or n <= 0:
            for _ in range(n):
                state = self.step(state, command, dt)
            return state
        if not dt > 0:
            raise ValueError(f"dt: must be > 0 s, got {dt!r}")
        return self._advance_compiled(state, command, dt, n)

    def _advance_compiled(self, s: PlantState, command: PlantCommand, dt: float, n: int
                          ) -> PlantState:
        fn, P, S, inp, out, pc = self._jit
        if s is not self._jit_last:  # S holds the last state this returned, else pack it
            self.load(s)
        c0, c1, c2, c3 = command.current_a
        # item by item: a slice assignment from a tuple builds an array first (~4x the cost)
        inp[0] = dt
        inp[1] = c0
        inp[2] = c1
        inp[3] = c2
        inp[4] = c3
        if pc is not None:
            done = fn(P, S, inp, out, n, pc)
        else:  # a hand piece the compiled step does not evaluate: its target from Python
            inp[5:] = (0.0,) * 6
            done = 0
            for _ in range(n):
                if self.hand is not None:
                    tg = self.hand.at(S[0] + dt)
                    inp[5:] = (tg.x_m, tg.y_m, tg.vx_m_per_s, tg.vy_m_per_s, *tg.press_n)
                if fn(P, S, inp, out, 1, self._no_pieces) < 1:
                    break
                done += 1
        if done < n:  # a non-finite current or result: the Python step says what it always did
            self._jit_last = None
            for _ in range(n):
                s = self._step_rigid(s, command, dt)
            return s
        return self.state_from_out(s)

    # -- the compiled engine's arrays, for a realtime catch-up in one call ------------------
    def holds(self, s: PlantState) -> bool:
        """The compiled engine's arrays hold ``s`` (the last state this plant returned)."""
        return s is self._jit_last

    def load(self, s: PlantState) -> None:
        """Put ``s`` in the compiled engine's state array."""
        m = s.m
        self._jit[2][:] = (s.t_s, s.q[0], s.q[1], s.v[0], s.v[1], s.assembly, s.bend[0],
                           s.bend[1], *s.torque_nm, s.limit_hits, s.steps,
                           0.0 if m is None else 1.0, *(m or (0.0, 0.0, 0.0)))
        self._jit_last = None

    def catch_up(self, current_a, wall_s: float, trip_at_s: float, late_after_s: float,
                 dt: float, coarse_s: float) -> np.ndarray:
        """:func:`.jitplant.catch_up` from the state the arrays hold, with the coil currents
        ``current_a``; returns its ``res`` array (a view, overwritten by the next call). The
        state it leaves is :meth:`state_from_out` of the state before the call."""
        _, P, S, inp, out, pc = self._jit
        c0, c1, c2, c3 = current_a
        inp[1] = c0
        inp[2] = c1
        inp[3] = c2
        inp[4] = c3
        res = self._res
        if self._catch_up_entry is not None:
            self._catch_up_entry(P, S, inp, out, pc, wall_s, trip_at_s, late_after_s, dt,
                                 coarse_s, self._save, res)
        else:  # the dispatcher once, then the compiled overload's own entry point
            args = (P, S, inp, out, pc, wall_s, trip_at_s, late_after_s, dt, coarse_s,
                    self._save, res)
            self._catch_up(*args)
            self._catch_up_entry = self._entry_point(self._catch_up, args)
        if res[0] != 0.0:
            self._jit_last = None  # the arrays hold a newer state than any returned
        return res

    def catch_up_arrays(self) -> tuple:
        """The compiled engine's arrays as :func:`.jitplant.catch_up` takes them: params,
        state, input, output, hand pieces, save, res."""
        _, P, S, inp, out, pc = self._jit
        return P, S, inp, out, pc, self._save, self._res

    def forget_returned(self) -> None:
        """The arrays have moved past every state returned (a catch-up outside
        :meth:`catch_up` ran steps)."""
        self._jit_last = None

    def sense_array(self) -> np.ndarray:
        """The array :meth:`sensed` reads (overwritten by every :meth:`catch_up`)."""
        return self._sense

    def sensed(self) -> list[float]:
        """What the last :meth:`catch_up` read off its final state for the sensors
        (:func:`.jitplant.sense`: brake-shaft angles, hand force, coil currents, plant time)."""
        return self._sense.tolist()

    def state_from_out(self, s: PlantState) -> PlantState:
        """The state the compiled engine's arrays hold after stepping from ``s`` (whose
        closure branch and working mode it keeps)."""
        o = self._jit[4].tolist()
        k = o[21:]
        kin = kn.Kin(*k[:13], (k[13], k[14]), (k[15], k[16]), (k[17], k[18], k[19], k[20]),
                     ((k[21], k[22]), (k[23], k[24]), (k[25], k[26]), (k[27], k[28])))
        st = PlantState(o[1], (o[2], o[3]), (o[4], o[5]), s.assembly, kin,
                        (o[6], o[7], o[8], o[9]), (o[10], o[11]), (o[12], o[13], o[14], o[15]),
                        int(o[16]), int(o[17]), s.bend, (o[18], o[19], o[20]))
        self._jit_last = st
        return st

    def _step_rigid(self, s: PlantState, command: PlantCommand, dt: float) -> PlantState:
        d = self.design
        kin = s.kin
        torque = self._torques(s, command, dt)
        m = s.m if s.m is not None else mass_matrix(d, kin)
        cd = damping_matrix(d, kin)
        v0, v1 = s.v
        j00, j01, j10, j11 = kin.j
        h00, h01, h11 = m[0] + dt * cd[0], m[1] + dt * cd[1], m[2] + dt * cd[2]
        r0 = m[0] * v0 + m[1] * v1
        r1 = m[1] * v0 + m[2] * v1
        t1 = s.t_s + dt
        if self.hand is not None:
            tg = self.hand.at(t1)
            kh, bh = self.hand.stiffness_n_per_m, self.hand.damping_ns_per_m
            fx = kh * (tg.x_m - kin.px) + bh * tg.vx_m_per_s + tg.press_n[0]
            fy = kh * (tg.y_m - kin.py) + bh * tg.vy_m_per_s + tg.press_n[1]
            w = dt * (bh + dt * kh)
            h00 += w * (j00 * j00 + j10 * j10)
            h01 += w * (j00 * j01 + j10 * j11)
            h11 += w * (j01 * j01 + j11 * j11)
            r0 += dt * (j00 * fx + j10 * fy)
            r1 += dt * (j01 * fx + j11 * fy)
        else:
            kh = bh = fx = fy = 0.0
        if not solvable(h00, h01, h11):  # a singular or non-finite inertia: refused, a stop
            return PlantState(t1, s.q, (0.0, 0.0), s.assembly, kin, torque, (fx, fy),
                              (0.0, 0.0, 0.0, 0.0), s.limit_hits + 1, s.steps + 1, s.bend, m)
        vf = _solve2(h00, h01, h11, r0, r1)
        a = kin.a
        if self.config.integrator == "implicit":
            nv = implicit_friction((h00, h01, h11), vf, a, [dt * t for t in torque])
        else:
            tau_ext = []
            for ax, ay in a:
                gx, gy = _solve2(h00, h01, h11, ax, ay)
                tau_ext.append((ax * vf[0] + ay * vf[1]) / (dt * (ax * gx + ay * gy)))
            tau = karnopp_torques(s.omega_b, torque, tau_ext, self.config.karnopp_band_rad_per_s)
            gx = sum(ai[0] * ti for ai, ti in zip(a, tau, strict=True))
            gy = sum(ai[1] * ti for ai, ti in zip(a, tau, strict=True))
            dv = karnopp_limit(h00, h01, h11, vf, _solve2(h00, h01, h11, dt * gx, dt * gy))
            nv = (vf[0] + dv[0], vf[1] + dv[1])
        # hand force actually applied over the step (implicit: uses the end-of-step velocity)
        pvx, pvy = j00 * nv[0] + j01 * nv[1], j10 * nv[0] + j11 * nv[1]
        hand_f = (fx - (bh + dt * kh) * pvx, fy - (bh + dt * kh) * pvy)
        q0, q1 = s.q[0] + dt * nv[0], s.q[1] + dt * nv[1]
        cl = kn.closure(d.l_m, q0, q1, s.assembly)
        hits = s.limit_hits
        nk = None
        if cl is not None and cl[4] >= CLOSURE_MARGIN and math.isfinite(q0) and math.isfinite(q1):
            nk = kn.kin_at(d, q0, q1, *cl[:4])
            # mechanical stops keep both chains bent to their working-mode side: the handle
            # cannot pass through the reach boundary into the other working mode
            if (
                math.sin(nk.theta3) * s.bend[0] < STOP_SIN
                or math.sin(nk.theta4) * s.bend[1] < STOP_SIN
            ):
                nk = None
        if nk is None:  # inelastic stop: refuse the move, lose the kinetic energy
            return PlantState(
                t1,
                s.q,
                (0.0, 0.0),
                s.assembly,
                kin,
                torque,
                hand_f,
                (0.0, 0.0, 0.0, 0.0),
                hits + 1,
                s.steps + 1,
                s.bend,
                m,
            )
        e_old = energy(m, nv[0], nv[1])
        m_new = mass_matrix(d, nk)
        e_new = energy(m_new, nv[0], nv[1])
        if e_new > 0.0:
            scale = math.sqrt(e_old / e_new)
            nv = (nv[0] * scale, nv[1] * scale)
        omega = tuple(ax * nv[0] + ay * nv[1] for ax, ay in nk.a)
        return PlantState(
            t1,
            (q0, q1),
            nv,
            s.assembly,
            nk,
            torque,
            hand_f,
            omega,  # type: ignore[arg-type]
            hits,
            s.steps + 1,
            s.bend,
            m_new,
        )

    def _step_kinematic(self, s: PlantState, command: PlantCommand, dt: float) -> PlantState:
        d = self.design
        torque = self._torques(s, command, dt)
        t1 = s.t_s + dt
        if self.hand is None:
            return PlantState(
                t1,
                s.q,
                (0.0, 0.0),
                s.assembly,
                s.kin,
                torque,
                (0.0, 0.0),
                (0.0, 0.0, 0.0, 0.0),
                s.limit_hits,
                s.steps + 1,
                s.bend,
            )
        tg = self.hand.at(t1)
        ik = kn.inverse(d, tg.x_m, tg.y_m)
        if ik is None:  # target out of reach: the handle stops at the last reachable pose
            return PlantState(
                t1,
                s.q,
                (0.0, 0.0),
                s.assembly,
                s.kin,
                torque,
                tg.press_n,
                (0.0, 0.0, 0.0, 0.0),
                s.limit_hits + 1,
                s.steps + 1,
                s.bend,
            )
        th1, th2, c13, s13, c24, s24 = ik
        # keep theta1, theta2 continuous (IK returns them wrapped)
        th1 = s.q[0] + math.remainder(th1 - s.q[0], 2 * math.pi)
        th2 = s.q[1] + math.remainder(th2 - s.q[1], 2 * math.pi)
        nk = kn.kin_at(d, th1, th2, c13, s13, c24, s24)
        nv = ((th1 - s.q[0]) / dt, (th2 - s.q[1]) / dt)
        omega = tuple(ax * nv[0] + ay * nv[1] for ax, ay in nk.a)
        # quasi-static: the hand supplies the press and balances the slipping brakes (Eq. 1a)
        gx = gy = 0.0
        for (ax, ay), w, t in zip(nk.a, omega, torque, strict=True):
            if w != 0.0:
                tc = -math.copysign(t, w)
                gx += ax * tc
                gy += ay * tc
        j00, j01, j10, j11 = nk.j
        det = j00 * j11 - j01 * j10
        fx, fy = tg.press_n
        if det != 0.0:  # F_brake = J^-T tau_q; the hand pushes back with -F_brake
            fx -= (j11 * gx - j10 * gy) / det
            fy -= (-j01 * gx + j00 * gy) / det
        return PlantState(
            t1,
            (th1, th2),
            nv,
            s.assembly,
            nk,
            torque,
            (fx, fy),
            omega,  # type: ignore[arg-type]
            s.limit_hits,
            s.steps + 1,
            s.bend,
        )


def step(plant: Plant, state: PlantState, command: PlantCommand, dt: float) -> PlantState:
    """Functional spelling of :meth:`Plant.step`."""
    return plant.step(state, command, dt)
