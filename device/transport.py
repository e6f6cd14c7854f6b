"""The connections of a multi-device rig and the Modbus TCP transactions on them.

:class:`Transport` owns one connection per ``host:port`` (:class:`Conn`: the devices sharing
it, by unit) and runs one *job* per connection, all at once (:meth:`Transport.serve`). A job
is a generator: it yields one request at a time, ``(device, transfer, words, the FC23 pair's
read or None)``, is sent the reply (a read's words, bits as 0/1) or thrown the
:class:`Failure`, and returns its result. How the connections are served is its
``concurrency`` (:data:`CONCURRENCY`):

* ``select`` - every connection's request in flight at once from the calling thread, raw
  Modbus TCP frames (:func:`request_frame`) on non-blocking sockets multiplexed in
  ``select(2)`` (the default);
* ``threads`` - a pymodbus client per connection, each beyond the first in its own
  :class:`Worker` thread (the calling thread serves the first);
* ``serial`` - the pymodbus clients one after another (not concurrent: for comparison).

A transport failure (timeout, lost connection, a reply that is not this request's) drops the
connection: it is not used again, so no late reply can be taken for the next request's.
"""

from __future__ import annotations

import queue
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from .protocol import DeviceDisconnected, DeviceError, DeviceException, DeviceTimeout

#: how the connections of one cycle are served (bench/bench_profile_rig.py measures them)
CONCURRENCY = ("select", "threads", "serial")
_INCOMPLETE = object()
#: a reply's MBAP header and function code: transaction, protocol, length, unit, function
_MBAP = struct.Struct(">HHHBB")


def request_frame(tid: int, unit: int, t, words, read) -> bytes:
    """The Modbus TCP frame of one request (``t`` a transfer; FC23: ``t`` the write, ``read``
    the read)."""
    fc = t.function
    if fc in (1, 2, 3, 4):
        pdu = struct.pack(">BHH", fc, t.address, t.count)
    elif fc == 16:
        n = len(words)
        pdu = struct.pack(f">BHHB{n}H", 16, t.address, n, 2 * n, *words)
    elif fc == 6:
        pdu = struct.pack(">BHH", 6, t.address, words[0])
    elif fc == 23:
        n = len(words)
        pdu = struct.pack(f">BHHHHB{n}H", 23, read.address, read.count, t.address, n, 2 * n,
                          *words)
    elif fc == 5:
        pdu = struct.pack(">BHH", 5, t.address, 0xFF00 if words[0] else 0)
    elif fc == 15:
        n = len(words)
        b = bytearray((n + 7) // 8)
        for i, w in enumerate(words):
            if w:
                b[i >> 3] |= 1 << (i & 7)
        pdu = struct.pack(">BHHB", 15, t.address, n, len(b)) + bytes(b)
    else:
        raise ValueError(f"function {fc}: not a request this client makes")
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


class Failure(Exception):
    """A transfer failed: the DeviceError to raise, once every amplifier has been released."""

    def __init__(self, error: DeviceError, connection_ok: bool):
        super().__init__(str(error))
        self.error = error
        self.connection_ok = connection_ok


@dataclass(eq=False)
class Conn:
    """One TCP connection (one host:port) and the plans of the devices behind it."""

    host: str
    port: int
    timeout_s: float
    plans: list = field(default_factory=list)
    client: ModbusTcpClient | None = None  #: threads, serial
    sock: socket.socket | None = None  #: select
    worker: Worker | None = None
    ok: bool = False
    tid: int = 0
    buf: bytearray = field(default_factory=bytearray)

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"


class Worker:
    """A thread that runs one connection's jobs: ``submit`` hands it one, ``result`` waits."""

    def __init__(self, name: str):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        jobs, done = self._jobs, self._done
        while True:
            job = jobs.get()
            if job is None:
                return
            try:
                done.put((True, job()))
            except BaseException as exc:  # noqa: BLE001 - handed back to the cycle
                done.put((False, exc))

    def submit(self, job: Callable[[], object]) -> None:
        self._jobs.put(job)

    def result(self):
        ok, value = self._done.get()
        if ok:
            return value
        raise value

    def stop(self) -> None:
        self._jobs.put(None)


class Transport:
    """The connections of a rig (``conns``, one per host:port) served as ``concurrency`` says."""

    def __init__(self, conns: tuple[Conn, ...], concurrency: str):
        if concurrency not in CONCURRENCY:
            raise ValueError(f"concurrency: must be one of {list(CONCURRENCY)}, "
                             f"got {concurrency!r}")
        self.conns = conns
        self.concurrency = concurrency

    def start_workers(self) -> None:
        """``threads``: a worker for every connection but the first (the caller serves it)."""
        if self.concurrency == "threads":
            for c in self.conns[1:]:
                c.worker = Worker(f"brakebench-modbus-{c.where}")

    def close(self) -> None:
        for c in self.conns:
            w, c.worker = c.worker, None
            if w is not None:
                w.stop()
            self.drop(c)
            c.client = c.sock = None

    def serve(self, gens: dict, timeout_s: float | None = None) -> tuple[dict, list]:
        """Run one job per connection, all at once: ({conn: result}, [failures])."""
        if self.concurrency == "select":
            return self.multiplex(gens, timeout_s)
        results: dict = {}
        failures: list[Failure] = []
        for c, g in gens.items():  # the workers first, so every connection works at once
            if c.worker is not None:
                c.worker.submit(lambda c=c, g=g: self.drive(c, g))
        for c, g in gens.items():
            try:  # every worker's result is collected, whatever happened to the others
                results[c] = self.drive(c, g) if c.worker is None else c.worker.result()
            except Failure as f:
                failures.append(f)
            except Exception as exc:  # noqa: BLE001 - a surprise is a failure like the others
                failures.append(self.surprise(c, exc))
        return results, failures

    def surprise(self, c: Conn, exc: Exception) -> Failure:
        names = ", ".join(p.device.name for p in c.plans)
        return Failure(DeviceError(f"{names} (modbus://{c.where}): {type(exc).__name__}: "
                                    f"{exc}"), c.ok)

    def drive(self, c: Conn, gen):
        """Run one job with the connection's pymodbus client (threads, serial)."""
        try:
            req = next(gen)
            while True:
                try:
                    res = self.transfer(c, *req)
                except Failure as f:
                    req = gen.throw(f)
                    continue
                req = gen.send(res)
        except StopIteration as stop:
            return stop.value

    def multiplex(self, gens: dict, timeout_s: float | None) -> tuple[dict, list]:
        """Run one job per connection over raw non-blocking sockets, every connection's
        request in flight at once, in ``select(2)``: ({conn: result}, [failures])."""
        results: dict = {}
        failures: list[Failure] = []
        active: dict[int, list] = {}  # fd -> [conn, job, request, deadline]
        clock = time.monotonic

        def advance(c: Conn, gen, how: int, arg) -> None:
            while True:
                try:
                    req = next(gen) if how == 0 else gen.send(arg) if how == 1 else gen.throw(arg)
                except StopIteration as stop:
                    results[c] = stop.value
                    return
                except Failure as f:
                    failures.append(f)
                    return
                except Exception as exc:  # noqa: BLE001 - as in _serve
                    failures.append(self.surprise(c, exc))
                    return
                try:
                    self.send(c, req)
                except Failure as f:
                    how, arg = 2, f
                    continue
                t = c.timeout_s if timeout_s is None else timeout_s
                active[c.sock.fileno()] = [c, gen, req, clock() + t]
                return

        for c, g in gens.items():
            advance(c, g, 0, None)
        while active:
            wait = min(a[3] for a in active.values()) - clock()
            ready = select.select(list(active), [], [], wait)[0] if wait > 0 else []
            for fd in ready:
                c, gen, req, _ = active[fd]
                try:
                    res = self.receive(c, req)
                except Failure as f:
                    del active[fd]
                    advance(c, gen, 2, f)
                    continue
                if res is not _INCOMPLETE:
                    del active[fd]
                    advance(c, gen, 1, res)
            now = clock()
            for fd, (c, gen, req, deadline) in list(active.items()):
                if now >= deadline:
                    del active[fd]
                    self.drop(c)
                    t = c.timeout_s if timeout_s is None else timeout_s
                    advance(c, gen, 2, Failure(DeviceTimeout(
                        f"{self.where(c, req[0], req[1])}: no reply within {t * 1e3:g} ms"),
                        False))
        return results, failures

    def conn_of(self, device: str) -> Conn:
        for c in self.conns:
            if any(p.device.name == device for p in c.plans):
                return c
        raise KeyError(device)

    @staticmethod
    def where(c: Conn, d, t) -> str:
        return f"{d.name} (modbus://{c.where} unit {d.unit}) {t.table.value} @{t.address}"

    def open(self, c: Conn, timeout_s: float) -> None:
        names = ", ".join(p.device.name for p in c.plans)
        if self.concurrency == "select":
            try:
                sock = socket.create_connection((c.host, c.port), timeout=timeout_s)
            except OSError as exc:
                raise DeviceDisconnected(f"{names} (modbus://{c.where}): cannot connect "
                                         f"({exc})") from None
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setblocking(False)
            c.sock, c.ok = sock, True
            c.buf.clear()
            return
        cl = ModbusTcpClient(c.host, port=c.port, timeout=timeout_s, retries=0,
                             reconnect_delay=0)
        if not cl.connect():
            cl.close()
            raise DeviceDisconnected(f"{names} (modbus://{c.where}): connection refused")
        c.client, c.ok = cl, True

    def send(self, c: Conn, req) -> None:
        """Send one request as a Modbus TCP frame on ``c``'s non-blocking socket."""
        d, t, words, read = req
        sock = c.sock
        if sock is None or not c.ok:
            raise Failure(DeviceDisconnected(f"{self.where(c, d, t)}: not connected"), False)
        c.tid = (c.tid + 1) & 0xFFFF
        frame = request_frame(c.tid, d.unit, t, words, read)
        try:
            n = sock.send(frame)  # a request/reply link: the send buffer is empty
        except OSError as exc:
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{self.where(c, d, t)}: connection lost "
                                              f"({exc})"), False) from None
        if n != len(frame):
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{self.where(c, d, t)}: request not sent "
                                              f"whole ({n} of {len(frame)} bytes)"), False)

    def receive(self, c: Conn, req):
        """What has arrived on ``c``: the reply to ``req`` once it is whole (else
        _INCOMPLETE); a bad reply raises :class:`Failure`."""
        d, t, _, read = req
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return _INCOMPLETE
        except OSError as exc:
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{self.where(c, d, t)}: connection lost "
                                              f"({exc})"), False) from None
        if not data:
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{self.where(c, d, t)}: connection closed by "
                                              "the device"), False)
        buf = c.buf
        buf += data
        if len(buf) < 9:
            return _INCOMPLETE
        tid, proto, length, unit, fc = _MBAP.unpack_from(buf)
        total = 6 + length
        if len(buf) < total:
            return _INCOMPLETE
        frame = bytes(buf[:total])
        del buf[:total]
        if tid == c.tid and fc == t.function and not buf and unit == d.unit and proto == 0:
            if fc in (3, 4):  # the cycle's reads: the common case first
                n = t.count
                if frame[8] == 2 * n and total == 9 + 2 * n:
                    return list(struct.unpack_from(f">{n}H", frame, 9))
            elif fc in (6, 16) and total == 12 and frame[8] << 8 | frame[9] == t.address:
                return None
        where = self.where(c, d, t)
        if tid != c.tid or proto != 0 or unit != d.unit or buf:
            self.drop(c)
            raise Failure(DeviceError(f"{where}: unexpected reply (transaction {tid}, unit "
                                       f"{unit}, {len(buf)} bytes more)"), False)
        if fc == t.function | 0x80:
            raise Failure(DeviceException(f"{where}: Modbus exception {frame[8]} to "
                                           f"function {t.function}"), True)
        if fc != t.function:
            self.drop(c)
            raise Failure(DeviceError(f"{where}: reply of function {fc} to function "
                                       f"{t.function}"), False)
        if fc in (3, 4, 23):
            n = read.count if fc == 23 else t.count
            if frame[8] != 2 * n or total != 9 + 2 * n:
                raise Failure(DeviceError(f"{where}: {frame[8] // 2} registers in the reply, "
                                           f"asked for {n}"), True)
            return list(struct.unpack_from(f">{n}H", frame, 9))
        if fc in (1, 2):
            bits = frame[9:9 + frame[8]]
            if len(bits) * 8 < t.count:
                raise Failure(DeviceError(f"{where}: {len(bits) * 8} bits in the reply, asked "
                                           f"for {t.count}"), True)
            return [(bits[i >> 3] >> (i & 7)) & 1 for i in range(t.count)]
        if total < 12 or struct.unpack_from(">H", frame, 8)[0] != t.address:
            raise Failure(DeviceError(f"{where}: the write's reply names another address"),
                           True)
        return None

    def transfer(self, c: Conn, d, t, words, read=None):
        """One Modbus transaction of transfer ``t`` on connection ``c`` with its pymodbus
        client; a read's words (bits as 0/1); FC23: ``t`` the write, ``read`` the read. A
        failure raises :class:`Failure`; a transport failure closes ``c``."""
        cl = c.client
        where = self.where(c, d, t)
        if cl is None or not c.ok:
            raise Failure(DeviceDisconnected(f"{where}: not connected"), False)
        fc, unit = t.function, d.unit
        try:
            if fc == 3:
                rr = cl.read_holding_registers(t.address, count=t.count, device_id=unit)
            elif fc == 4:
                rr = cl.read_input_registers(t.address, count=t.count, device_id=unit)
            elif fc == 16:
                rr = cl.write_registers(t.address, values=list(words), device_id=unit)
            elif fc == 6:
                rr = cl.write_register(t.address, int(words[0]), device_id=unit)
            elif fc == 23:
                rr = cl.readwrite_registers(
                    read_address=read.address, read_count=read.count,
                    write_address=t.address, values=list(words), device_id=unit)
            elif fc == 1:
                rr = cl.read_coils(t.address, count=t.count, device_id=unit)
            elif fc == 2:
                rr = cl.read_discrete_inputs(t.address, count=t.count, device_id=unit)
            elif fc == 5:
                rr = cl.write_coil(t.address, bool(words[0]), device_id=unit)
            elif fc == 15:
                rr = cl.write_coils(t.address, [bool(w) for w in words], device_id=unit)
            else:
                raise Failure(DeviceError(f"{where}: function {fc} not supported"), True)
        except ModbusIOException as exc:
            self.drop(c)
            raise Failure(DeviceTimeout(f"{where}: no reply within "
                                         f"{c.timeout_s * 1e3:g} ms ({exc})"), False) from None
        except ConnectionException as exc:
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{where}: connection lost ({exc})"),
                           False) from None
        except ModbusException as exc:
            self.drop(c)
            raise Failure(DeviceError(f"{where}: {exc}"), False) from None
        except OSError as exc:
            self.drop(c)
            raise Failure(DeviceDisconnected(f"{where}: {exc}"), False) from None
        if rr.isError():
            code = getattr(rr, "exception_code", "?")
            raise Failure(DeviceException(f"{where}: Modbus exception {code} to function "
                                           f"{fc}"), True)
        if fc in (3, 4, 23):
            regs = rr.registers
            n = read.count if fc == 23 else t.count
            if len(regs) != n:
                raise Failure(DeviceError(f"{where}: {len(regs)} registers in the reply, "
                                           f"asked for {n}"), True)
            return regs
        if fc in (1, 2):
            return [1 if b else 0 for b in rr.bits[:t.count]]
        return None

    def drop(self, c: Conn) -> None:
        """A transport failure: the connection is not used again (no late reply can be taken
        for the next one's); ``close``/``connect`` make a new one."""
        c.ok = False
        for x in (c.client, c.sock):
            if x is not None:
                try:
                    x.close()
                except Exception:  # noqa: BLE001 - closing a broken socket must not raise
                    pass
        c.buf.clear()
