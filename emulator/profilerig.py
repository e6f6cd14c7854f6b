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
import struct
from collections.abc import Callable
from dataclasses import dataclass

from brakebench.device.codec import (
    NONFINITE_F32,
    decode_value,
    encode_value,
    float32_words_unchecked,
)
from brakebench.device.layout import RigLayout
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

from .errors import GATEWAY_TARGET, ILLEGAL_ADDRESS, ILLEGAL_FUNCTION, ILLEGAL_VALUE, ModbusError
from .eventloop import timer_delay_s
from .inputs import INPUT_NAMES
from .profiledevices import (  # noqa: F401 - the device lines: re-exported
    DEVICE_LINE,
    AmplifierBank,
    ProfileDevice,
    device_line,
    parse_device_line,
)
from .rig import LOCKSTEP_PERIOD_RANGE_US, WATCHDOG_RANGE_MS, EmulatedRig

_IDX = {n: i for i, n in enumerate(INPUT_NAMES)}
#: plant readings by role: index into the rig's input values (EmulatedRig.sample)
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
#: replies wait up to 2 s: runtime/bench/bench.py)
LOCKSTEP_HOLD_S = 1.0


@dataclass(slots=True)
class Hold:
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
        self.devices = {d.name: ProfileDevice(d, layout.signals_of(d.name)) for d in layout.devices}
        self.by_unit: dict[tuple[str, int, int], ProfileDevice] = {}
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
        rig.drive_with(self.bank)  # the plant's time keeping sees the four amplifiers as one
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
        self._holds: list[Hold] = []
        self.hold_override_s = lockstep_hold_s
        self._counter = 0  # the heartbeat of a device without one: every write is valid
        self._sample: list | None = None
        self.requests = 0
        self.exceptions = 0

    # -- the plant's readings ------------------------------------------------------------------
    def _readings(self) -> list:
        self._sample = self.rig.sample(self._sample)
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
            f = amp.fault_bits
            return ((b.get("fault", 0) if f else 0)
                    | (b.get("enabled", 0) if amp.bits & _ENABLE and not f else 0))
        if name == "status":
            return self.bank.status_int(self.lockstep)
        if name == "faults":
            return self.bank.fault_bits
        if name == "heartbeat_echo":
            return self.bank.heartbeat_echo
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
    def check_read(dev: ProfileDevice, table: Table, address: int, count: int) -> None:
        """Exception 02 unless every address lies on the device's signals of ``table`` (or a
        small gap between two of them)."""
        readable = dev.readable[table]
        if any(a not in readable for a in range(address, address + count)):
            raise ModbusError(ILLEGAL_ADDRESS, f"{dev.name}: {table.value} {address}+{count} "
                                               "outside its signals")

    def read_words(self, dev: ProfileDevice, table: Table, address: int, count: int) -> list[int]:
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

    def write_words(self, dev: ProfileDevice, table: Table, address: int, words, now_s: float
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

    def _command(self, dev: ProfileDevice, now_s: float) -> None:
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
            self.rig.step_period()
        self.cycle += 1
        if self._holds:
            due = [h for h in self._holds if h.n <= self.cycle]
            self._holds = [h for h in self._holds if h.n > self.cycle]
            for h in due:
                self._release(h)

    def _release(self, h: Hold) -> None:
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

    def _expire(self, h: Hold) -> None:
        if h in self._holds:
            self._holds.remove(h)
        self._release(h)

    # -- requests ------------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        self.rig.tick(now_s)

    def handle(self, dev: ProfileDevice | None, unit: int, pdu: bytes, now_s: float
               ) -> bytes | Hold:
        """One request PDU to ``dev`` -> the response PDU, or a :class:`Hold` (lockstep: a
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

    def _serve(self, dev: ProfileDevice, fc: int, pdu: bytes, now_s: float) -> bytes | Hold:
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

    def _read_reply(self, dev: ProfileDevice, fc: int, table: Table, addr: int, count: int
                    ) -> bytes:
        words = self.read_words(dev, table, addr, count)
        if table.is_bits:
            out = bytearray((count + 7) // 8)
            for k, b in enumerate(words):
                if b:
                    out[k // 8] |= 1 << (k % 8)
            return bytes((fc, len(out))) + bytes(out)
        return struct.pack(f">BB{count}H", fc, 2 * count, *words)

    def _maybe_hold(self, key: tuple, dev: ProfileDevice, finish: Callable[[], bytes]
                    ) -> bytes | Hold:
        if not self.lockstep:
            return finish()
        n = self._served.get(key, 0) + 1
        if self.cycle >= n:
            self._served[key] = self.cycle
            return finish()
        return Hold(key, n, finish)

    def hold(self, h: Hold, dev: ProfileDevice, deliver: Callable[[bytes], None]) -> None:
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




def build_profile_rig(profile, lockstep_watchdog: bool = False,
                      lockstep_hold_s: float | None = None, **kw) -> ProfileRig:
    """A :class:`ProfileRig` for ``profile`` (a path, dict or DeviceProfile with ``devices``,
    or a RigLayout);
    ``kw`` as :func:`brakebench.emulator.server.build_rig` (design, mode, script, ...)."""
    from brakebench.device import registers as R
    from brakebench.device.profile import DeviceProfile, ProfileError, load_profile

    from .build import build_rig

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

