"""The brake amplifier: command gating, comms watchdog and latched faults.

Time is passed in (seconds, any monotonic origin). Semantics are those documented in
:mod:`device.registers`: a valid command is one whose heartbeat differs from the previous one;
FAULT_RESET clears latched faults on its rising edge unless their cause persists (e-stop
pressed, injected amplifier fault); the watchdog arms on the first valid command; with any
fault latched, or ENABLE clear, every coil current is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

from device.registers import CommandBits, FaultBits, StatusBits

ZERO4 = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class CommandResult:
    valid: bool  # heartbeat changed: feeds the watchdog, steps a lockstep plant
    reset_done: bool


class Amplifier:
    def __init__(self, current_max_a, watchdog_timeout_s: float = 0.05, watchdog: bool = True):
        self.current_max_a = tuple(float(c) for c in current_max_a)
        self.watchdog_timeout_s = watchdog_timeout_s
        self.watchdog_enabled = watchdog
        self.faults = FaultBits(0)
        self.bits = CommandBits(0)
        self.current_cmd_a = ZERO4
        self.last_heartbeat: int | None = None
        self.armed = False
        self.last_valid_s = 0.0
        self.estop_input = False
        self.amplifier_fault_input = False

    def command(self, bits: int, heartbeat: int, current_a, now_s: float) -> CommandResult:
        bits = CommandBits(bits & int(CommandBits.ENABLE | CommandBits.FAULT_RESET))
        rising_reset = bool(bits & CommandBits.FAULT_RESET) and not (
            self.bits & CommandBits.FAULT_RESET
        )
        self.bits = bits
        self.current_cmd_a = tuple(float(c) for c in current_a)
        valid = heartbeat != self.last_heartbeat
        self.last_heartbeat = heartbeat
        if valid:
            self.armed = True
            self.last_valid_s = now_s
        if rising_reset:
            keep = FaultBits(0)
            if self.estop_input:
                keep |= FaultBits.ESTOP
            if self.amplifier_fault_input:
                keep |= FaultBits.AMPLIFIER
            self.faults &= keep
            self.last_valid_s = now_s
        if any(c > m + 1e-9 for c, m in zip(self.current_cmd_a, self.current_max_a, strict=True)):
            # A real amplifier trips on an over-current demand; releasing is the safe side.
            self.faults |= FaultBits.OVER_CURRENT
        self.tick(now_s)
        return CommandResult(valid=valid, reset_done=rising_reset)

    def tick(self, now_s: float) -> None:
        if self.estop_input:
            self.faults |= FaultBits.ESTOP
        if self.amplifier_fault_input:
            self.faults |= FaultBits.AMPLIFIER
        if (
            self.watchdog_enabled
            and self.armed
            and now_s - self.last_valid_s > self.watchdog_timeout_s
        ):
            self.faults |= FaultBits.WATCHDOG

    @property
    def output_a(self) -> tuple[float, float, float, float]:
        """Coil currents actually driven."""
        if self.faults or not self.bits & CommandBits.ENABLE:
            return ZERO4
        return self.current_cmd_a  # type: ignore[return-value]

    def status(self, lockstep: bool) -> StatusBits:
        s = StatusBits(0)
        if self.bits & CommandBits.ENABLE and not self.faults:
            s |= StatusBits.ENABLED
        if self.faults:
            s |= StatusBits.FAULT
        if self.estop_input:
            s |= StatusBits.ESTOP_INPUT
        if lockstep:
            s |= StatusBits.LOCKSTEP
        if self.armed:
            s |= StatusBits.WATCHDOG_ARMED
        return s
