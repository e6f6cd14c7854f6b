"""The Modbus register map of the brake rig: the one source of truth for emulator and client.

Every signal has a unit id, a **0-based protocol address** (the number that goes into the
Modbus PDU; no hidden +1 anywhere), a data type, a word order, a scale, an engineering unit
and an access mode. All signals are *holding registers* (FC3 read, FC6/FC16 write, FC23
read/write multiple), so one FC23 per control cycle writes every command and reads every
input. ``python -m brakebench.device.registers`` prints the table that is committed as
``docs/registers.md``.

Public API (stable; the device client and the emulator both use only this)
--------------------------------------------------------------------------
This module holds the signal table, the two maps and the per-cycle pack/unpack; it re-exports
the rest from the modules below it: :mod:`~brakebench.device.signals` (types, bits, value
objects), :mod:`~brakebench.device.codec` (per-signal encode/decode),
:mod:`~brakebench.device.regmap` (``RegisterMap``) and :mod:`~brakebench.device.spancodec`
(compiled whole-span codecs).

Types and constants
    ``DType`` (INT16, UINT16, INT32, UINT32, FLOAT32; ``.words``), ``WordOrder`` (HIGH_FIRST,
    LOW_FIRST), ``Access`` (R, W, RW), ``Signal``, ``Span(unit_id, address, count)``,
    ``RegisterMap``, ``RegisterMapError(ValueError)``, ``CommandBits``, ``StatusBits``,
    ``FaultBits`` (IntFlag), ``MAP_VERSION``, ``RIG_UNIT_ID``, ``TEST_UNIT_ID``, ``BRAKES``
    (1..4), ``NONFINITE_F32`` (fault-injection code -> NaN/+inf/-inf).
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
* Comms watchdog range: 5..1000 ms (a longer timeout would let brakes stay on for that long
  after their master stopped); outside it, exception 03.
* One commanding master, named by a key: a server started with a master key (the emulator's
  ``BRAKEBENCH_RIG_KEY``, 16 hex digits) takes commands and config writes only from the
  connection that wrote that key, with one FC16 of the four ``master_key`` words (its 8 bytes
  in order, big-endian words). That connection becomes the master at once, whoever held the
  place (a bench's reconnect takes over its own rig, however it lost its connection); every
  other connection's write gets exception 06 (server device busy), a wrong key exception 03
  and the connection closed. Reads stay open, and the key words read 0. Without a key the first
  connection that writes the command block is the master while its writes keep coming (within
  the watchdog timeout). A real rig's gateway can apply the same rule: keep the key, compare
  it on that FC16, remember the connection.
* Test unit (``TEST_UNIT_ID``): off unless the emulator is started with ``--test-unit``
  (``test_unit=True``); off, its id answers exception 0B like any unknown unit. It is fault
  injection reachable by any Modbus master - reply delay,
  drop all connections, frozen encoders, amplifier fault, e-stop input, a frozen input image
  (``inject_freeze_sample``: the plant and the amplifier keep running, but every input
  register - sample counter, plant time, encoders, force, currents, status - repeats its last
  value, so a client sees stale samples), and non-finite force readings
  (``inject_force_x_nonfinite`` / ``inject_force_y_nonfinite``: the float32 register holds a
  quiet NaN 0x7FC00000, +inf or -inf), and Modbus exception replies
  (``inject_exception_code``: every request to the other units is refused with that code, e.g.
  4 server device failure, and not executed: commands stop arriving, so the amplifier
  watchdog releases the brakes; with ``inject_exception_unit`` set, only that unit refuses, as
  one device of a real rig would). Not on real hardware.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

from .codec import (
    NONFINITE_F32,
    counts_delta,
    decode_value,
    encode_value,
    float32_words_unchecked,
    u32_delta,
)
from .regmap import RegisterMap
from .signals import (
    BRAKES,
    MAP_VERSION,
    RIG_UNIT_ID,
    TEST_UNIT_ID,
    Access,
    Command,
    CommandBits,
    DType,
    FaultBits,
    Inputs,
    RegisterMapError,
    Signal,
    Span,
    StatusBits,
    WordOrder,
)

__all__ = [
    "BRAKES", "DEFAULT_MAP", "MAP_VERSION", "NONFINITE_F32", "RIG_UNIT_ID", "SPLIT_MAP",
    "TEST_UNIT_ID", "Access", "Command", "CommandBits", "DType", "FaultBits", "Inputs",
    "RegisterMap", "RegisterMapError", "Signal", "Span", "StatusBits", "WordOrder",
    "counts_delta", "decode_value", "encode_value", "float32_words_unchecked", "markdown",
    "pack_command", "pack_command_generic", "u32_delta", "unpack_inputs",
    "unpack_inputs_generic",
]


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
     "comms watchdog timeout (5..1000)"),
    ("config", 4, "encoder_counts_per_rev", "uint32", "r", 1.0, "counts", "config",
     "encoder resolution of the brake shafts"),
    *(("config", 5 + i, f"master_key{i}", "uint16", "w", 1.0, "", "session",
       f"master key word {i} of 4 (FC16 all four at once; reads 0)") for i in (1, 2, 3, 4)),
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
    ("test", 9, "inject_exception_unit", "uint16", "rw", 1.0, "", "test",
     "only this unit answers inject_exception_code (0 = every unit but the test unit)"),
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
