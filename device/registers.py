"""The Modbus register map of the brake rig: the one source of truth for emulator and client.

Every signal has a unit id, a **0-based protocol address** (the number that goes into the
Modbus PDU; no hidden +1 anywhere), a data type, a word order, a scale, an engineering unit
and an access mode. All signals are *holding registers* (FC3 read, FC6/FC16 write, FC23
read/write multiple), so one FC23 per control cycle writes every command and reads every
input. ``python -m brakebench.device.registers`` prints the table that is committed as
``docs/registers.md``.

Public API (stable; the device client and the emulator both use only this)
--------------------------------------------------------------------------
Types and constants
    ``DType`` (INT16, UINT16, INT32, UINT32, FLOAT32; ``.words``), ``WordOrder`` (HIGH_FIRST,
    LOW_FIRST), ``Access`` (R, W, RW), ``Signal``, ``Span(unit_id, address, count)``,
    ``RegisterMap``, ``RegisterMapError(ValueError)``, ``CommandBits``, ``StatusBits``,
    ``FaultBits`` (IntFlag), ``MAP_VERSION``, ``TEST_UNIT_ID``.
Maps
    ``DEFAULT_MAP`` - one contiguous process image on unit 1 (plus the test unit).
    ``SPLIT_MAP``   - the same signals spread over amplifier (unit 1), encoder card (unit 2)
    and force sensor (unit 3), as a real rig might wire them.
Pure encode/decode (engineering units <-> 16-bit register words)
    ``encode_value(signal, value) -> list[int]``, ``decode_value(signal, words) -> int|float``,
    ``RegisterMap.encode(values: Mapping[name, value]) -> dict[(unit, address), word]``,
    ``RegisterMap.encode_into(images: {unit: list of words}, values)`` (in place),
    ``RegisterMap.decode(unit_id, start, words) -> dict[name, value]`` (every signal wholly
    inside the given words), ``RegisterMap.read_value(name, words, start=0)`` (one signal),
    ``RegisterMap.command_spans()`` / ``input_spans()`` /
    ``config_spans()`` / ``test_spans()`` (the contiguous blocks to transfer, one per unit),
    ``pack_command(cmd, regmap) -> dict[unit, (start, words)]``,
    ``unpack_inputs(blocks, regmap) -> Inputs`` with ``blocks = {unit: (start, words)}``,
    ``RegisterMap.span_codec(span, block)`` -> ``brakebench.device.spancodec.SpanCodec`` (one span
    compiled to one ``struct.Struct``: ``decode(words)``, ``encode(values)`` for a whole
    block; bit-identical to the per-signal functions), ``RegisterMap.input_decoder()`` (all
    input spans at once),
    ``pack_command_generic`` / ``unpack_inputs_generic`` (the per-signal reference paths),
    ``float32_words_unchecked(signal, value)`` (NaN/inf words, for fault injection),
    ``counts_delta(prev, new)`` (wrap-safe difference of int32 counters),
    ``u32_delta(prev, new)`` (same for the uint32 counters).
Value objects
    ``Command(enable, fault_reset, heartbeat, current_a)``, ``Inputs(...)`` (see fields).

Semantics (what the emulator implements and what a client may rely on)
---------------------------------------------------------------------
* ``command`` (CommandBits): ENABLE must be set for any current to flow; FAULT_RESET clears
  latched faults on its rising edge (0 -> 1) provided their cause has gone (a pressed e-stop
  stays latched). Send FAULT_RESET for one cycle, then clear it.
* ``heartbeat``: the client changes it (e.g. +1 mod 65536) with every new command. A *valid
  command* is a write covering ``heartbeat`` whose value differs from the previous one; only a
  valid command feeds the comms watchdog and, in lockstep, advances the plant. Rewriting the
  same heartbeat (a retried frame) is harmless: it neither steps nor feeds the watchdog.
  The inputs echo the heartbeat of the last applied command in ``heartbeat_echo``.
* Currents are magnitudes (a brake cannot choose its direction), uint16 in mA. A command above
  the amplifier limit (``Design.limits.brake_current_max_a``) latches OVER_CURRENT and
  releases all brakes.
* Comms watchdog: ``watchdog_timeout_ms`` (config, default 50). It arms on the first valid
  command; if no valid command follows within the timeout, all currents go to zero and
  WATCHDOG latches until a FAULT_RESET. The watchdog runs on the wall clock in realtime mode;
  in lockstep mode plant time only moves on commands, so it is off unless the server is
  started with a lockstep watchdog (then it also uses the wall clock).
* Lockstep: the control period is the config register ``lockstep_period_us`` (default
  1000 us, set from the server's start-up config and writable by the client, allowed
  10..1_000_000 us). Each valid command advances the plant by exactly that period *before*
  the reply's read part is served: an FC23 (the spec writes before it reads) returns the state
  at the end of the period driven by the command it carried. ``sample_counter`` counts
  refreshes of the input image (one per lockstep period; in realtime one per internal plant
  step). ``plant_time_us`` is plant time in microseconds, uint32, wrapping after ~71.6 min:
  use ``u32_delta``.
* Addressing: on each unit, every address from 0 to the last signal's end may be read (unused
  addresses read 0; reading a ``w`` register returns the last value written). Writing an
  ``r`` register, or any address past the end, gets Modbus exception 02 (illegal data
  address); an out-of-range config value gets exception 03 (illegal data value).
* Encoder counts are int32 on the brake shafts and wrap modulo 2**32: use ``counts_delta``.
  They are absolute: count 0 is brake-shaft angle 0, theta_B = counts * 2 pi / counts_per_rev
  (``encoder_counts_per_rev`` in the config block); joint angles follow from
  ``brakebench.control.kinematics.joint_angles_from_brakes``.
* ``late_steps``: realtime plant steps that ran late (the emulator could not keep up).
* Test unit (``TEST_UNIT_ID``): fault injection reachable by any Modbus master - reply delay,
  drop all connections, frozen encoders, amplifier fault, e-stop input, a frozen input image
  (``inject_freeze_sample``: the plant and the amplifier keep running, but every input
  register - sample counter, plant time, encoders, force, currents, status - repeats its last
  value, so a client sees stale samples), and non-finite force readings
  (``inject_force_x_nonfinite`` / ``inject_force_y_nonfinite``: the float32 register holds a
  quiet NaN 0x7FC00000, +inf or -inf), and Modbus exception replies
  (``inject_exception_code``: every request to the other units is refused with that code, e.g.
  4 server device failure, and not executed: commands stop arriving, so the amplifier
  watchdog releases the brakes). Not on real hardware.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

MAP_VERSION = 1
RIG_UNIT_ID = 1
TEST_UNIT_ID = 100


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
    block: str = "input"  # command | input | config | test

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


def encode_value(signal: Signal, value: float | int) -> list[int]:
    """Engineering value -> register words. Raises RegisterMapError if it does not fit."""
    return list(_encode(_make_codec(signal), value))


def decode_value(signal: Signal, words: Iterable[int]) -> int | float:
    """Register words -> engineering value (ints stay int when scale is 1)."""
    w = list(words)
    if len(w) != signal.words or any(not 0 <= x <= 0xFFFF for x in w):
        raise RegisterMapError(f"{signal.name}: need {signal.words} words in 0..65535, got {w!r}")
    return _decode(_make_codec(signal), w)


#: Non-finite float32 payloads by code (inject_force_*_nonfinite): quiet NaN, +inf, -inf.
NONFINITE_F32 = {1: math.nan, 2: math.inf, 3: -math.inf}


def float32_words_unchecked(signal: Signal, value: float) -> list[int]:
    """A float32 signal's words for any float, NaN and inf included (fault injection only:
    :func:`encode_value` refuses non-finite values). NaN is the quiet NaN 0x7FC00000."""
    if signal.dtype is not DType.FLOAT32:
        raise RegisterMapError(f"{signal.name}: not a float32 signal")
    b = b"\x7f\xc0\x00\x00" if math.isnan(value) else _F32.pack(value)
    w0, w1 = _HH.unpack(b)
    return [w0, w1] if signal.word_order is WordOrder.HIGH_FIRST else [w1, w0]


def counts_delta(prev: int, new: int) -> int:
    """Wrap-safe difference new - prev of two int32 encoder readings (|true delta| < 2**31)."""
    return ((new - prev + 2**31) % 2**32) - 2**31


def u32_delta(prev: int, new: int) -> int:
    """Wrap-safe forward difference of two uint32 counters (sample_counter, plant_time_us)."""
    return (new - prev) % 2**32


_F32 = struct.Struct(">f")
_HH = struct.Struct(">HH")
_FLOAT_MAX = 3.4028234663852886e38


def _make_codec(s: Signal) -> tuple:
    """Precomputed (kind, scale, raw_lo, raw_hi, high_first, name, unit) for fast coding.

    kind: 0 = 16-bit integer, 1 = 32-bit integer, 2 = float32.
    """
    kind = 2 if s.dtype is DType.FLOAT32 else (0 if s.dtype.words == 1 else 1)
    lo, hi = _INT_RANGE.get(s.dtype, (0, 0))
    return (kind, s.scale, lo, hi, s.word_order is WordOrder.HIGH_FIRST, s.name, s.unit)


def _range_error(c: tuple, value) -> RegisterMapError:
    kind, scale, lo, hi = c[:4]
    elo, ehi = (-_FLOAT_MAX, _FLOAT_MAX) if kind == 2 else (lo * scale, hi * scale)
    return RegisterMapError(
        f"{c[5]}: must be in [{elo:g}, {ehi:g}] {c[6]}, got {value!r}".replace(" ,", ",")
    )


def _encode(c: tuple, value) -> tuple[int, ...]:
    kind, scale, lo, hi, high_first = c[:5]
    if value.__class__ is bool:
        value = int(value)
    if value.__class__ is not int and value.__class__ is not float:
        if not isinstance(value, int | float):
            raise RegisterMapError(f"{c[5]}: need a finite number, got {value!r}")
        value = float(value) if isinstance(value, float) else int(value)
    if value.__class__ is float and not math.isfinite(value):
        raise RegisterMapError(f"{c[5]}: need a finite number, got {value!r}")
    if kind == 2:
        if not -_FLOAT_MAX <= value <= _FLOAT_MAX:
            raise _range_error(c, value)
        w0, w1 = _HH.unpack(_F32.pack(value))
        return (w0, w1) if high_first else (w1, w0)
    try:
        raw = value if (scale == 1.0 and value.__class__ is int) else round(value / scale)
    except OverflowError:  # a finite value whose raw count overflows a float (1e306 / 0.001)
        raise _range_error(c, value) from None
    if not lo <= raw <= hi:
        raise _range_error(c, value)
    if kind == 0:
        return (raw & 0xFFFF,)
    w0, w1 = (raw >> 16) & 0xFFFF, raw & 0xFFFF
    return (w0, w1) if high_first else (w1, w0)


def _decode(c: tuple, words, i: int = 0) -> int | float:
    kind, scale, lo, hi, high_first = c[:5]
    if kind == 0:
        raw = words[i]
        if lo < 0 and raw & 0x8000:
            raw -= 0x10000
    else:
        w0, w1 = (words[i], words[i + 1]) if high_first else (words[i + 1], words[i])
        if kind == 2:
            return _F32.unpack(_HH.pack(w0, w1))[0]
        raw = (w0 << 16) | w1
        if lo < 0 and raw & 0x80000000:
            raw -= 0x100000000
    return raw if scale == 1.0 else raw * scale


class RegisterMap:
    """A set of non-overlapping signals, looked up by name or by (unit, address)."""

    def __init__(self, name: str, signals: Iterable[Signal]):
        self.name = name
        self.signals: tuple[Signal, ...] = tuple(
            sorted(signals, key=lambda s: (s.unit_id, s.address))
        )
        self._by_name = {}
        used: dict[tuple[int, int], str] = {}
        for s in self.signals:
            if s.name in self._by_name:
                raise RegisterMapError(f"{self.name}: signal {s.name} defined twice")
            if not 0 <= s.unit_id <= 255 or not 0 <= s.address or s.end > 0x10000:
                raise RegisterMapError(f"{s.name}: unit 0..255 and address 0..65535 required")
            if s.dtype is DType.FLOAT32 and s.scale != 1.0:
                raise RegisterMapError(f"{s.name}: float32 signals take scale 1")
            for a in range(s.address, s.end):
                if (s.unit_id, a) in used:
                    raise RegisterMapError(
                        f"{s.name}: unit {s.unit_id} address {a} already used by "
                        f"{used[(s.unit_id, a)]}"
                    )
                used[(s.unit_id, a)] = s.name
            self._by_name[s.name] = s
        self._owner = used
        self._codec = {s.name: (s.unit_id, s.address, _make_codec(s)) for s in self.signals}
        self._by_unit = {
            u: tuple(
                (s.name, s.address, s.end, self._codec[s.name][2])
                for s in self.signals
                if s.unit_id == u
            )
            for u in {s.unit_id for s in self.signals}
        }
        self._span_codecs: dict = {}

    def __getitem__(self, name: str) -> Signal:
        try:
            return self._by_name[name]
        except KeyError:
            raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __iter__(self):
        return iter(self.signals)

    def owner(self, unit_id: int, address: int) -> str | None:
        """Name of the signal that occupies (unit, address), or None."""
        return self._owner.get((unit_id, address))

    @property
    def unit_ids(self) -> tuple[int, ...]:
        return tuple(sorted({s.unit_id for s in self.signals}))

    def block(self, block: str) -> tuple[Signal, ...]:
        return tuple(s for s in self.signals if s.block == block)

    def spans(self, block: str) -> tuple[Span, ...]:
        """Smallest covering span per unit of the signals of one block (gaps read as 0)."""
        out = []
        for u in self.unit_ids:
            sig = [s for s in self.signals if s.block == block and s.unit_id == u]
            if sig:
                start = min(s.address for s in sig)
                out.append(Span(u, start, max(s.end for s in sig) - start))
        return tuple(out)

    def command_spans(self) -> tuple[Span, ...]:
        return self.spans("command")

    def input_spans(self) -> tuple[Span, ...]:
        return self.spans("input")

    def config_spans(self) -> tuple[Span, ...]:
        return self.spans("config")

    def test_spans(self) -> tuple[Span, ...]:
        return self.spans("test")

    def span_codec(self, span: Span, block: str):
        """The compiled codec (``brakebench.device.spancodec.SpanCodec``) of ``span`` for the
        signals of ``block`` inside it (cached)."""
        key = (span, block)
        c = self._span_codecs.get(key)
        if c is None:
            from .spancodec import SpanCodec

            c = self._span_codecs[key] = SpanCodec(self, span, block)
        return c

    @functools.cached_property
    def _cmd_layout(self):
        from .spancodec import command_layout

        return command_layout(self)

    @functools.cached_property
    def _in_compiled(self):
        from .spancodec import InputDecoder, input_layout, inputs_exact, inputs_from_vector

        lay = input_layout(self)
        if lay is None:
            return None, False, None
        return InputDecoder(lay), inputs_exact(self), inputs_from_vector

    @property
    def _in_exact(self) -> bool:
        return self._in_compiled[1]

    def input_decoder(self):
        """The compiled decoder (``brakebench.device.spancodec.InputDecoder``) of the input spans,
        or None if the map lacks an input signal."""
        return self._in_compiled[0]

    def encode(self, values: Mapping[str, float | int]) -> dict[tuple[int, int], int]:
        """{signal name: engineering value} -> {(unit, address): word}."""
        out: dict[tuple[int, int], int] = {}
        codec = self._codec
        for name, v in values.items():
            try:
                unit, addr, c = codec[name]
            except KeyError:
                raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
            for i, w in enumerate(_encode(c, v)):
                out[(unit, addr + i)] = w
        return out

    def encode_into(
        self, images: Mapping[int, list[int]], values: Mapping[str, float | int]
    ) -> None:
        """Like :meth:`encode`, but writes the words into per-unit images (index = address)."""
        codec = self._codec
        for name, v in values.items():
            try:
                unit, addr, c = codec[name]
            except KeyError:
                raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
            w = _encode(c, v)
            img = images[unit]
            img[addr] = w[0]
            if len(w) == 2:
                img[addr + 1] = w[1]

    def read_value(self, name: str, words, start: int = 0) -> int | float:
        """Decode signal ``name`` from a unit's words, ``words[0]`` being address ``start``."""
        try:
            _, addr, c = self._codec[name]
        except KeyError:
            raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
        return _decode(c, words, addr - start)

    def decode(
        self, unit_id: int, start: int, words: list[int] | tuple[int, ...]
    ) -> dict[str, int | float]:
        """Decode every signal of ``unit_id`` lying wholly inside words[start:start+len]."""
        end = start + len(words)
        return {
            name: _decode(c, words, a - start)
            for name, a, e, c in self._by_unit.get(unit_id, ())
            if start <= a and e <= end
        }

    def to_markdown(self) -> str:
        lines = [
            f"### Map `{self.name}`",
            "",
            "| unit | address | words | type | word order | scale | unit | access | block "
            "| signal | description |",
            "|---:|---:|---:|---|---|---:|---|---|---|---|---|",
        ]
        for s in self.signals:
            order = s.word_order.value if s.words == 2 else ""
            lines.append(
                f"| {s.unit_id} | {s.address} | {s.words} | {s.dtype.value} | {order} "
                f"| {s.scale:g} | {s.unit} | {s.access.value} | {s.block} "
                f"| `{s.name}` | {s.description} |"
            )
        lines.append("")
        lines.append(
            "Transfers per cycle: "
            + "; ".join(
                f"{blk} "
                + ", ".join(f"unit {p.unit_id} @{p.address}+{p.count}" for p in self.spans(blk))
                for blk in ("command", "input")
                if self.spans(blk)
            )
            + "."
        )
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Value objects for one cycle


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


BRAKES = (1, 2, 3, 4)


#: The signal table: (group, offset in the group, name, type, access, scale, unit, block,
#: description). ``_signals`` places each group at a (unit, base address); "test" is fixed.
# fmt: off
_TABLE = (
    ("command", 0, "command", "uint16", "w", 1.0, "bits", "command",
     "CommandBits: 0x1 ENABLE, 0x2 FAULT_RESET (rising edge)"),
    ("command", 1, "heartbeat", "uint16", "w", 1.0, "", "command",
     "change every cycle (+1 mod 65536); a change = a valid command"),
    *(("command", 1 + i, f"brake{i}_current_cmd_a", "uint16", "w", 0.001, "A", "command",
       f"brake B{i} current magnitude command") for i in (1, 2, 3, 4)),
    ("status", 0, "status", "uint16", "r", 1.0, "bits", "input",
     "StatusBits: 0x1 ENABLED, 0x2 FAULT, 0x4 ESTOP_INPUT, 0x8 LOCKSTEP, 0x10 WATCHDOG_ARMED"),
    ("status", 1, "faults", "uint16", "r", 1.0, "bits", "input",
     "FaultBits (latched): 0x1 WATCHDOG, 0x2 OVER_CURRENT, 0x4 ESTOP, 0x8 AMPLIFIER, "
     "0x10 reserved"),
    ("status", 2, "heartbeat_echo", "uint16", "r", 1.0, "", "input",
     "heartbeat of the last applied command"),
    ("status", 3, "late_steps", "uint32", "r", 1.0, "", "input",
     "realtime plant steps that ran late"),
    ("status", 5, "sample_counter", "uint32", "r", 1.0, "", "input",
     "input image refreshes (wraps mod 2^32)"),
    ("status", 7, "plant_time_us", "uint32", "r", 1.0, "us", "input",
     "plant time (wraps after 71.6 min)"),
    *(("status", 8 + i, f"brake{i}_current_a", "uint16", "r", 0.001, "A", "input",
       f"brake B{i} measured current") for i in (1, 2, 3, 4)),
    *(("encoder", 2 * (i - 1), f"encoder{i}_counts", "int32", "r", 1.0, "counts", "input",
       f"brake B{i} shaft angle (wraps mod 2^32)") for i in (1, 2, 3, 4)),
    ("force", 0, "force_x_n", "float32", "r", 1.0, "N", "input",
     "handle force sensor Fx (hand on handle)"),
    ("force", 2, "force_y_n", "float32", "r", 1.0, "N", "input", "handle force sensor Fy"),
    ("config", 0, "map_version", "uint16", "r", 1.0, "", "config",
     f"layout version ({MAP_VERSION})"),
    ("config", 1, "lockstep_period_us", "uint32", "rw", 1.0, "us", "config",
     "lockstep: plant time advanced per valid command (10..1000000)"),
    ("config", 3, "watchdog_timeout_ms", "uint16", "rw", 1.0, "ms", "config",
     "comms watchdog timeout (1..60000)"),
    ("config", 4, "encoder_counts_per_rev", "uint32", "r", 1.0, "counts", "config",
     "encoder resolution of the brake shafts"),
    ("test", 0, "inject_reply_delay_ms", "uint16", "rw", 1.0, "ms", "test",
     "delay every reply by this much (0 = off)"),
    ("test", 1, "inject_drop_connections", "uint16", "w", 1.0, "", "test",
     "write 1: close every client connection after this reply"),
    ("test", 2, "inject_freeze_encoders", "uint16", "rw", 1.0, "bits", "test",
     "bit i-1 set: encoder i stops updating"),
    ("test", 3, "inject_amplifier_fault", "uint16", "rw", 1.0, "", "test",
     "1: amplifier reports a hardware fault (latches AMPLIFIER)"),
    ("test", 4, "inject_estop", "uint16", "rw", 1.0, "", "test", "1: e-stop input pressed"),
    ("test", 5, "inject_freeze_sample", "uint16", "rw", 1.0, "", "test",
     "1: the input image stops refreshing (sample counter, plant time, encoders, ... repeat)"),
    ("test", 6, "inject_force_x_nonfinite", "uint16", "rw", 1.0, "", "test",
     "force_x_n reads 1: NaN, 2: +inf, 3: -inf (0 and other values: off)"),
    ("test", 7, "inject_force_y_nonfinite", "uint16", "rw", 1.0, "", "test",
     "force_y_n reads 1: NaN, 2: +inf, 3: -inf (0 and other values: off)"),
    ("test", 8, "inject_exception_code", "uint16", "rw", 1.0, "", "test",
     "every request to the other units gets this Modbus exception (1..255; 0 = off)"),
)
# fmt: on


def _signals(units: Mapping[str, tuple[int, int]]) -> list[Signal]:
    """Build the signal list. ``units`` gives (unit_id, base address) per group."""
    units = {**units, "test": (TEST_UNIT_ID, 0)}
    out = []
    for group, off, name, dtype, access, scale, unit, block, desc in _TABLE:
        u, a = units[group]
        out.append(Signal(name, u, a + off, DType(dtype), Access(access), scale, unit,
                          description=desc, block=block))
    return out


# One contiguous process image on unit 1: commands at 0..5, inputs at 16..40, config at 64..69.
# FC23 per cycle: write unit 1 @0 count 6, read unit 1 @16 count 25.
DEFAULT_MAP = RegisterMap(
    "default",
    _signals(
        {
            "command": (RIG_UNIT_ID, 0),
            "status": (RIG_UNIT_ID, 16),
            "encoder": (RIG_UNIT_ID, 29),
            "force": (RIG_UNIT_ID, 37),
            "config": (RIG_UNIT_ID, 64),
        }
    ),
)

# The same signals wired as a real rig might: amplifier (commands, status, currents, config) on
# unit 1, encoder card on unit 2, force sensor on unit 3. Three reads + one write per cycle.
SPLIT_MAP = RegisterMap(
    "split",
    _signals(
        {
            "command": (1, 0),
            "status": (1, 16),
            "encoder": (2, 0),
            "force": (3, 0),
            "config": (1, 64),
        }
    ),
)


def pack_command(
    cmd: Command, regmap: RegisterMap = DEFAULT_MAP
) -> dict[int, tuple[int, list[int]]]:
    """Command -> {unit: (start address, words)} covering each unit's command span."""
    if len(cmd.current_a) != 4:
        raise RegisterMapError(f"current_a: need 4 brake currents, got {len(cmd.current_a)}")
    lay = regmap._cmd_layout
    if lay is not None:
        vec = ((1 if cmd.enable else 0) | (2 if cmd.fault_reset else 0),
               int(cmd.heartbeat) & 0xFFFF, *cmd.current_a)
        return {unit: (start, codec.encode(pick(vec))) for unit, start, codec, pick in lay}
    return pack_command_generic(cmd, regmap)


def pack_command_generic(
    cmd: Command, regmap: RegisterMap = DEFAULT_MAP
) -> dict[int, tuple[int, list[int]]]:
    """:func:`pack_command` signal by signal (the reference the compiled path must match)."""
    bits = (CommandBits.ENABLE if cmd.enable else 0) | (
        CommandBits.FAULT_RESET if cmd.fault_reset else 0
    )
    values: dict[str, float | int] = {
        "command": int(bits),
        "heartbeat": int(cmd.heartbeat) & 0xFFFF,
    }
    if len(cmd.current_a) != 4:
        raise RegisterMapError(f"current_a: need 4 brake currents, got {len(cmd.current_a)}")
    for i, c in zip(BRAKES, cmd.current_a, strict=True):
        values[f"brake{i}_current_cmd_a"] = c
    words = regmap.encode(values)
    out = {}
    for sp in regmap.command_spans():
        out[sp.unit_id] = (
            sp.address,
            [words.get((sp.unit_id, sp.address + j), 0) for j in range(sp.count)],
        )
    return out


def unpack_inputs(
    blocks: Mapping[int, tuple[int, list[int] | tuple[int, ...]]], regmap: RegisterMap = DEFAULT_MAP
) -> Inputs:
    """{unit: (start, words)} as read from the input spans -> Inputs."""
    dec, exact, build = regmap._in_compiled
    if dec is not None:
        v = dec.decode(blocks)
        if v is not None:
            return build(v, exact)
    return unpack_inputs_generic(blocks, regmap)


def unpack_inputs_generic(
    blocks: Mapping[int, tuple[int, list[int] | tuple[int, ...]]], regmap: RegisterMap = DEFAULT_MAP
) -> Inputs:
    """:func:`unpack_inputs` signal by signal (any blocks that cover the input signals)."""
    v: dict[str, int | float] = {}
    for unit, (start, words) in blocks.items():
        v.update(regmap.decode(unit, start, list(words)))
    try:
        return Inputs(
            status=StatusBits(int(v["status"])),
            faults=FaultBits(int(v["faults"])),
            heartbeat_echo=int(v["heartbeat_echo"]),
            sample_counter=int(v["sample_counter"]),
            plant_time_us=int(v["plant_time_us"]),
            encoder_counts=tuple(int(v[f"encoder{i}_counts"]) for i in BRAKES),  # type: ignore[arg-type]
            force_n=(float(v["force_x_n"]), float(v["force_y_n"])),
            current_a=tuple(float(v[f"brake{i}_current_a"]) for i in BRAKES),  # type: ignore[arg-type]
            late_steps=int(v["late_steps"]),
        )
    except KeyError as e:
        raise RegisterMapError(
            f"{regmap.name}: input signal {e.args[0]} not in the blocks read"
        ) from None


def markdown() -> str:
    """The text of docs/registers.md."""
    doc = (__doc__ or "").split("Semantics", 1)[1].split("\n", 2)[2]
    parts = [
        "# Register map",
        "",
        "Generated by `python -m brakebench.device.registers > docs/registers.md` from "
        "`device/registers.py`;",
        "do not edit by hand. Addresses are 0-based protocol addresses (as in the Modbus PDU).",
        "All signals are holding registers (FC3 / FC6 / FC16 / FC23). Bytes within a word are",
        "big-endian; 32-bit values state their word order. Engineering value = raw x scale.",
        "",
        f"Map version {MAP_VERSION}. Test unit id {TEST_UNIT_ID} (fault injection, emulator only).",
        "",
        "## Semantics",
        "",
        doc.strip("\n"),
        "",
        "## Tables",
        "",
        DEFAULT_MAP.to_markdown(),
        SPLIT_MAP.to_markdown(),
    ]
    return "\n".join(parts).rstrip("\n") + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown())
