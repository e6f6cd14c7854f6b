"""A small asyncio Modbus TCP server (FC3, FC6, FC16, FC23) in front of an :class:`EmulatedRig`.

Why not pymodbus' server: it spends ~80-95 us of CPU per transaction on a 2-vCPU VM;
this one does the framing with ``struct`` directly (see ``bench/bench_emulator.py`` for the
figure on this machine), and it gives the emulator exact control over FC23 ordering (write,
then -- lockstep -- plant step, then read), exception replies and injected faults. Realtime:
each request first integrates the plant to its arrival time (``EmulatedRig.on_request``), so
there is no plant work between requests.

Protocol handling: MBAP header with protocol id 0 and a length of 2..254 bytes, else the
connection is closed (a TCP stream cannot be resynchronised). Unknown function codes get
exception 01, bad counts or byte counts 03, addresses outside a unit's image or writes to a
read-only register 02, unknown unit ids 0B (gateway target failed to respond). Requests on
one connection are answered in order; an injected reply delay holds back that connection's
replies only.

Sharing (a rig is driven by one master, not by whoever writes last): the connection whose
write reached the command registers (ENABLE, heartbeat, currents) is the *commanding master*.
While it keeps writing (its last write younger than the comms watchdog timeout), a write from
any other connection to a rig unit is refused with exception 06 (server device busy) and
counted; reads stay open. A master that closes or falls silent past the watchdog timeout (the
brakes are released by then) frees the place. The test unit is exempt (fault injection).

Fairness and memory: at most ``max_connections`` connections (later ones are closed on
accept); each connection serves at most :data:`BATCH` pipelined requests per turn of the event
loop, then yields to the others; a client that does not read its replies stops being read once
:data:`WRITE_HIGH_WATER` bytes of replies wait for it (the kernel's buffers then hold back the
client), so no client can grow the emulator's memory or starve another.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Callable

from brakebench.device.registers import TEST_UNIT_ID

from .priority import thread_cpu_s
from .rig import ILLEGAL_FUNCTION, ILLEGAL_VALUE, EmulatedRig, ModbusError

#: pipelined requests served per connection per turn of the event loop
BATCH = 16
#: reply bytes queued for one connection before its requests stop being read
WRITE_HIGH_WATER = 64 * 1024
#: request bytes buffered per connection (more than one full turn's worth is never needed)
READ_HIGH_WATER = 64 * 1024
#: Modbus exception 06: server device busy (another master commands the rig)
DEVICE_BUSY = 0x06
_WRITE_FCS = frozenset((6, 16, 23))
_MBAP = struct.Struct(">HHHB")
_ADDR_COUNT = struct.Struct(">HH")
_FC23_HEAD = struct.Struct(">HHHHB")
#: Compiled word and reply formats by register count (struct's own format cache is keyed by
#: the format string, which would still be built and hashed per request).
_WORDS = {n: struct.Struct(f">{n}H") for n in range(1, 126)}
_READ_REPLY = {fc: {n: struct.Struct(f">BB{n}H") for n in range(1, 126)} for fc in (3, 23)}


def is_uvloop(loop: asyncio.AbstractEventLoop) -> bool:
    return type(loop).__module__.startswith("uvloop")


def timer_delay_s(loop: asyncio.AbstractEventLoop, wait_s: float) -> float:
    """The delay to give ``loop.call_later`` so the callback runs no earlier than ``wait_s``
    from now. uvloop's timers round to whole milliseconds (libuv), so there it is rounded up to
    the next millisecond; asyncio's own loop keeps the float."""
    if wait_s <= 0.0:
        return 0.0
    if is_uvloop(loop):
        return math.ceil(wait_s * 1e3) * 1e-3
    return wait_s


def _exc(fc: int, code: int) -> bytes:
    return bytes((fc | 0x80, code))


def handle_pdu(rig: EmulatedRig, unit: int, pdu: bytes, now_s: float) -> bytes:
    """One request PDU -> response PDU (exceptions included). Never raises for bad input."""
    fc = pdu[0]
    rig.on_request(now_s)
    if rig.exception_code and unit != TEST_UNIT_ID:  # injected: refuse, execute nothing
        return _exc(fc, rig.exception_code)
    try:
        if fc == 3:
            if len(pdu) != 5:
                raise ModbusError(ILLEGAL_VALUE, "FC3 length")
            addr, count = _ADDR_COUNT.unpack_from(pdu, 1)
            if not 1 <= count <= 125:
                raise ModbusError(ILLEGAL_VALUE, "FC3 count")
            words = rig.read(unit, addr, count, now_s)
            return _READ_REPLY[3][count].pack(3, 2 * count, *words)
        if fc == 6:
            if len(pdu) != 5:
                raise ModbusError(ILLEGAL_VALUE, "FC6 length")
            addr, value = struct.unpack_from(">HH", pdu, 1)
            rig.write(unit, addr, [value], now_s)
            return bytes(pdu)
        if fc == 16:
            if len(pdu) < 6:
                raise ModbusError(ILLEGAL_VALUE, "FC16 length")
            addr, count, bc = struct.unpack_from(">HHB", pdu, 1)
            if not 1 <= count <= 123 or bc != 2 * count or len(pdu) != 6 + bc:
                raise ModbusError(ILLEGAL_VALUE, "FC16 count")
            rig.write(unit, addr, list(_WORDS[count].unpack_from(pdu, 6)), now_s)
            return struct.pack(">BHH", 16, addr, count)
        if fc == 23:
            if len(pdu) < 10:
                raise ModbusError(ILLEGAL_VALUE, "FC23 length")
            raddr, rcount, waddr, wcount, bc = _FC23_HEAD.unpack_from(pdu, 1)
            if (
                not 1 <= rcount <= 125
                or not 1 <= wcount <= 121
                or bc != 2 * wcount
                or len(pdu) != 10 + bc
            ):
                raise ModbusError(ILLEGAL_VALUE, "FC23 count")
            # The spec performs the write before the read: a lockstep plant steps in between.
            rig.write(unit, waddr, list(_WORDS[wcount].unpack_from(pdu, 10)), now_s)
            words = rig.read(unit, raddr, rcount, now_s)
            return _READ_REPLY[23][rcount].pack(23, 2 * rcount, *words)
        raise ModbusError(ILLEGAL_FUNCTION, f"function {fc}")
    except ModbusError as exc:
        return _exc(fc, exc.code)


def _write_span(fc: int, pdu: bytes) -> tuple[int, int] | None:
    """(first address, count) a write PDU writes, or None if it is malformed."""
    if fc == 6 and len(pdu) >= 3:
        return struct.unpack_from(">H", pdu, 1)[0], 1
    if fc == 16 and len(pdu) >= 5:
        return struct.unpack_from(">HH", pdu, 1)
    if fc == 23 and len(pdu) >= 9:
        return struct.unpack_from(">HH", pdu, 5)
    return None


class Arbiter:
    """Who commands the rig (see the module docstring): shared by a server's connections."""

    def __init__(self, rig: EmulatedRig, single_master: bool = True):
        self.rig = rig
        self.single_master = single_master
        self.master: object | None = None
        self.master_t = -math.inf
        self.refused = 0  #: writes refused from other connections
        self.takeovers = 0  #: times the place changed hands while a master had held it
        self._cmd_regs = frozenset(
            (sg.unit_id, a) for sg in rig.regmap.block("command")
            for a in range(sg.address, sg.end))

    def allow(self, conn: object, unit: int, fc: int, pdu: bytes, now_s: float) -> bool:
        if not self.single_master or fc not in _WRITE_FCS or unit == TEST_UNIT_ID:
            return True
        live = (self.master is not None and self.master is not conn
                and now_s - self.master_t <= self.rig.amp.watchdog_timeout_s)
        span = _write_span(fc, pdu)
        commands = span is not None and any(
            (unit, a) in self._cmd_regs for a in range(span[0], span[0] + min(span[1], 125)))
        if live:
            self.refused += 1
            return False
        if commands:
            if self.master is not None and self.master is not conn:
                self.takeovers += 1
            self.master, self.master_t = conn, now_s
        elif self.master is conn:
            self.master_t = now_s
        return True

    def keep(self, conn: object, now_s: float) -> bool:
        """:meth:`allow` for a write to the command registers from ``conn`` when ``conn``
        already commands the rig (or every connection may write): True, and the place is
        held; False: ask :meth:`allow`."""
        if not self.single_master:
            return True
        if self.master is conn:
            self.master_t = now_s
            return True
        return False

    def closed(self, conn: object) -> None:
        if self.master is conn:
            self.master = None


class ModbusServerProtocol(asyncio.Protocol):
    def __init__(
        self,
        rig: EmulatedRig,
        registry: set,
        clock: Callable[[], float],
        on_request: Callable[[], None] | None = None,
        arbiter: Arbiter | None = None,
        max_connections: int = 64,
        charge: Callable[[float, float], None] | None = None,
    ):
        self.rig = rig
        self.registry = registry
        self.clock = clock
        self.on_request = on_request
        self.arbiter = arbiter
        self.max_connections = max_connections
        self.charge = charge  # (cpu seconds, now): the emulator's real-time CPU budget
        self.buf = bytearray()
        self.transport: asyncio.Transport | None = None
        self._pending: list[tuple[float, bytes]] = []
        self._flush_handle: asyncio.TimerHandle | None = None
        self._write_paused = False
        self._read_paused = False
        self._more: asyncio.Handle | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport
        if len(self.registry) >= self.max_connections:
            transport.abort()  # over the cap: refuse at once (RST), hold no state for it
            return
        self.registry.add(self)
        transport.set_write_buffer_limits(high=WRITE_HIGH_WATER)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            import socket

            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass

    def connection_lost(self, exc) -> None:
        self.registry.discard(self)
        if self.arbiter is not None:
            self.arbiter.closed(self)
        if self._flush_handle is not None:
            self._flush_handle.cancel()
        if self._more is not None:
            self._more.cancel()
        self.transport = None

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    # -- flow control: a client that does not read its replies is not read either
    def pause_writing(self) -> None:
        self._write_paused = True
        self._update_reading()

    def resume_writing(self) -> None:
        self._write_paused = False
        self._update_reading()
        self._continue()

    def _update_reading(self) -> None:
        t = self.transport
        if t is None or t.is_closing():
            return
        want_pause = self._write_paused or len(self.buf) >= READ_HIGH_WATER
        if want_pause and not self._read_paused:
            t.pause_reading()
            self._read_paused = True
        elif not want_pause and self._read_paused:
            t.resume_reading()
            self._read_paused = False

    def data_received(self, data: bytes) -> None:
        self.buf += data
        self._continue()

    def _continue(self) -> None:
        self._more = None
        if self.transport is None or self._write_paused:
            return
        charge = self.charge
        if charge is None:
            more = self._serve()
        else:
            c0 = thread_cpu_s()
            more = self._serve()
            charge(thread_cpu_s() - c0, self.clock())
        if more and self._more is None and self.transport is not None:
            # more complete requests wait: serve them on a later turn, after the others
            self._more = asyncio.get_running_loop().call_soon(self._continue)
        self._update_reading()

    def _serve(self) -> bool:
        """Serve up to :data:`BATCH` complete requests; True if another one is waiting."""
        buf = self.buf
        served = 0
        while len(buf) >= 7:
            if served >= BATCH or self._write_paused:
                return len(buf) >= 6 + _MBAP.unpack_from(buf, 0)[2]
            served += 1
            tid, pid, length, unit = _MBAP.unpack_from(buf, 0)
            if pid != 0 or not 2 <= length <= 254:
                self.close()
                buf.clear()
                return False
            if len(buf) < 6 + length:
                return False
            pdu = bytes(buf[7 : 6 + length])
            del buf[: 6 + length]
            now = self.clock()
            arb = self.arbiter
            rig = self.rig
            lane = rig.fc23_lane
            if (lane is not None and pdu[0] == 23 and unit == lane[0] and len(pdu) == lane[2]
                    and pdu[1:10] == lane[1] and not rig.injecting
                    and (arb is None or arb.keep(self, now))):
                resp = rig.fc23_cycle(pdu, now)  # the cycle's own FC23: handle_pdu's steps
            elif arb is not None and not arb.allow(self, unit, pdu[0], pdu, now):
                resp = _exc(pdu[0], DEVICE_BUSY)  # another master commands the rig
            else:
                resp = handle_pdu(self.rig, unit, pdu, now)
            frame = _MBAP.pack(tid, 0, len(resp) + 1, unit) + resp
            delay = self.rig.reply_delay_s
            if delay > 0 or self._pending:
                self._pending.append((time.monotonic() + delay, frame))
                self._schedule_flush()
            else:
                self.transport.write(frame)
            if self.on_request is not None:
                self.on_request()
            if self.rig.drop_requested or self.transport is None:
                return False
        return False

    def _schedule_flush(self) -> None:
        if self._flush_handle is not None or not self._pending:
            return
        loop = asyncio.get_running_loop()
        wait = timer_delay_s(loop, self._pending[0][0] - time.monotonic())
        self._flush_handle = loop.call_later(wait, self._flush)

    def _flush(self) -> None:
        self._flush_handle = None
        now = time.monotonic()
        while self._pending and self._pending[0][0] <= now:
            _, frame = self._pending.pop(0)
            if self.transport is not None and not self.transport.is_closing():
                self.transport.write(frame)
        self._schedule_flush()


class ListTransport:
    """An asyncio transport that keeps what is written to it, in ``out``: drives a
    :class:`ModbusServerProtocol` in-process, without a socket or an event loop
    (``bench/bench_emulator_request.py``, the tests)."""

    def __init__(self):
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(data)

    def is_closing(self) -> bool:
        return False

    def close(self) -> None:
        pass

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        pass

    def get_extra_info(self, name: str, default=None):
        return default

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass
