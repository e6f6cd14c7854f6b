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

Sharing (a rig is driven by one master, not by whoever writes last). With a *master key*
(:class:`Arbiter` ``key``; the emulator reads it from ``BRAKEBENCH_RIG_KEY``), the masters
are the connections that wrote that key to the ``master_key`` registers (one FC16 of all four
words, answered like any FC16 and never stored: the words read 0); a keyed connection commands
at once, whatever other connection held the place, and keeps it until it closes. A wrong key
gets exception 03 and the connection is closed. Every write from an unkeyed connection to a
rig unit is refused with exception 06 (server device busy) and counted. Without a key, the
connection whose write reached the command registers (ENABLE, heartbeat, currents) is the
*commanding master*: while it keeps writing (its last write younger than the comms watchdog
timeout) a write from any other connection to a rig unit is refused the same way; a master
that closes or falls silent past the watchdog timeout (the brakes are released by then) frees
the place. Reads stay open to everyone. The test unit (off unless the emulator is started with
``--test-unit``) is exempt (fault injection).

Fairness and memory (:class:`Fairness`): a master's requests are served as they arrive, up to
:data:`BATCH` pipelined ones per turn of the event loop. Every other connection ("stranger")
waits in one round-robin queue served one request per turn, so a master's request waits for at
most one stranger's; the strangers together get at most :data:`STRANGER_SHARE` of each
:data:`STRANGER_WINDOW_S` of serving time (then they wait for the next window), and a stranger
buffers at most :data:`STRANGER_READ_HIGH_WATER` bytes of requests (the kernel's buffers hold
back the rest). At most ``max_connections`` connections: a new one over the cap closes the
stranger idle the longest (a master is never closed for it), so the bench's reconnect always
finds a slot; strangers idle for ``idle_timeout_s`` are closed. A client that does not read its
replies stops being read once :data:`WRITE_HIGH_WATER` bytes of replies wait for it, so no
client can grow the emulator's memory or starve another.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable

from brakebench.device.registers import TEST_UNIT_ID

from brakebench.realtime.scheduling import thread_cpu_s

from .errors import (
    DEVICE_BUSY,
    ILLEGAL_FUNCTION,
    ILLEGAL_VALUE,
    ModbusError,
)
from .errors import exception_pdu as _exc
from .eventloop import is_uvloop, timer_delay_s  # noqa: F401 - re-exported
from .sharing import (  # noqa: F401 - re-exported: the server's sharing rules
    STRANGER_SHARE,
    STRANGER_WINDOW_S,
    Arbiter,
    Fairness,
    key_words,
)

#: pipelined requests served per connection per turn of the event loop
BATCH = 16
#: reply bytes queued for one connection before its requests stop being read
WRITE_HIGH_WATER = 64 * 1024
#: request bytes buffered per connection (more than one full turn's worth is never needed)
READ_HIGH_WATER = 64 * 1024
#: request bytes buffered per stranger (a connection that is not a master)
STRANGER_READ_HIGH_WATER = 4096
_MBAP = struct.Struct(">HHHB")
_ADDR_COUNT = struct.Struct(">HH")
_FC23_HEAD = struct.Struct(">HHHHB")
#: Compiled word and reply formats by register count (struct's own format cache is keyed by
#: the format string, which would still be built and hashed per request).
_WORDS = {n: struct.Struct(f">{n}H") for n in range(1, 126)}
_READ_REPLY = {fc: {n: struct.Struct(f">BB{n}H") for n in range(1, 126)} for fc in (3, 23)}


def handle_pdu(rig, unit: int, pdu: bytes, now_s: float) -> bytes:
    """One request PDU to ``rig`` (an :class:`~brakebench.emulator.rig.EmulatedRig`) ->
    response PDU (exceptions included). Never raises for bad input."""
    fc = pdu[0]
    rig.on_request(now_s)
    if (rig.exception_code and unit != TEST_UNIT_ID
            and rig.exception_unit in (0, unit)):  # injected: refuse, execute nothing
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


class ModbusServerProtocol(asyncio.Protocol):
    def __init__(
        self,
        rig,
        registry: set,
        clock: Callable[[], float],
        on_request: Callable[[], None] | None = None,
        arbiter: Arbiter | None = None,
        max_connections: int = 64,
        charge: Callable[[float, float], None] | None = None,
        fair: Fairness | None = None,
    ):
        self.rig = rig
        self.registry = registry
        self.clock = clock
        self.on_request = on_request
        self.arbiter = arbiter
        self.max_connections = max_connections
        self.charge = charge  # (cpu seconds, now): the emulator's real-time CPU budget
        self.fair = fair  # None: every connection is served as a master is
        self.last_active = clock()  #: when it connected or last sent a request
        self.closed_for = ""  #: why the server closed it ("evicted", "idle")
        self.buf = bytearray()
        self.transport: asyncio.Transport | None = None
        self._pending: list[tuple[float, bytes]] = []
        self._flush_handle: asyncio.TimerHandle | None = None
        self._write_paused = False
        self._read_paused = False
        self._more: asyncio.Handle | None = None

    def _protected(self) -> bool:
        return self.arbiter is not None and self.arbiter.is_master(self)

    def connection_made(self, transport) -> None:
        self.transport = transport
        if len(self.registry) >= self.max_connections:
            # over the cap: make room by closing the stranger idle the longest (never a
            # master), so a master's reconnect always gets in; with none, refuse at once (RST)
            victims = [c for c in self.registry if not c._protected()]
            if self.fair is None or not victims:
                transport.abort()
                return
            v = min(victims, key=lambda c: c.last_active)
            v.closed_for = "evicted"
            v.abort()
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

    def abort(self) -> None:
        """Close at once (RST), with nothing more served; ``connection_lost`` follows."""
        t = self.transport
        if t is not None:
            self.registry.discard(self)
            if self.arbiter is not None:
                self.arbiter.closed(self)
            t.abort()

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
        hw = (READ_HIGH_WATER if self.fair is None or self._protected()
              else STRANGER_READ_HIGH_WATER)
        want_pause = self._write_paused or len(self.buf) >= hw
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
        if self.fair is not None and not self._protected():
            if len(self.buf) >= 7:
                self.fair.want(self)  # a stranger: served from the queue, one at a time
            self._update_reading()
            return
        more = self._serve_counted(BATCH)
        if more and self._more is None and self.transport is not None:
            # more complete requests wait: serve them on a later turn, after the others
            self._more = asyncio.get_running_loop().call_soon(self._continue)
        self._update_reading()

    def _serve_counted(self, limit: int) -> bool:
        """:meth:`_serve`, its CPU charged to the real-time budget (``charge``)."""
        charge = self.charge
        if charge is None:
            return self._serve(limit)
        c0 = thread_cpu_s()
        more = self._serve(limit)
        charge(thread_cpu_s() - c0, self.clock())
        return more

    #: a subclass holds the connection's later requests back while one is unanswered
    _held = False

    def _serve(self, limit: int = BATCH) -> bool:
        """Frame and answer (:meth:`_answer`) up to ``limit`` complete requests; True if
        another one is waiting."""
        buf = self.buf
        served = 0
        while len(buf) >= 7 and not self._held:
            if served >= limit or self._write_paused:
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
            self.last_active = now
            if not self._answer(tid, unit, pdu, now):
                return False
        return False

    def _answer(self, tid: int, unit: int, pdu: bytes, now: float) -> bool:
        """Answer one request; False stops serving this connection's buffer (closed, or the
        rig asked to drop its connections)."""
        arb = self.arbiter
        rig = self.rig
        lane = rig.fc23_lane
        bad_key = False
        if (lane is not None and pdu[0] == 23 and unit == lane[0] and len(pdu) == lane[2]
                and pdu[1:10] == lane[1] and not rig.injecting
                and (arb is None or arb.keep(self, now))):
            resp = rig.fc23_cycle(pdu, now)  # the cycle's own FC23: handle_pdu's steps
        else:
            resp = None
            if arb is not None:
                bad = arb.bad_keys
                resp = arb.claim(self, unit, pdu)  # a write of the master key
                bad_key = arb.bad_keys != bad
                if resp is None and not arb.allow(self, unit, pdu[0], pdu, now):
                    resp = _exc(pdu[0], DEVICE_BUSY)  # another master commands the rig
            if resp is None:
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
        if bad_key:  # a wrong key: the reply, then the connection goes
            self.close()
            self.buf.clear()
            return False
        return not (self.rig.drop_requested or self.transport is None)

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
