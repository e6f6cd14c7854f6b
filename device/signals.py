"""Signals of the register map: data types, word order, access, bit meanings, the value objects
of one cycle, and the map's error type.

The bottom of the register-map modules: it imports nothing from them. The semantics of every
signal are in :mod:`brakebench.device.registers` (and ``docs/registers.md``).
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

MAP_VERSION = 1
RIG_UNIT_ID = 1
TEST_UNIT_ID = 100
BRAKES = (1, 2, 3, 4)


class RegisterMapError(ValueError):
    """A value cannot be encoded, or a map is inconsistent. Names the signal and the range."""


class DType(enum.Enum):
    INT16 = "int16"
    UINT16 = "uint16"
    INT32 = "int32"
    UINT32 = "uint32"
    FLOAT32 = "float32"

    @property
    def words(self) -> int:
        return 1 if self in (DType.INT16, DType.UINT16) else 2


class WordOrder(enum.Enum):
    """Order of the two 16-bit words of a 32-bit value (bytes inside a word are big-endian)."""

    HIGH_FIRST = "high word first"
    LOW_FIRST = "low word first"


class Access(enum.Enum):
    R = "r"
    W = "w"
    RW = "rw"


class CommandBits(enum.IntFlag):
    ENABLE = 0x0001
    FAULT_RESET = 0x0002


class StatusBits(enum.IntFlag):
    ENABLED = 0x0001  # amplifier output on (ENABLE set and no fault latched)
    FAULT = 0x0002  # some fault latched (see ``faults``)
    ESTOP_INPUT = 0x0004  # e-stop input pressed right now
    LOCKSTEP = 0x0008  # the emulator runs in lockstep mode
    WATCHDOG_ARMED = 0x0010  # a valid command has been seen; the watchdog is running


class FaultBits(enum.IntFlag):
    WATCHDOG = 0x0001  # no valid command within watchdog_timeout_ms
    OVER_CURRENT = 0x0002  # commanded current above the amplifier limit
    ESTOP = 0x0004  # e-stop pressed (stays latched while pressed)
    AMPLIFIER = 0x0008  # amplifier hardware fault
    BAD_CONFIG = 0x0010  # reserved (out-of-range config writes get exception 03 instead)


#: Raw (register) range of each integer type.
_INT_RANGE = {
    DType.INT16: (-(2**15), 2**15 - 1),
    DType.UINT16: (0, 2**16 - 1),
    DType.INT32: (-(2**31), 2**31 - 1),
    DType.UINT32: (0, 2**32 - 1),
}


@dataclass(frozen=True, slots=True)
class Signal:
    """One signal. Engineering value = raw * scale (for float32, scale must be 1)."""

    name: str
    unit_id: int
    address: int
    dtype: DType
    access: Access
    scale: float = 1.0
    unit: str = ""
    word_order: WordOrder = WordOrder.HIGH_FIRST
    description: str = ""
    block: str = "input"  # command | input | config | session | test

    @property
    def words(self) -> int:
        return self.dtype.words

    @property
    def end(self) -> int:
        """One past the last address used."""
        return self.address + self.dtype.words

    @property
    def range(self) -> tuple[float, float]:
        """Encodable engineering range."""
        if self.dtype is DType.FLOAT32:
            m = struct.unpack(">f", b"\x7f\x7f\xff\xff")[0]
            return (-m, m)
        lo, hi = _INT_RANGE[self.dtype]
        return (lo * self.scale, hi * self.scale)


@dataclass(frozen=True, slots=True)
class Span:
    """A contiguous run of registers on one unit."""

    unit_id: int
    address: int
    count: int


@dataclass(frozen=True, slots=True)
class Command:
    """What the client writes each cycle."""

    enable: bool
    heartbeat: int
    current_a: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    fault_reset: bool = False


@dataclass(frozen=True, slots=True)
class Inputs:
    """What the client reads each cycle (decoded to engineering units)."""

    status: StatusBits
    faults: FaultBits
    heartbeat_echo: int
    sample_counter: int
    plant_time_us: int
    encoder_counts: tuple[int, int, int, int]
    force_n: tuple[float, float]
    current_a: tuple[float, float, float, float]
    late_steps: int
