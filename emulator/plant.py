"""The rig as a pure function: ``Plant.step(state, command, dt) -> state``.

Time is passed in, never read from a clock; a :class:`Plant` holds only constants (design,
hand trajectory, configuration), a :class:`PlantState` is an immutable value, so the same
seed, script and commands give bit-identical trajectories.

Fidelity (:class:`brakebench.control.experiment.Fidelity`):

* ``kinematic`` - the handle follows the hand target exactly (inverse kinematics each step);
  the force sensor reads the press plus the (quasi-static) reaction of the slipping brakes.
  For FME maps and UI demos; costs one IK per step.
* ``rigid`` - 2-DOF closed-chain dynamics, brakes with dry friction
  (:mod:`brakebench.emulator.kernels.friction`), the hand as an impedance
  (:mod:`brakebench.emulator.hand`); the step is the kernel
  :mod:`brakebench.emulator.kernels.plant`, interpreted (``engine="python"``) or compiled.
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

The inertia M(q) and the joint damping (links as uniform rods, the handle mass, the brake
rotors reflected through the tendon ratios) are described with the step's kernel,
:mod:`brakebench.emulator.kernels.plant`.
"""

from __future__ import annotations

import math

import numpy as np
from brakebench.control.design import Design
from brakebench.control.experiment import Fidelity, HandScript, RecordedHand
from brakebench.control.model.enums import INTEGRATORS

from brakebench import jit

from .hand import trajectory
from .plantstate import (
    CLOSURE_MARGIN,
    DEFAULT_START_M,
    ENGINES,
    STOP_SIN,
    Kin,
    PlantCommand,
    PlantConfig,
    PlantState,
    brake_angles,
    check_start,
    params,
    pieces,
    start_pose,
)

#: the values and the start (:mod:`.plantstate`) re-exported with the step
__all__ = ["CLOSURE_MARGIN", "DEFAULT_START_M", "ENGINES", "INTEGRATORS", "KERNELS", "STOP_SIN",
           "Fidelity", "Kin", "Plant", "PlantCommand", "PlantConfig", "PlantState",
           "brake_angles", "check_start", "params", "pieces", "start_pose", "step"]

#: the plant step's kernel module: interpreted here, compiled for ``engine="compiled"``
KERNELS = "brakebench.emulator.kernels.plant"
_K = jit.interpreted(KERNELS)
_PK = jit.interpreted("brakebench.emulator.kernels.plantkin")

_ZERO4 = (0.0, 0.0, 0.0, 0.0)
_kin = Kin._make
_NO_PRESS = (0.0, 0.0)


class Plant:
    """Constants of one emulated rig. Methods are pure."""

    def __init__(
        self, design: Design, hand: HandScript | RecordedHand | None = None,
        config: PlantConfig | None = None,
    ):
        self.design = design
        self.config = config or PlantConfig()
        self.hand = trajectory(hand) if hand is not None else None
        self.kinematic = self.config.fidelity.level == "kinematic"
        self.lag = self.config.fidelity.brake_lag
        #: the constants as the step kernel takes them (:func:`params`)
        self._P = params(design, self.config, self.hand)
        self._karnopp = self.config.integrator == "karnopp"
        self._jit = None
        if (self.config.engine == "compiled" and not self.kinematic
                and self.config.integrator == "implicit"):
            if not jit.available():
                raise ValueError("engine: 'compiled' needs numba, which is not installed")
            cc = jit.compiled(KERNELS)
            no_pieces = np.empty((0, cc.N_PIECE))
            pc = no_pieces if self.hand is None else pieces(self.hand)
            self._no_pieces = no_pieces
            self._jit = (cc.advance, np.array(self._P, dtype=np.float64),
                         np.empty(cc.N_STATE), np.zeros(cc.N_INPUT), np.zeros(cc.N_OUT), pc)
            self._catch_up = cc.catch_up
            self._catch_up_entry = None
            self._save = np.empty(cc.N_SAVE)
            self._res = np.zeros(cc.N_RES + cc.N_SENSE)
            self._sense = self._res[cc.N_RES:]  # a view: what catch_up's sense wrote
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
        return PlantState(0.0, (float(th[0]), float(th[1])), (0.0, 0.0), assembly, kin,
                          (0.0, 0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0, 0.0, 0.0), bend=bend)

    # -- helpers --------------------------------------------------------------------------
    def torque_capacity(self, current_a) -> tuple[float, float, float, float]:
        """Brake torque [N m] for coil currents [A]: proportional, saturating, magnitude only.

        A NaN or infinite current is refused: min() would pass a NaN through, and with the
        brake lag that NaN would stay in the torque state for good.
        """
        if not all(map(math.isfinite, current_a)):
            raise ValueError(f"command.current_a: must be finite amperes, got {current_a!r}")
        c0, c1, c2, c3 = current_a
        return _K.capacity(self._P, c0, c1, c2, c3)

    def kinetic_energy(self, state: PlantState) -> float:
        m = state.m if state.m is not None else _K.mass(self._P, state.kin)
        return _K.energy(m, state.v[0], state.v[1])

    def _torques(self, state: PlantState, command: PlantCommand, dt: float):
        cur = command.current_a
        if not all(map(math.isfinite, cur)):
            raise ValueError(f"command.current_a: must be finite amperes, got {cur!r}")
        c0, c1, c2, c3 = cur
        return _K.torques(self._P, c0, c1, c2, c3, state.torque_nm, dt)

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
        """:func:`.kernels.plant.catch_up` from the state the arrays hold, with the coil currents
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
            self._catch_up_entry = jit.entry_point(self._catch_up, args)
        if res[0] != 0.0:
            self._jit_last = None  # the arrays hold a newer state than any returned
        return res

    def catch_up_arrays(self) -> tuple:
        """The compiled engine's arrays as :func:`.kernels.plant.catch_up` takes them: params,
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
        (:func:`.kernels.plant.sense`: brake-shaft angles, hand force, coil currents, plant
        time)."""
        return self._sense.tolist()

    def state_from_out(self, s: PlantState) -> PlantState:
        """The state the compiled engine's arrays hold after stepping from ``s`` (whose
        closure branch and working mode it keeps)."""
        o = self._jit[4].tolist()
        k = o[21:]
        kin = Kin(*k[:13], (k[13], k[14]), (k[15], k[16]), (k[17], k[18], k[19], k[20]),
                  ((k[21], k[22]), (k[23], k[24]), (k[25], k[26]), (k[27], k[28])))
        st = PlantState(o[1], (o[2], o[3]), (o[4], o[5]), s.assembly, kin,
                        (o[6], o[7], o[8], o[9]), (o[10], o[11]), (o[12], o[13], o[14], o[15]),
                        int(o[16]), int(o[17]), s.bend, (o[18], o[19], o[20]))
        self._jit_last = st
        return st

    def _step_rigid(self, s: PlantState, command: PlantCommand, dt: float) -> PlantState:
        """One rigid step: the kernel's :func:`~brakebench.emulator.kernels.plant.rigid_step`
        (interpreted), the hand's target from Python."""
        torque = self._torques(s, command, dt)
        t1 = s.t_s + dt
        kin = s.kin
        m = s.m if s.m is not None else _K.mass(self._P, kin)
        q0, q1 = s.q
        v0, v1 = s.v
        if self.hand is not None:
            tg = self.hand.at(t1)
            st, q0, q1, v0, v1, nk, m, fx, fy, omega = _K.rigid_step(
                self._P, q0, q1, v0, v1, s.assembly, s.bend[0], s.bend[1], kin, m, torque, dt,
                tg.x_m, tg.y_m, tg.vx_m_per_s, tg.vy_m_per_s, tg.press_n, self._karnopp,
                self.config.karnopp_band_rad_per_s, s.omega_b)
        else:
            st, q0, q1, v0, v1, nk, m, fx, fy, omega = _K.rigid_step(
                self._P, q0, q1, v0, v1, s.assembly, s.bend[0], s.bend[1], kin, m, torque, dt,
                0.0, 0.0, 0.0, 0.0, _NO_PRESS, self._karnopp,
                self.config.karnopp_band_rad_per_s, s.omega_b)
        if st:  # refused: an inelastic stop
            return PlantState(t1, s.q, (0.0, 0.0), s.assembly, kin, torque, (fx, fy), _ZERO4,
                              s.limit_hits + 1, s.steps + 1, s.bend, m)
        return PlantState(t1, (q0, q1), (v0, v1), s.assembly, _kin(nk), torque, (fx, fy), omega,
                          s.limit_hits, s.steps + 1, s.bend, m)

    def _step_kinematic(self, s: PlantState, command: PlantCommand, dt: float) -> PlantState:
        d = self.design
        torque = self._torques(s, command, dt)
        t1 = s.t_s + dt
        if self.hand is None:
            return PlantState(t1, s.q, (0.0, 0.0), s.assembly, s.kin, torque, (0.0, 0.0), _ZERO4,
                              s.limit_hits, s.steps + 1, s.bend)
        tg = self.hand.at(t1)
        ik = _PK.inverse(self._P, float(d.elbow1), tg.x_m, tg.y_m)
        if not ik[0]:  # target out of reach: the handle stops at the last reachable pose
            return PlantState(t1, s.q, (0.0, 0.0), s.assembly, s.kin, torque, tg.press_n, _ZERO4,
                              s.limit_hits + 1, s.steps + 1, s.bend)
        _, th1, th2, c13, s13, c24, s24 = ik
        # keep theta1, theta2 continuous (IK returns them wrapped)
        th1 = s.q[0] + math.remainder(th1 - s.q[0], 2 * math.pi)
        th2 = s.q[1] + math.remainder(th2 - s.q[1], 2 * math.pi)
        nk = _kin(_PK.kin_at(self._P, th1, th2, c13, s13, c24, s24))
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
        return PlantState(t1, (th1, th2), nv, s.assembly, nk, torque, (fx, fy),
                          omega, s.limit_hits, s.steps + 1, s.bend)  # type: ignore[arg-type]


def step(plant: Plant, state: PlantState, command: PlantCommand, dt: float) -> PlantState:
    """Functional spelling of :meth:`Plant.step`."""
    return plant.step(state, command, dt)
