"""A small asyncio Modbus TCP server (FC3, FC6, FC16, FC23) in front of an :class:`EmulatedRig`.

Why not pymodbus' server: FINDINGS measured ~80-95 us of server CPU per pymodbus transaction;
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
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable

from brakebench.device.registers import TEST_UNIT_ID

from .priority import thread_cpu_s
from .rig import ILLEGAL_FUNCTION, ILLEGAL_VALUE, EmulatedRig, ModbusError

_MBAP = struct.Struct(">HHHB")
_ADDR_COUNT = struct.Struct(">HH")
_FC23_HEAD = struct.Struct(">HHHHB")
#: Compiled word and reply formats by register count (struct's own format cache is keyed by
#: the format string, which would still be built and hashed per request).
_WORDS = {n: struct.Struct(f">{n}H") for n in range(1, 126)}
_READ_REPLY = {fc: {n: struct.Struct(f">BB{n}H") for n in range(1, 126)} for fc in (3, 23)}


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


class ModbusServerProtocol(asyncio.Protocol):
    def __init__(
        self,
        rig: EmulatedRig,
        registry: set,
        clock: Callable[[], float],
        on_request: Callable[[], None] | None = None,
        charge: Callable[[float, float], None] | None = None,
    ):
        self.rig = rig
        self.registry = registry
        self.clock = clock
        self.on_request = on_request
        self.charge = charge  # (cpu seconds, now): the emulator's real-time CPU budget
        self.buf = bytearray()
        self.transport: asyncio.Transport | None = None
        self._pending: list[tuple[float, bytes]] = []
        self._flush_handle: asyncio.TimerHandle | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.registry.add(self)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            import socket

            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass

    def connection_lost(self, exc) -> None:
        self.registry.discard(self)
        if self._flush_handle is not None:
            self._flush_handle.cancel()

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        charge = self.charge
        if charge is None:
            self._serve(data)
            return
        c0 = thread_cpu_s()
        self._serve(data)
        charge(thread_cpu_s() - c0, self.clock())

    def _serve(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        while len(buf) >= 7:
            tid, pid, length, unit = _MBAP.unpack_from(buf, 0)
            if pid != 0 or not 2 <= length <= 254:
                self.close()
                return
            if len(buf) < 6 + length:
                return
            pdu = bytes(buf[7 : 6 + length])
            del buf[: 6 + length]
            now = self.clock()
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
            if self.rig.drop_requested:
                return

    def _schedule_flush(self) -> None:
        if self._flush_handle is not None or not self._pending:
            return
        loop = asyncio.get_running_loop()
        wait = max(0.0, self._pending[0][0] - time.monotonic())
        self._flush_handle = loop.call_later(wait, self._flush)

    def _flush(self) -> None:
        self._flush_handle = None
        now = time.monotonic()
        while self._pending and self._pending[0][0] <= now:
            _, frame = self._pending.pop(0)
            if self.transport is not None and not self.transport.is_closing():
                self.transport.write(frame)
        self._schedule_flush()
