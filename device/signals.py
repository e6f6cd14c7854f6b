"""Signals of the register map: data types, word order, access, bit meanings, the value objects
of one cycle, and the map's error type.

The bottom of the register-map modules: it imports nothing from them. The semantics of every
signal are in :mod:`brakebench.device.registers` (and ``docs/registers.md``).
"""

from __future__ import annotations

import enum
import struct
import sys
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
    FLOAT64 = "float64"
    BOOL = "bool"  # a coil or discrete input: one bit (a bool register word would be 0/1)

    @property
    def words(self) -> int:
        """Registers (or bits, for BOOL) the type occupies."""
        if self in (DType.INT16, DType.UINT16, DType.BOOL):
            return 1
        return 4 if self is DType.FLOAT64 else 2

    @property
    def is_float(self) -> bool:
        return self in (DType.FLOAT32, DType.FLOAT64)


class Table(enum.Enum):
    """The Modbus table a signal lives in."""

    HOLDING = "holding"  # read FC3, write FC6/FC16, both FC23
    INPUT = "input"  # read FC4 (read-only)
    COIL = "coil"  # read FC1, write FC5/FC15 (bits)
    DISCRETE = "discrete"  # read FC2 (read-only bits)

    @property
    def is_bits(self) -> bool:
        return self in (Table.COIL, Table.DISCRETE)

    @property
    def writable(self) -> bool:
        return self in (Table.HOLDING, Table.COIL)


class ByteOrder(enum.Enum):
    """Order of the two bytes inside every 16-bit word (Modbus is big-endian: BIG)."""

    BIG = "big"
    SWAPPED = "swapped"


class WordOrder(enum.Enum):
    """Order of the 16-bit words of a 32- or 64-bit value: HIGH_FIRST puts the most significant
    word at the lowest address; LOW_FIRST reverses the words (a profile's ``high_first`` /
    ``low_first``; the bytes inside a word are set by :class:`ByteOrder`)."""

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
    """One signal. Engineering value = raw * scale + offset.

    The native maps leave the last five fields at their defaults (holding registers, big-endian
    bytes, no offset, no device name, no bit masks) and keep float32 at scale 1; a profile's
    signals set ``device`` (the :class:`~brakebench.device.layout.DeviceSpec` name) and may use
    any table, type, order, scale and offset. ``bits`` holds (meaning, mask) pairs of a bit word.
    """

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
    table: Table = Table.HOLDING
    byte_order: ByteOrder = ByteOrder.BIG
    offset: float = 0.0
    device: str = ""
    bits: tuple[tuple[str, int], ...] = ()

    @property
    def words(self) -> int:
        return self.dtype.words

    def bit(self, meaning: str) -> int:
        """The mask of bit ``meaning`` (0 if the signal has none)."""
        for k, m in self.bits:
            if k == meaning:
                return m
        return 0

    @property
    def end(self) -> int:
        """One past the last address used."""
        return self.address + self.dtype.words

    @property
    def range(self) -> tuple[float, float]:
        """Encodable engineering range."""
        if self.dtype is DType.FLOAT32:
            m = struct.unpack(">f", b"\x7f\x7f\xff\xff")[0]
            if self.scale == 1.0 and self.offset == 0.0:
                return (-m, m)
            lo, hi = -m, m
        elif self.dtype is DType.FLOAT64:
            lo, hi = -sys.float_info.max, sys.float_info.max
        elif self.dtype is DType.BOOL:
            lo, hi = 0, 1
        else:
            lo, hi = _INT_RANGE[self.dtype]
        if self.offset == 0.0 and self.scale > 0:
            return (lo * self.scale, hi * self.scale)
        a, b = lo * self.scale + self.offset, hi * self.scale + self.offset
        return (min(a, b), max(a, b))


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
