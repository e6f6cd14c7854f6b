"""The devices of a served profile (:mod:`.profilerig`): one amplifier per brake seen as one
(:class:`AmplifierBank`), a device's signals and what may be read and written
(:class:`ProfileDevice`), and the line the emulator prints per device."""

from __future__ import annotations

import re

from brakebench.device.layout import MAX_GAP_WORDS
from brakebench.device.signals import BRAKES, Signal, Table

from .amplifier import Amplifier

#: the line the emulator prints per device before its "listening on" line (parse_device_line)
DEVICE_LINE = re.compile(
    r"^brakebench emulator: device (?P<name>\S+) unit (?P<unit>\d+) listening on "
    r"(?P<host>\S+):(?P<port>\d+)\s*$")


def device_line(name: str, unit: int, host: str, port: int) -> str:
    return f"brakebench emulator: device {name} unit {unit} listening on {host}:{port}"


def parse_device_line(line: str) -> tuple[str, int, str, int] | None:
    """(device name, unit, host, port) of one of the emulator's device lines, else None."""
    m = DEVICE_LINE.match(line.strip())
    if m is None:
        return None
    return m["name"], int(m["unit"]), m["host"], int(m["port"])



class AmplifierBank:
    """One :class:`Amplifier` per brake, seen by the plant as the native single amplifier:
    the interface :class:`EmulatedRig`'s time keeping uses (``output_a``, ``tick``,
    ``watchdog_due_s``, ``report``, the fault inputs). Amplifier i drives brake i only."""

    def __init__(self, current_max_a, timeouts_s: tuple[float | None, ...], watchdog: bool):
        self.amps = tuple(
            Amplifier(current_max_a, t if t is not None else 0.05,
                      watchdog=watchdog and t is not None) for t in timeouts_s)
        self.current_max_a = self.amps[0].current_max_a
        self.last_heartbeat: int | None = None

    @property
    def output_a(self) -> tuple[float, float, float, float]:
        a0, a1, a2, a3 = self.amps
        return (a0.output_a[0], a1.output_a[1], a2.output_a[2], a3.output_a[3])

    def tick(self, now_s: float) -> None:
        for a in self.amps:
            a.tick(now_s)

    def watchdog_due_s(self) -> float:
        return min(a.watchdog_due_s() for a in self.amps)

    @property
    def watchdog_timeout_s(self) -> float:
        return min(a.watchdog_timeout_s for a in self.amps)

    @property
    def fault_bits(self) -> int:
        f = 0
        for a in self.amps:
            f |= a.fault_bits
        return f

    @property
    def heartbeat_echo(self) -> int:
        return self.last_heartbeat or 0

    @property
    def armed(self) -> bool:
        return any(a.armed for a in self.amps)

    def report(self, lockstep: bool) -> tuple[int, int, int]:
        return self.status_int(lockstep), self.fault_bits, self.heartbeat_echo

    def status_int(self, lockstep: bool) -> int:
        s = 0
        for a in self.amps:
            s |= a.status_int(lockstep)
        return s

    @property
    def estop_input(self) -> bool:
        return self.amps[0].estop_input

    @estop_input.setter
    def estop_input(self, v: bool) -> None:
        for a in self.amps:
            a.estop_input = v

    @property
    def amplifier_fault_input(self) -> bool:
        return self.amps[0].amplifier_fault_input

    @amplifier_fault_input.setter
    def amplifier_fault_input(self, v: bool) -> None:
        for a in self.amps:
            a.amplifier_fault_input = v


class ProfileDevice:
    """One served device: its signals by table, what may be read and written."""

    def __init__(self, spec, signals: tuple[Signal, ...]):
        self.spec = spec
        self.name = spec.name
        self.unit = spec.unit
        self.functions = frozenset(spec.functions)
        self.exception = 0  #: injected: every request to this device gets this exception
        self.signals = signals
        self.owner: dict[Table, dict[int, Signal]] = {t: {} for t in Table}
        self.readable: dict[Table, set[int]] = {t: set() for t in Table}
        for t in Table:
            sig = sorted((s for s in signals if s.table is t), key=lambda s: s.address)
            for k, s in enumerate(sig):
                for a in range(s.address, s.end):
                    self.owner[t][a] = s
                    self.readable[t].add(a)
                if k and 0 < s.address - sig[k - 1].end <= MAX_GAP_WORDS:
                    self.readable[t].update(range(sig[k - 1].end, s.address))
        #: brakes whose amplifier this device commands
        names = {s.name for s in signals if s.block == "command"}
        self.brakes = tuple(i - 1 for i in BRAKES if "command" in names
                            or f"brake{i}_current_cmd_a" in names
                            or f"brake{i}_control" in names)
        self.has_heartbeat = "heartbeat" in names
        #: lockstep, before the plant's first step: how long a read waits for commands
        self.hold_s = max(1e-3, min(0.5, spec.timeout_s / 2))

