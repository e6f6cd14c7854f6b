"""The brake amplifier of the emulated rig: the one object that owns its state.

The model itself (command gating, comms watchdog, latched faults) is the kernel module
:mod:`brakebench.emulator.kernels.amplifier`, run here interpreted; the compiled FC23 lane runs
the same kernels and hands the state back through :meth:`Amplifier.load`. Time is passed in
(seconds, any monotonic origin).
"""

from __future__ import annotations

from typing import NamedTuple

from brakebench.device.registers import FaultBits, StatusBits

from brakebench.jit import interpreted

_k = interpreted("brakebench.emulator.kernels.amplifier")
_command, _tick, _output, _report, _due = (_k.command, _k.tick, _k.output, _k.report,
                                           _k.watchdog_due)


class CommandResult(NamedTuple):
    valid: bool  # heartbeat changed: feeds the watchdog, steps a lockstep plant
    reset_done: bool


class Amplifier:
    """One amplifier driving four brakes. :attr:`state` (the kernels' state tuple) changes
    only by :meth:`command`, :meth:`tick` and :meth:`load`; :attr:`inputs` by the
    configuration (``watchdog_timeout_s``) and the fault inputs (``estop_input``,
    ``amplifier_fault_input``)."""

    def __init__(self, current_max_a, watchdog_timeout_s: float = 0.05, watchdog: bool = True):
        self.current_max_a = tuple(float(c) + 1e-9 for c in current_max_a)
        self._set(_k.IDLE)
        self._wd_on = watchdog
        self._wd_timeout = watchdog_timeout_s
        self._estop = False
        self._amp_fault = False
        self._inputs()

    def _inputs(self) -> None:
        m0, m1, m2, m3 = self.current_max_a
        self.inputs = (m0, m1, m2, m3, self._wd_on, self._wd_timeout, self._estop,
                       self._amp_fault)

    # -- inputs ---------------------------------------------------------------------------------
    @property
    def watchdog_enabled(self) -> bool:
        return self._wd_on

    @watchdog_enabled.setter
    def watchdog_enabled(self, v: bool) -> None:
        self._wd_on = v
        self._inputs()

    @property
    def watchdog_timeout_s(self) -> float:
        return self._wd_timeout

    @watchdog_timeout_s.setter
    def watchdog_timeout_s(self, v: float) -> None:
        self._wd_timeout = v
        self._inputs()

    @property
    def estop_input(self) -> bool:
        return self._estop

    @estop_input.setter
    def estop_input(self, v: bool) -> None:
        self._estop = v
        self._inputs()

    @property
    def amplifier_fault_input(self) -> bool:
        return self._amp_fault

    @amplifier_fault_input.setter
    def amplifier_fault_input(self, v: bool) -> None:
        self._amp_fault = v
        self._inputs()

    # -- the model --------------------------------------------------------------------------------
    def command(self, bits: int, heartbeat: int, current_a, now_s: float) -> CommandResult:
        a, valid, reset = _command(self.state, self.inputs, bits, heartbeat, tuple(current_a),
                                   now_s)
        self._set(a)
        return CommandResult(valid, reset)

    def tick(self, now_s: float) -> None:
        a = _tick(self.state, self.inputs, now_s)
        if a is not self.state:
            self._set(a)

    def load(self, state: tuple) -> None:
        """The state the compiled lane computed from :attr:`state` and :attr:`inputs`."""
        self._set(state)

    def _set(self, a: tuple) -> None:
        self.state = a
        #: the coil currents actually driven [A] (read once or more per plant step)
        self.output_a = _output(a)

    def watchdog_due_s(self) -> float:
        """The time at which the watchdog trips if no valid command arrives first (inf when
        it is off, not armed, or already tripped)."""
        return _due(self.state, self.inputs)

    def status_int(self, lockstep: bool) -> int:
        return _report(self.state, self.inputs, lockstep)[0]

    def report(self, lockstep: bool) -> tuple[int, int, int]:
        """(status word, faults, heartbeat echo): what the input image reports."""
        return _report(self.state, self.inputs, lockstep)

    def status(self, lockstep: bool) -> StatusBits:
        return StatusBits(self.status_int(lockstep))

    # -- the state, read --------------------------------------------------------------------------
    @property
    def fault_bits(self) -> int:
        return self.state[0]

    @property
    def faults(self) -> FaultBits:
        return FaultBits(self.state[0])

    @property
    def bits(self) -> int:
        return self.state[1]

    @property
    def current_cmd_a(self) -> tuple:
        return self.state[2:6]

    @property
    def last_heartbeat(self) -> int | None:
        hb = self.state[6]
        return None if hb < 0 else hb

    @property
    def heartbeat_echo(self) -> int:
        hb = self.state[6]
        return hb if hb > 0 else 0

    @property
    def armed(self) -> bool:
        return self.state[7]

    @property
    def last_valid_s(self) -> float:
        return self.state[8]
