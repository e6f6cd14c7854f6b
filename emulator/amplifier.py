"""The brake amplifier: command gating, comms watchdog and latched faults.

Time is passed in (seconds, any monotonic origin). Semantics are those documented in
:mod:`brakebench.device.registers`: a valid command is one whose heartbeat differs from the previous
one; FAULT_RESET clears latched faults on its rising edge unless their cause persists (e-stop
pressed, injected amplifier fault); the watchdog arms on the first valid command; with any
fault latched, or ENABLE clear, every coil current is zero.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from brakebench.device.registers import CommandBits, FaultBits, StatusBits

ZERO4 = (0.0, 0.0, 0.0, 0.0)


class CommandResult(NamedTuple):
    """A NamedTuple rather than a frozen dataclass: one is made per command, and the frozen
    dataclass took 1.4-2.2 µs to build against 0.9-1.0 µs (lambda included)."""

    valid: bool  # heartbeat changed: feeds the watchdog, steps a lockstep plant
    reset_done: bool


_ENABLE = int(CommandBits.ENABLE)
_RESET = int(CommandBits.FAULT_RESET)
_F_WATCHDOG = int(FaultBits.WATCHDOG)
_F_OVER = int(FaultBits.OVER_CURRENT)
_F_ESTOP = int(FaultBits.ESTOP)
_F_AMP = int(FaultBits.AMPLIFIER)


class Amplifier:
    """Bits are kept as plain ints (IntFlag arithmetic costs ~1 us per operation and this runs
    once per command); :attr:`faults` and :meth:`status` return the flag types."""

    def __init__(self, current_max_a, watchdog_timeout_s: float = 0.05, watchdog: bool = True):
        self.current_max_a = tuple(float(c) + 1e-9 for c in current_max_a)
        self.watchdog_timeout_s = watchdog_timeout_s
        self.watchdog_enabled = watchdog
        self._faults = 0
        self.bits = 0
        self.current_cmd_a = ZERO4
        self.last_heartbeat: int | None = None
        self.armed = False
        self.last_valid_s = 0.0
        self.estop_input = False
        self.amplifier_fault_input = False

    @property
    def faults(self) -> FaultBits:
        return FaultBits(self._faults)

    def command(self, bits: int, heartbeat: int, current_a, now_s: float) -> CommandResult:
        bits &= _ENABLE | _RESET
        rising_reset = bool(bits & _RESET) and not self.bits & _RESET
        self.bits = bits
        self.current_cmd_a = current_a = tuple(current_a)
        valid = heartbeat != self.last_heartbeat
        self.last_heartbeat = heartbeat
        if valid:
            self.armed = True
            self.last_valid_s = now_s
        if rising_reset:
            keep = (_F_ESTOP if self.estop_input else 0) | (
                _F_AMP if self.amplifier_fault_input else 0
            )
            self._faults &= keep
            self.last_valid_s = now_s
        m = self.current_max_a
        if current_a[0] > m[0] or current_a[1] > m[1] or current_a[2] > m[2] or current_a[3] > m[3]:
            # A real amplifier trips on an over-current demand; releasing is the safe side.
            self._faults |= _F_OVER
        self.tick(now_s)
        return CommandResult(valid, rising_reset)

    def watchdog_due_s(self) -> float:
        """The time at which the watchdog trips if no valid command arrives first (inf when
        it is off, not armed, or already tripped)."""
        if not self.watchdog_enabled or not self.armed or self._faults & _F_WATCHDOG:
            return math.inf
        return self.last_valid_s + self.watchdog_timeout_s

    def tick(self, now_s: float) -> None:
        if self.estop_input:
            self._faults |= _F_ESTOP
        if self.amplifier_fault_input:
            self._faults |= _F_AMP
        if (
            self.watchdog_enabled
            and self.armed
            and now_s - self.last_valid_s > self.watchdog_timeout_s
        ):
            self._faults |= _F_WATCHDOG

    @property
    def output_a(self) -> tuple[float, float, float, float]:
        """Coil currents actually driven."""
        if self._faults or not self.bits & _ENABLE:
            return ZERO4
        return self.current_cmd_a  # type: ignore[return-value]

    def status(self, lockstep: bool) -> StatusBits:
        return StatusBits(self.status_int(lockstep))

    def status_int(self, lockstep: bool) -> int:
        s = 0
        if self.bits & _ENABLE and not self._faults:
            s |= 0x1  # ENABLED
        if self._faults:
            s |= 0x2  # FAULT
        if self.estop_input:
            s |= 0x4  # ESTOP_INPUT
        if lockstep:
            s |= 0x8  # LOCKSTEP
        if self.armed:
            s |= 0x10  # WATCHDOG_ARMED
        return s
