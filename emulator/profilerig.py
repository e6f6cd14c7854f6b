"""The emulator's plant served through a profile's register layout (``--profile FILE``).

A profile with ``devices`` and ``signals`` (:class:`~brakebench.device.layout.RigLayout`)
describes a rig device by device: an encoder card, brake amplifiers, a force sensor, each with
its own unit (and often its own port), tables, types, word and byte orders, scales and bits.
:class:`ProfileRig` serves the *same* plant, amplifier and sensor models as the native map
(one :class:`~brakebench.emulator.rig.EmulatedRig`: its plant, its time keeping in both modes
and its sensors; only its amplifier is replaced by one :class:`Amplifier` per brake, see
:class:`AmplifierBank`) through that layout, as a separate serving path: the native map's
serving (``EmulatedRig.read``/``write``, the FC23 lanes, ``jitreply``) is not used here and is
unchanged. Every word goes through :func:`brakebench.device.codec.encode_value` /
:func:`~brakebench.device.codec.decode_value`, the model's own codec.

Per device (``docs/emulator.md``, "Serving a profile"):

* function codes it does not list (and codes the emulator does not know) get exception 01;
  an address outside its signals of that table (reads may span gaps of at most
  ``MAX_GAP_WORDS`` between two of its signals; writes only whole writable signals) gets 02;
  a bad value (a non-finite or negative current, a watchdog time outside 5..1000 ms, a
  malformed count) gets 03; an unknown unit on a port gets 0B.
* ``brake{i}_current_cmd_a`` is brake i's amplifier command, ``brake{i}_control`` (bits
  ``enable``, ``fault_reset``) or the one ``command`` word its enable and fault reset;
  ``brake{i}_status`` reports that amplifier's ``fault`` (and ``enabled``) bit,
  ``status``/``faults`` the native bits of all four; ``brake{i}_current_a`` the measured
  current; encoders, force, ``sample_counter``, ``plant_time_us``, ``late_steps``,
  ``heartbeat_echo`` as in the native map, in the signal's type (counters wrap at its width).
* Each amplifier device has its own watchdog (``watchdog.timeout_ms``; the ``watchdog.signal``
  when the profile names one is written by the host at connect): no valid command write to
  that device within the timeout releases its brakes and latches their fault bit until a
  rising ``fault_reset``. A valid command write is one that writes a command signal of the
  device (any such write, without a ``heartbeat``; with one on that device, a write that
  changes it). As in the native map the watchdog runs on the wall clock, in lockstep only when
  asked (``lockstep_watchdog``).

Lockstep (no single command transaction): the plant advances one ``lockstep_period_us`` when
the cycle's commands are complete, i.e. every command signal of the layout (currents, control
or command words, heartbeat) has been written since the last advance (a signal written a
second time before that advances the plant first, with the commands written so far; a write
that repeats the heartbeat, a retried frame, ends the cycle without a plant step, as a native
FC23 with that heartbeat reads the state unchanged). Each read
transfer (device, table, address, count) returns the sample after the advance that follows the
sample it last returned: a read that comes before the cycle's writes are complete is held
until they are (at most ``lockstep_hold_s``; by default :data:`LOCKSTEP_HOLD_S`, and half the
device's ``timeout_s`` before the plant's first step, so a read-only client is not held up; a
read that times out gets the present sample and still counts as its cycle's read). The readings
are then the same whatever the order in which the devices' requests arrive: a client writing
every command signal once per cycle gets, per cycle, the state after that cycle's commands,
as the native FC23 (write, step, read) gives. Realtime runs on the wall clock as the native
map does (each request first integrates the plant up to its arrival).
"""

from __future__ import annotations

import asyncio
import math
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

from brakebench.device.codec import (
    NONFINITE_F32,
    decode_value,
    encode_value,
    float32_words_unchecked,
)
from brakebench.device.layout import MAX_GAP_WORDS, RigLayout
from brakebench.device.signals import (
    _INT_RANGE,
    BRAKES,
    Access,
    CommandBits,
    DType,
    RegisterMapError,
    Signal,
    Table,
)

from .amplifier import Amplifier
from .modbus_tcp import _MBAP, ModbusServerProtocol, timer_delay_s
from .rig import (
    _INPUT_NAMES,
    GATEWAY_TARGET,
    ILLEGAL_ADDRESS,
    ILLEGAL_FUNCTION,
    ILLEGAL_VALUE,
    LOCKSTEP_PERIOD_RANGE_US,
    WATCHDOG_RANGE_MS,
    EmulatedRig,
    ModbusError,
)

_IDX = {n: i for i, n in enumerate(_INPUT_NAMES)}
#: plant readings by role: index into EmulatedRig._input_values()
_SAMPLE_ROLES = {n: _IDX[n] for n in (
    "late_steps", "sample_counter", "plant_time_us", "force_x_n", "force_y_n",
    *(f"encoder{i}_counts" for i in BRAKES), *(f"brake{i}_current_a" for i in BRAKES))}
#: integer roles that wrap at their type's width (counters); other values saturate
_WRAPPING = frozenset({"late_steps", "sample_counter", "plant_time_us", "heartbeat",
                       "heartbeat_echo", *(f"encoder{i}_counts" for i in BRAKES)})
_ENABLE, _RESET = int(CommandBits.ENABLE), int(CommandBits.FAULT_RESET)
_READ_TABLE = {1: Table.COIL, 2: Table.DISCRETE, 3: Table.HOLDING, 4: Table.INPUT}
_READ_MAX = {1: 2000, 2: 2000, 3: 125, 4: 125}
#: lockstep: how long a read waits at most for the cycle's commands (the bench's lockstep
#: replies wait up to 2 s: runtime/benchproc.py)
LOCKSTEP_HOLD_S = 1.0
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
    ``watchdog_due_s``, ``status_int``, the fault inputs). Amplifier i drives brake i only."""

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
    def _faults(self) -> int:
        f = 0
        for a in self.amps:
            f |= a._faults
        return f

    @property
    def armed(self) -> bool:
        return any(a.armed for a in self.amps)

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


class _Device:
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


@dataclass(slots=True)
class _Hold:
    """A lockstep read waiting for the cycle's commands (see the module docstring)."""

    key: tuple
    n: int
    finish: Callable[[], bytes]
    deliver: Callable[[bytes], None] | None = None
    timer: asyncio.TimerHandle | None = None
    done: bool = False


class ProfileRig:
    """The rig behind a profile's devices (see the module docstring). Single-threaded: the
    server calls it from its event loop, with the time as an argument."""

    def __init__(self, rig: EmulatedRig, layout: RigLayout, lockstep_watchdog: bool = False,
                 lockstep_hold_s: float | None = None):
        self.rig = rig
        self.layout = layout
        self.lockstep = rig.lockstep
        self.regmap = layout.regmap
        self.devices = {d.name: _Device(d, layout.signals_of(d.name)) for d in layout.devices}
        self.by_unit: dict[tuple[str, int, int], _Device] = {}
        m = self.regmap
        own_wd: dict[int, float | None] = {}
        for i in BRAKES:
            s = m[f"brake{i}_current_cmd_a"]
            spec = layout.device(s.device)
            own_wd[i] = (spec.watchdog_timeout_ms / 1000.0
                         if spec.watchdog_timeout_ms is not None else None)
        self.bank = AmplifierBank(rig.plant.design.limits.brake_current_max_a,
                                  tuple(own_wd[i] for i in BRAKES),
                                  (not self.lockstep) or lockstep_watchdog)
        rig.amp = self.bank  # the plant's time keeping sees the four amplifiers as one
        #: values written (commands, config), by signal name
        self.written: dict[str, float] = {s.name: 0 for s in m if s.access is not Access.R}
        for d in layout.devices:
            if d.watchdog_signal:
                self.written[d.watchdog_signal] = d.watchdog_timeout_ms
        if "lockstep_period_us" in m:
            self.written["lockstep_period_us"] = rig.lockstep_period_us
        self.static = {"map_version": 1,
                       "encoder_counts_per_rev": rig.plant.design.limits.encoder_counts_per_rev}
        self.bits = {n: layout.bits(n) for n in
                     ("command", *(f"brake{i}_control" for i in BRAKES),
                      *(f"brake{i}_status" for i in BRAKES)) if n in m}
        #: the command signals one lockstep cycle writes
        self.cycle_names = frozenset(s.name for s in m if s.block == "command")
        self._written_now: set[str] = set()
        self.cycle = 0  #: lockstep cycles ended (with a plant step, or a repeated heartbeat's)
        self._served: dict[tuple, int] = {}
        self._holds: list[_Hold] = []
        self.hold_override_s = lockstep_hold_s
        self._counter = 0  # the heartbeat of a device without one: every write is valid
        self._sample: list | None = None
        self.requests = 0
        self.exceptions = 0

    # -- the plant's readings ------------------------------------------------------------------
    def _readings(self) -> list:
        rig = self.rig
        if self._sample is None or (rig._dirty and not rig.freeze_sample):
            self._sample = rig._input_values()
            rig._dirty = False
        return self._sample

    def value(self, name: str) -> float:
        """The engineering value the rig reports for signal ``name`` now."""
        if name in _SAMPLE_ROLES:
            v = self._readings()[_SAMPLE_ROLES[name]]
            code = (self.rig.force_nonfinite[0] if name == "force_x_n" else
                    self.rig.force_nonfinite[1] if name == "force_y_n" else 0)
            return NONFINITE_F32[code] if code else v
        if name.startswith("brake") and name.endswith("_status"):
            amp = self.bank.amps[int(name[5]) - 1]
            b = self.bits[name]
            return ((b.get("fault", 0) if amp._faults else 0)
                    | (b.get("enabled", 0) if amp.bits & _ENABLE and not amp._faults else 0))
        if name == "status":
            return self.bank.status_int(self.lockstep)
        if name == "faults":
            return self.bank._faults
        if name == "heartbeat_echo":
            return self.bank.last_heartbeat or 0
        if name in self.written:
            return 0 if name.startswith("master_key") else self.written[name]
        return self.static.get(name, 0)

    def _words(self, s: Signal, v: float) -> list[int]:
        if s.dtype is DType.BOOL:
            return [1 if v else 0]
        if s.dtype.is_float and not math.isfinite(v):
            if s.name in ("force_x_n", "force_y_n"):
                return float32_words_unchecked(s, v)  # injected: the raw NaN / inf
            v = 0.0
        if s.dtype in _INT_RANGE:
            lo, hi = _INT_RANGE[s.dtype]
            raw = round((v - s.offset) / s.scale) if math.isfinite(v) else 0
            raw = ((raw - lo) % (hi - lo + 1) + lo if s.name in _WRAPPING
                   else min(max(raw, lo), hi))
            v = raw * s.scale + s.offset if (s.scale != 1 or s.offset) else raw
        else:
            lo, hi = s.range
            v = min(max(v, lo), hi)
        try:
            return encode_value(s, v)
        except RegisterMapError:
            return [0] * s.words

    @staticmethod
    def check_read(dev: _Device, table: Table, address: int, count: int) -> None:
        """Exception 02 unless every address lies on the device's signals of ``table`` (or a
        small gap between two of them)."""
        readable = dev.readable[table]
        if any(a not in readable for a in range(address, address + count)):
            raise ModbusError(ILLEGAL_ADDRESS, f"{dev.name}: {table.value} {address}+{count} "
                                               "outside its signals")

    def read_words(self, dev: _Device, table: Table, address: int, count: int) -> list[int]:
        self.check_read(dev, table, address, count)
        out = [0] * count
        end = address + count
        seen: set[str] = set()
        owner = dev.owner[table]
        for a in range(address, end):
            s = owner.get(a)
            if s is None or s.name in seen:
                continue
            seen.add(s.name)
            w = self._words(s, self.value(s.name))
            for k, x in enumerate(w):
                if address <= s.address + k < end:
                    out[s.address + k - address] = x
        return out

    def write_words(self, dev: _Device, table: Table, address: int, words, now_s: float
                    ) -> None:
        owner = dev.owner[table]
        n = len(words)
        vals: dict[str, float] = {}
        a = address
        while a < address + n:
            s = owner.get(a)
            if (s is None or s.access is Access.R or s.address != a
                    or s.end > address + n):
                raise ModbusError(ILLEGAL_ADDRESS, f"{dev.name}: {table.value} {address}+{n} "
                                                   "not whole writable signals")
            vals[s.name] = decode_value(s, words[a - address : s.end - address])
            a = s.end
        for name, v in vals.items():  # every value checked before any is applied
            if name.endswith("_current_cmd_a") and not (math.isfinite(v) and v >= 0):
                raise ModbusError(ILLEGAL_VALUE, f"{name}: {v!r} is not a current >= 0")
            if name == dev.spec.watchdog_signal:
                lo, hi = WATCHDOG_RANGE_MS
                if not lo <= v <= hi:
                    raise ModbusError(ILLEGAL_VALUE, f"{name}: must be in [{lo}, {hi}] ms")
            if name == "lockstep_period_us":
                lo, hi = LOCKSTEP_PERIOD_RANGE_US
                if not lo <= v <= hi:
                    raise ModbusError(ILLEGAL_VALUE, f"{name}: must be in [{lo}, {hi}] us")
        commands = [nm for nm in vals if nm in self.cycle_names]
        hb_changed = ("heartbeat" in vals
                      and int(vals["heartbeat"]) != self.bank.last_heartbeat)
        # a write that repeats the heartbeat (a retried frame) is applied, but is not a valid
        # command: it neither completes nor begins a lockstep cycle (as in the native map)
        counts = "heartbeat" not in vals or hb_changed
        if (self.lockstep and commands and counts
                and any(nm in self._written_now for nm in commands)):
            self._advance()  # a new cycle began before the last one was complete
        self.written.update(vals)
        if dev.spec.watchdog_signal in vals:
            t = vals[dev.spec.watchdog_signal] / 1000.0
            for i in dev.brakes:
                self.bank.amps[i].watchdog_timeout_s = t
        if "lockstep_period_us" in vals:
            self.rig.lockstep_period_us = int(vals["lockstep_period_us"])
        if not commands:
            return
        self._command(dev, now_s)
        if not counts:
            if self.lockstep:  # the client's cycle, without a plant step (as a native FC23)
                self._advance(step=False)
            return
        self._written_now.update(commands)
        if self.lockstep and self._written_now >= self.cycle_names:
            self._advance()

    def _command(self, dev: _Device, now_s: float) -> None:
        w = self.written
        m = self.regmap
        if dev.has_heartbeat:
            hb = int(w["heartbeat"])
            self.bank.last_heartbeat = hb
        else:
            self._counter += 1
            hb = self._counter
        for i in dev.brakes:
            name = f"brake{i + 1}_control" if f"brake{i + 1}_control" in m else "command"
            if name in m:
                word = int(w[name])
                b = self.bits[name]
                bits = ((_ENABLE if word & b.get("enable", 0) else 0)
                        | (_RESET if word & b.get("fault_reset", 0) else 0))
            else:
                bits = _ENABLE  # no enable word: the current alone commands the brake
            cur = [0.0, 0.0, 0.0, 0.0]
            cur[i] = float(w[f"brake{i + 1}_current_cmd_a"])
            self.bank.amps[i].command(bits, hb, cur, now_s)

    # -- lockstep ------------------------------------------------------------------------------
    def _advance(self, step: bool = True) -> None:
        """The end of a lockstep cycle: the plant advances one period (``step``), and the reads
        that wait for this cycle are answered."""
        self._written_now.clear()
        if step:
            self.rig._step_period()
        self.cycle += 1
        if self._holds:
            due = [h for h in self._holds if h.n <= self.cycle]
            self._holds = [h for h in self._holds if h.n > self.cycle]
            for h in due:
                self._release(h)

    def _release(self, h: _Hold) -> None:
        if h.done:
            return
        h.done = True
        if h.timer is not None:
            h.timer.cancel()
        # timed out, it still counts as the read of its cycle: the next read of the key waits
        # for the advance after the one it waited for (late commands do not shift the samples)
        self._served[h.key] = max(self.cycle, h.n)
        resp = h.finish()  # the reading now; delivered after the request that released it
        asyncio.get_running_loop().call_soon(h.deliver, resp)

    def _expire(self, h: _Hold) -> None:
        if h in self._holds:
            self._holds.remove(h)
        self._release(h)

    # -- requests ------------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        self.rig.tick(now_s)

    def handle(self, dev: _Device | None, unit: int, pdu: bytes, now_s: float
               ) -> bytes | _Hold:
        """One request PDU to ``dev`` -> the response PDU, or a :class:`_Hold` (lockstep: a
        read waiting for the cycle's commands)."""
        fc = pdu[0]
        self.requests += 1
        self.rig.on_request(now_s)
        try:
            if dev is None:
                raise ModbusError(GATEWAY_TARGET, f"no unit {unit}")
            code = dev.exception or (self.rig.exception_code or 0)
            if code:
                raise ModbusError(code, "injected")
            if fc not in dev.functions:
                raise ModbusError(ILLEGAL_FUNCTION, f"{dev.name}: function {fc}")
            return self._serve(dev, fc, pdu, now_s)
        except ModbusError as exc:
            self.exceptions += 1
            return bytes((fc | 0x80, exc.code))

    def _serve(self, dev: _Device, fc: int, pdu: bytes, now_s: float) -> bytes | _Hold:
        if fc in (1, 2, 3, 4):
            if len(pdu) != 5:
                raise ModbusError(ILLEGAL_VALUE, "length")
            addr, count = struct.unpack_from(">HH", pdu, 1)
            if not 1 <= count <= _READ_MAX[fc]:
                raise ModbusError(ILLEGAL_VALUE, "count")
            table = _READ_TABLE[fc]
            self.check_read(dev, table, addr, count)  # 02 now, not after a hold

            def finish() -> bytes:
                return self._read_reply(dev, fc, table, addr, count)
            return self._maybe_hold((dev.name, fc, addr, count), dev, finish)
        if fc == 6:
            if len(pdu) != 5:
                raise ModbusError(ILLEGAL_VALUE, "length")
            addr, value = struct.unpack_from(">HH", pdu, 1)
            self.write_words(dev, Table.HOLDING, addr, [value], now_s)
            return bytes(pdu)
        if fc == 16:
            if len(pdu) < 6:
                raise ModbusError(ILLEGAL_VALUE, "length")
            addr, count, bc = struct.unpack_from(">HHB", pdu, 1)
            if not 1 <= count <= 123 or bc != 2 * count or len(pdu) != 6 + bc:
                raise ModbusError(ILLEGAL_VALUE, "count")
            self.write_words(dev, Table.HOLDING, addr,
                             list(struct.unpack_from(f">{count}H", pdu, 6)), now_s)
            return struct.pack(">BHH", 16, addr, count)
        if fc == 5:
            if len(pdu) != 5:
                raise ModbusError(ILLEGAL_VALUE, "length")
            addr, value = struct.unpack_from(">HH", pdu, 1)
            if value not in (0x0000, 0xFF00):
                raise ModbusError(ILLEGAL_VALUE, "coil value")
            self.write_words(dev, Table.COIL, addr, [1 if value else 0], now_s)
            return bytes(pdu)
        if fc == 15:
            if len(pdu) < 6:
                raise ModbusError(ILLEGAL_VALUE, "length")
            addr, count, bc = struct.unpack_from(">HHB", pdu, 1)
            if not 1 <= count <= 1968 or bc != (count + 7) // 8 or len(pdu) != 6 + bc:
                raise ModbusError(ILLEGAL_VALUE, "count")
            bits = [pdu[6 + k // 8] >> (k % 8) & 1 for k in range(count)]
            self.write_words(dev, Table.COIL, addr, bits, now_s)
            return struct.pack(">BHH", 15, addr, count)
        if fc == 23:
            if len(pdu) < 10:
                raise ModbusError(ILLEGAL_VALUE, "length")
            raddr, rcount, waddr, wcount, bc = struct.unpack_from(">HHHHB", pdu, 1)
            if (not 1 <= rcount <= 125 or not 1 <= wcount <= 121 or bc != 2 * wcount
                    or len(pdu) != 10 + bc):
                raise ModbusError(ILLEGAL_VALUE, "count")
            self.check_read(dev, Table.HOLDING, raddr, rcount)  # 02 before the write
            # write, then (lockstep: once the cycle is complete) read
            self.write_words(dev, Table.HOLDING, waddr,
                             list(struct.unpack_from(f">{wcount}H", pdu, 10)), now_s)

            def finish23() -> bytes:
                return self._read_reply(dev, 23, Table.HOLDING, raddr, rcount)
            return self._maybe_hold((dev.name, 23, raddr, rcount), dev, finish23)
        raise ModbusError(ILLEGAL_FUNCTION, f"function {fc}")

    def _read_reply(self, dev: _Device, fc: int, table: Table, addr: int, count: int) -> bytes:
        words = self.read_words(dev, table, addr, count)
        if table.is_bits:
            out = bytearray((count + 7) // 8)
            for k, b in enumerate(words):
                if b:
                    out[k // 8] |= 1 << (k % 8)
            return bytes((fc, len(out))) + bytes(out)
        return struct.pack(f">BB{count}H", fc, 2 * count, *words)

    def _maybe_hold(self, key: tuple, dev: _Device, finish: Callable[[], bytes]
                    ) -> bytes | _Hold:
        if not self.lockstep:
            return finish()
        n = self._served.get(key, 0) + 1
        if self.cycle >= n:
            self._served[key] = self.cycle
            return finish()
        return _Hold(key, n, finish)

    def hold(self, h: _Hold, dev: _Device, deliver: Callable[[bytes], None]) -> None:
        """Keep ``h`` until the cycle's commands are complete (or its time is up)."""
        h.deliver = deliver
        wait = self.hold_override_s
        if wait is None:  # before the plant's first step: maybe a read-only client
            wait = LOCKSTEP_HOLD_S if self.cycle else dev.hold_s
        loop = asyncio.get_running_loop()
        h.timer = loop.call_later(timer_delay_s(loop, wait), self._expire, h)
        self._holds.append(h)

    def inject(self, device: str | None = None, **kw) -> None:
        """Fault injection: the native keys (:meth:`EmulatedRig.inject`, every device), or with
        ``device`` only ``exception_code`` for that one device (0 = off)."""
        if device is not None:
            if device not in self.devices or set(kw) != {"exception_code"}:
                raise ValueError(f"inject: device takes a device name of "
                                 f"{', '.join(self.devices)} and exception_code only")
            code = int(kw["exception_code"])
            if not 0 <= code <= 255:
                raise ValueError(f"inject: exception_code must be 0..255, got {code!r}")
            self.devices[device].exception = code
            return
        self.rig.inject(**kw)


class ProfileProtocol(ModbusServerProtocol):
    """The project's Modbus TCP framing (:class:`ModbusServerProtocol`: connection cap, flow
    control) for one listener of a profile: units to devices, requests to
    :meth:`ProfileRig.handle`; no master arbitration (a vendor device has none) and no test
    unit. A held lockstep read holds that connection's later requests back, as a device that
    has not answered yet would."""

    def __init__(self, prig: ProfileRig, units: dict[int, _Device], registry: set,
                 clock: Callable[[], float], on_request: Callable[[], None],
                 max_connections: int):
        super().__init__(prig.rig, registry, clock, on_request, None, max_connections)
        self.prig = prig
        self.units = units
        self._held = False

    def _answer(self, tid: int, unit: int, pdu: bytes, now: float) -> bool:
        """The device's answer (framing and flow control are the base protocol's); a held
        lockstep read holds this connection's later requests until it is answered."""
        dev = self.units.get(unit)
        resp = self.prig.handle(dev, unit, pdu, now)
        if resp.__class__ is _Hold:
            self._held = True
            self.prig.hold(resp, dev, lambda r, tid=tid, unit=unit: self._resume(tid, unit, r))
            return False
        self._send(tid, unit, resp)
        return self.transport is not None

    def _send(self, tid: int, unit: int, resp: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(_MBAP.pack(tid, 0, len(resp) + 1, unit) + resp)
        if self.on_request is not None:
            self.on_request()

    def _resume(self, tid: int, unit: int, resp: bytes) -> None:
        self._held = False
        self._send(tid, unit, resp)
        self._continue()


@dataclass(frozen=True, slots=True)
class Listener:
    """One bound port and the devices (by unit) it serves."""

    host: str
    port: int
    devices: tuple[str, ...]


class ProfileServer:
    """A profile's listeners on one asyncio loop: one per distinct host:port of the profile
    (devices sharing one are told apart by unit id), bound on ``host`` at the profile's ports
    or at free ports. The one timer is the watchdog's, as in :class:`EmulatorServer`."""

    def __init__(self, prig: ProfileRig, max_connections: int = 64):
        self.prig = prig
        self.max_connections = max_connections
        self.connections: set[ModbusServerProtocol] = set()
        self.servers: list[asyncio.base_events.Server] = []
        self.listeners: list[Listener] = []
        #: device name -> (host, port) it is served on
        self.addresses: dict[str, tuple[str, int]] = {}
        self._watchdog: asyncio.TimerHandle | None = None

    async def start(self, host: str = "127.0.0.1", free_ports: bool = False) -> None:
        loop = asyncio.get_running_loop()
        groups: dict[tuple[str, int], dict[int, _Device]] = {}
        for spec in self.prig.layout.devices:
            groups.setdefault((spec.host, spec.port), {})[spec.unit] = \
                self.prig.devices[spec.name]
        for (_, port), units in groups.items():
            srv = await loop.create_server(
                lambda units=units: ProfileProtocol(self.prig, units, self.connections,
                                                    time.monotonic, self._after_request,
                                                    self.max_connections),
                host, 0 if free_ports else port, reuse_address=True, backlog=128)
            self.servers.append(srv)
            h, p = srv.sockets[0].getsockname()[:2]
            self.listeners.append(Listener(h, p, tuple(d.name for d in units.values())))
            for d in units.values():
                self.addresses[d.name] = (h, p)

    def _after_request(self) -> None:
        if self._watchdog is None:
            self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        due = self.prig.bank.watchdog_due_s()
        if math.isfinite(due):
            loop = asyncio.get_running_loop()
            self._watchdog = loop.call_later(
                timer_delay_s(loop, due + 1e-4 - time.monotonic()), self._watchdog_fire)

    def _watchdog_fire(self) -> None:
        self._watchdog = None
        now = time.monotonic()
        if now > self.prig.bank.watchdog_due_s():
            self.prig.tick(now)
        self._arm_watchdog()

    async def close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        for c in list(self.connections):
            c.close()
        for s in self.servers:
            s.close()
            await s.wait_closed()


def build_profile_rig(profile, lockstep_watchdog: bool = False,
                      lockstep_hold_s: float | None = None, **kw) -> ProfileRig:
    """A :class:`ProfileRig` for ``profile`` (a path, dict or DeviceProfile with ``devices``,
    or a RigLayout);
    ``kw`` as :func:`brakebench.emulator.server.build_rig` (design, mode, script, ...)."""
    from brakebench.device import registers as R
    from brakebench.device.profile import DeviceProfile, ProfileError, load_profile

    from .server import build_rig

    if isinstance(profile, RigLayout):
        layout = profile
    else:
        prof = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
        layout = prof.layout()
    if layout is None:
        raise ProfileError("profile: has no devices (a built-in register_map is served "
                           "without --profile)")
    # SPLIT_MAP: the native FC23 lanes stay unbuilt (nothing here serves the native map)
    rig = build_rig(regmap=R.SPLIT_MAP, lockstep_watchdog=lockstep_watchdog, **kw)
    return ProfileRig(rig, layout, lockstep_watchdog, lockstep_hold_s)


class ProfileHandle:
    """A profile served from a daemon thread of this process (tests):
    ``addresses`` {device: (host, port)}, ``call(fn)`` on the server's thread, ``inject``."""

    def __init__(self, prig: ProfileRig, host: str = "127.0.0.1", free_ports: bool = True,
                 event_loop: str = "auto", max_connections: int = 64):
        import threading

        from .server import new_event_loop

        self.prig = prig
        self._loop = new_event_loop(event_loop)
        self._server = ProfileServer(prig, max_connections)
        self._error: BaseException | None = None
        ready = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(self._server.start(host, free_ports))
            except BaseException as exc:  # reported to the constructor
                self._error = exc
                ready.set()
                return
            ready.set()
            self._loop.run_forever()
            self._loop.run_until_complete(self._server.close())
            self._loop.close()

        self._thread = threading.Thread(target=run, daemon=True, name="brakebench-profile-emu")
        self._thread.start()
        ready.wait(10)
        if self._error is not None:
            raise self._error
        self.addresses = dict(self._server.addresses)

    def call(self, fn: Callable[[ProfileRig], object], timeout_s: float = 10.0):
        async def _do():
            return fn(self.prig)

        return asyncio.run_coroutine_threadsafe(_do(), self._loop).result(timeout_s)

    def inject(self, device: str | None = None, **kw) -> None:
        self.call(lambda p: p.inject(device, **kw))

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self) -> ProfileHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def run_profile_in_thread(profile, host: str = "127.0.0.1", free_ports: bool = True,
                          event_loop: str = "auto", **kw) -> ProfileHandle:
    return ProfileHandle(build_profile_rig(profile, **kw), host, free_ports, event_loop)


async def serve_profile(prig: ProfileRig, args, sched, loop_name: Callable) -> None:
    """``brakebench emulator --profile``'s server until SIGINT/SIGTERM: one line per device
    (:func:`device_line`), then the ``listening on`` line of the first port."""
    import signal

    srv = ProfileServer(prig, args.max_connections)
    await srv.start(args.host, args.free_ports)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    for spec in prig.layout.devices:
        h, p = srv.addresses[spec.name]
        print(device_line(spec.name, spec.unit, h, p), flush=True)
    rig = prig.rig
    first = srv.listeners[0]
    print(
        f"brakebench emulator: listening on {first.host}:{first.port} (mode {rig.options.mode}, "
        f"profile {prig.layout.name}, {len(prig.devices)} devices on {len(srv.listeners)} "
        f"ports, fidelity {rig.plant.config.fidelity.level}, plant engine {rig.plant.engine}, "
        f"event loop {loop_name(loop)}, design {rig.plant.design.name}, test unit off, "
        f"master key off, priority {sched.priority}"
        + (f", refused: {sched.refused}" if sched.refused else "") + ")",
        flush=True,
    )
    await stop.wait()
    sched.release()
    await srv.close()
