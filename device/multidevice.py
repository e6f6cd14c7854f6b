"""A rig of several Modbus devices, described by a profile's ``devices`` and ``signals``.

:class:`MultiDevice` implements the loop's :class:`~brakebench.device.protocol.Device` for a
:class:`~brakebench.device.layout.RigLayout`: an encoder card, brake amplifiers and a force
sensor, each its own Modbus device, none of them speaking brakebench's register map.

* One connection per ``host:port`` (devices sharing one, with different units, share it),
  each a pymodbus sync client with the device's short timeout and ``retries=0``.
* Each cycle runs every device's transfers of :meth:`RigLayout.plans` (writes first, then
  reads, in plan order) on every connection **at once**: one worker thread per connection
  beyond the first, which the calling thread serves itself; the cycle hands each worker its
  job and waits for all of them. Words are encoded and decoded by the layout
  (:meth:`RigLayout.encode_transfer`, :meth:`RigLayout.decode_transfer`): no second codec here.
* Roles (signal names) become the :class:`SensorFrame` as :class:`ModbusDevice` builds it:
  encoder counts unwrapped (at their type's width) into angles with the profile's counts per
  revolution, signs and offsets; force times the profile's ``force_scale``; measured currents;
  status and faults either from the ``status``/``faults`` words or composed from per-brake
  status words (any brake's fault bit: ``StatusBits.FAULT`` and ``FaultBits.AMPLIFIER``).
* Substitutes for brakebench-only registers a rig lacks (``layout.substitutes``): host time for
  ``plant_time_us`` (``cycle_period_s`` given, a lockstep plant's: the good exchanges times
  that period, ``cycle_time`` in :meth:`info`), a read-success counter for ``sample_counter``,
  no heartbeat (per-device timeouts and the devices' own watchdogs), no echo check;
  ``heartbeat_echo`` is checked where the rig has it. Without measured currents the frame
  carries the commanded ones (``commanded_current`` in :meth:`info`), so the loop's current
  watch has nothing to compare.
* **Safety on any rig**: a Modbus exception, a timeout, a lost connection or a bad value
  (non-finite, a wrong heartbeat echo) from ANY device makes the same call write zero current
  and enable off to every amplifier whose connection still works, before anything is closed,
  and then raise the :class:`DeviceError` naming the device, table and address.
"""

from __future__ import annotations

import math
import queue
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from .profile import DeviceProfile
from .protocol import (
    RELEASE,
    BrakeCommand,
    DeviceDisconnected,
    DeviceError,
    DeviceException,
    DeviceTimeout,
    SensorFrame,
)
from .signals import DType, FaultBits, RegisterMapError, StatusBits

TWO_PI = 2.0 * math.pi
BRAKES = (1, 2, 3, 4)
#: round trips kept per device for info()'s percentiles
RT_WINDOW = 4096
#: connect and configuration writes: at least this patient
SETUP_TIMEOUT_S = 1.0
#: how the connections of one cycle are served (bench/bench_profile_rig.py measures them):
#: ``select`` - every connection's requests in flight at once from the calling thread, raw
#: Modbus TCP frames on non-blocking sockets multiplexed in ``select(2)`` (the default);
#: ``threads`` - a pymodbus client per connection, each in its own worker thread;
#: ``serial`` - the pymodbus clients one after another (not concurrent: for comparison)
CONCURRENCY = ("select", "threads", "serial")
_BIT_WIDTH = {DType.INT16: 16, DType.UINT16: 16, DType.INT32: 32, DType.UINT32: 32}
_INCOMPLETE = object()
#: a reply's MBAP header and function code: transaction, protocol, length, unit, function
_MBAP = struct.Struct(">HHHBB")


def _request_frame(tid: int, unit: int, t, words, read) -> bytes:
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


class _Failure(Exception):
    """A transfer failed: the DeviceError to raise, once every amplifier has been released."""

    def __init__(self, error: DeviceError, connection_ok: bool):
        super().__init__(str(error))
        self.error = error
        self.connection_ok = connection_ok


@dataclass(eq=False)
class _Conn:
    """One TCP connection (one host:port) and the plans of the devices behind it."""

    host: str
    port: int
    timeout_s: float
    plans: list = field(default_factory=list)
    client: ModbusTcpClient | None = None  #: threads, serial
    sock: socket.socket | None = None  #: select
    worker: _Worker | None = None
    ok: bool = False
    tid: int = 0
    buf: bytearray = field(default_factory=bytearray)

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"


class _Worker:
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


class MultiDevice:
    """The :class:`Device` of a profile with ``devices``: see the module's docstring."""

    def __init__(self, layout, profile: DeviceProfile, timeout_s: float | None = None,
                 concurrency: str = "select", cycle_period_s: float | None = None):
        if concurrency not in CONCURRENCY:
            raise ValueError(f"concurrency: must be one of {list(CONCURRENCY)}, "
                             f"got {concurrency!r}")
        #: see :data:`CONCURRENCY`
        self.concurrency = concurrency
        #: a lockstep plant without plant_time_us: t_s counts its periods (one per good
        #: exchange), not host time, so a lockstep log does not depend on the host's speed
        self.cycle_period_s = cycle_period_s
        self.layout = layout
        self.profile = profile
        self.regmap = layout.regmap
        self._plans = tuple(layout.plans())
        self._specs = {p.device.name: p.device for p in self._plans}
        conns: dict[tuple[str, int], _Conn] = {}
        for plan in self._plans:
            d = plan.device
            t = timeout_s if timeout_s is not None else d.timeout_s
            c = conns.get((d.host, d.port))
            if c is None:
                c = conns[(d.host, d.port)] = _Conn(d.host, int(d.port), float(t))
            else:  # a shared connection waits as long as its most patient device
                c.timeout_s = max(c.timeout_s, float(t))
            c.plans.append(plan)
        self._conns: tuple[_Conn, ...] = tuple(conns.values())
        names = {s.name for s in self.regmap}
        self._enc = tuple(f"encoder{i}_counts" for i in BRAKES)
        self._enc_mod = tuple(
            (1 << _BIT_WIDTH[self.regmap[n].dtype]) * self.regmap[n].scale
            if self.regmap[n].dtype in _BIT_WIDTH else None for n in self._enc)
        self._cur_cmd = tuple(f"brake{i}_current_cmd_a" for i in BRAKES)
        self._cur_meas = tuple(f"brake{i}_current_a" for i in BRAKES)
        self._measured = all(n in names for n in self._cur_meas)
        self._controls = tuple(n for n in ("command", *(f"brake{i}_control" for i in BRAKES))
                               if n in names)
        self._control_bits = {n: layout.bits(n) for n in self._controls}
        self._brake_status = tuple(n for n in (f"brake{i}_status" for i in BRAKES) if n in names)
        self._status_bits = {n: layout.bits(n) for n in self._brake_status}
        self._heartbeat = "heartbeat" in names
        self._echo = "heartbeat_echo" in names
        self._counter_sig = "sample_counter" in names
        self._time_sig = "plant_time_us" in names
        #: the devices that take a current or a control word (released on any fault)
        self._amp_devices = frozenset(
            self.regmap[n].device for n in (*self._cur_cmd, *self._controls))
        self._scale = TWO_PI / profile.encoder_counts_per_rev
        self._rt = {name: np.full(RT_WINDOW, np.nan) for name in self._specs}
        self._rt_n = dict.fromkeys(self._specs, 0)
        self._reads_ok = 0
        self._echo_errors = 0
        self._last_hb: int | None = None
        self._reset_unwrap()

    # ------------------------------------------------------------------ the protocol
    def info(self) -> dict:
        devices = []
        for plan in self._plans:
            d = plan.device
            a = self._rt[d.name]
            a = a[~np.isnan(a)]
            devices.append({
                "name": d.name, "url": f"modbus://{d.host}:{d.port}", "unit": d.unit,
                "timeout_s": self._conn_of(d.name).timeout_s,
                "functions": sorted(d.functions),
                "watchdog_timeout_ms": d.watchdog_timeout_ms,
                "transfers_per_cycle": plan.requests,
                "cycle_functions": sorted({t.function for t in (*plan.writes, *plan.reads)}),
                "roundtrip_us": {"p50": float(np.percentile(a, 50)) if a.size else None,
                                 "p99": float(np.percentile(a, 99)) if a.size else None,
                                 "n": int(a.size)}})
        wds = [d.watchdog_timeout_ms for d in self._specs.values() if d.watchdog_timeout_ms]
        subs = list(self.layout.substitutes)
        if self.cycle_period_s is not None and "host_time" in subs:
            subs[subs.index("host_time")] = "cycle_time"
        if not self._measured:
            subs.append("commanded_current")
        return {"kind": "modbus-multi", "profile": self.profile.name,
                "layout": self.layout.name, "devices": devices,
                "connections": [c.where for c in self._conns],
                "transactions_per_cycle": sum(p.requests for p in self._plans),
                "concurrency": self.concurrency, "substitutes": subs,
                "timeout_s": max(c.timeout_s for c in self._conns),
                # the loop's reset check: the shortest of the devices' own watchdogs
                "watchdog_timeout_ms": min(wds) if wds else None,
                "heartbeat_echo_errors": self._echo_errors, "fc23": any(
                    t.function == 23 for p in self._plans for t in (*p.writes, *p.reads))}

    def connect(self, setup_timeout_s: float = SETUP_TIMEOUT_S) -> None:
        """Open every connection, write each device's watchdog where the profile names its
        signal, and start the workers (``threads``). A failure closes what was opened and
        raises."""
        self.close()
        patient = max(setup_timeout_s, max(c.timeout_s for c in self._conns))
        try:
            for c in self._conns:
                self._open(c, max(setup_timeout_s, c.timeout_s))
            gens = {c: self._gen_configure(c) for c in self._conns}
            _, failures = self._serve(gens, timeout_s=patient)
            if failures:
                raise failures[0].error
            for c in self._conns:
                if c.client is not None:
                    c.client.comm_params.timeout_connect = c.timeout_s
        except BaseException:
            self.close()
            raise
        if self.concurrency == "threads":
            for c in self._conns[1:]:
                c.worker = _Worker(f"brakebench-modbus-{c.where}")
        self._reset_unwrap()
        self._last_hb = None

    def close(self) -> None:
        for c in self._conns:
            w, c.worker = c.worker, None
            if w is not None:
                w.stop()
            self._drop(c)
            c.client = c.sock = None

    def write(self, cmd: BrakeCommand) -> None:
        """Write ``cmd`` to every device (a release included), all connections at once; a
        failure on one does not stop the others. Raises the first failure."""
        values = self._command_values(cmd)
        self._last_hb = int(cmd.heartbeat) & 0xFFFF
        self._run_cycle(lambda c: self._gen_writes(c, values), release_on_failure=False)

    def read(self) -> SensorFrame:
        vals = self._run_cycle(self._gen_reads, release_on_failure=True)
        return self._frame(vals, None)

    def exchange(self, cmd: BrakeCommand) -> SensorFrame:
        values = self._command_values(cmd)
        self._last_hb = int(cmd.heartbeat) & 0xFFFF
        vals = self._run_cycle(lambda c: self._gen_exchange(c, values),
                               release_on_failure=True)
        return self._frame(vals, cmd)

    # ------------------------------------------------------------------ commissioning
    def read_every_signal(self) -> dict[str, float]:
        """Every signal the rig lets be read, one transfer each, in engineering units (probe).

        Write-only roles on holding registers are read back with FC3 where the device has it;
        others (a coil on a device without FC1) are left out."""
        out, failures = self._serve({c: self._gen_probe(c) for c in self._conns})
        if failures:
            raise failures[0].error
        merged: dict[str, float] = {}
        for c in self._conns:
            merged.update(out[c])
        return merged

    # ------------------------------------------------------------------ the jobs
    # A job is a generator per connection: it yields one request at a time, (device, transfer,
    # words, the FC23 pair's read or None), is sent the reply (a read's words, bits as 0/1) or
    # thrown the _Failure, and returns its result. _serve runs the jobs of every connection.
    def _gen_configure(self, c: _Conn):
        """The watchdog of each device on ``c`` whose profile has the host write it."""
        for plan in c.plans:
            d = plan.device
            if d.watchdog_signal is None or d.watchdog_timeout_ms is None:
                continue
            t = self.layout.single_transfer(d.watchdog_signal, write=True)
            words = self.layout.encode_transfer(t, {d.watchdog_signal: d.watchdog_timeout_ms})
            try:
                yield (d, t, words, None)
            except _Failure as f:
                raise _Failure(type(f.error)(f"watchdog: {f.error}"), f.connection_ok) from None
        return {}

    def _gen_probe(self, c: _Conn):
        out: dict[str, float] = {}
        for plan in c.plans:
            d = plan.device
            for s in self.layout.signals_of(d.name):
                t = self.layout.single_transfer(s.name)
                if t.function not in d.functions:
                    continue
                words = yield (d, t, None, None)
                out.update(self.layout.decode_transfer(t, words))
        return out

    def _gen_writes(self, c: _Conn, values: Mapping[str, float], amps_only: bool = False):
        first: _Failure | None = None
        for plan in c.plans:
            d = plan.device
            if amps_only and d.name not in self._amp_devices:
                continue
            try:
                for t in plan.writes:  # an FC23 pair's write goes with its read (discarded)
                    yield (d, t, self.layout.encode_transfer(t, values),
                           plan.reads[0] if t.function == 23 else None)
            except _Failure as f:
                if not f.connection_ok:
                    raise
                first = first or f  # an exception from one device: go on with the others
        if first is not None:
            raise first
        return {}

    def _gen_reads(self, c: _Conn):
        out: dict = {}
        clock = time.perf_counter
        for plan in c.plans:
            d = plan.device
            t0 = clock()
            for t in plan.reads:
                if t.function == 23:  # a read without its write: FC3
                    t = replace(t, function=3)
                out.update(self._decode(d, t, (yield (d, t, None, None))))
            self._note_rt(d.name, clock() - t0)
        return out

    def _gen_exchange(self, c: _Conn, values: Mapping[str, float]):
        out: dict = {}
        clock = time.perf_counter
        for plan in c.plans:
            d = plan.device
            t0 = clock()
            for t in plan.writes:
                words = self.layout.encode_transfer(t, values)
                if t.function == 23:  # the FC23 pair: this write and the first read, one request
                    tr = plan.reads[0]
                    out.update(self._decode(d, tr, (yield (d, t, words, tr))))
                else:
                    yield (d, t, words, None)
            for t in plan.reads:
                if t.function != 23:
                    out.update(self._decode(d, t, (yield (d, t, None, None))))
            self._note_rt(d.name, clock() - t0)
        return out

    # ------------------------------------------------------------------ running the jobs
    def _run_cycle(self, job_of: Callable[[_Conn], object], release_on_failure: bool) -> dict:
        """Run ``job_of(conn)`` on every connection at once; merge their results.

        On a failure anywhere (and ``release_on_failure``): zero current and enable off to
        every amplifier on a connection that still works, then raise the first failure."""
        for c in self._conns:
            if c.client is None and c.sock is None:
                raise DeviceDisconnected(f"modbus://{c.where}: not connected")
        results, failures = self._serve({c: job_of(c) for c in self._conns})
        if failures:
            if release_on_failure:
                self._release_all()
            raise failures[0].error
        out: dict = {}
        for c in self._conns:
            out.update(results[c])
        return out

    def _release_all(self) -> None:
        """Zero current, enable off, to every amplifier on a working connection, at once."""
        hb = ((self._last_hb or 0) + 1) & 0xFFFF  # a new heartbeat: a rig that has one takes it
        self.release(BrakeCommand(RELEASE, hb, enable=False))

    def release(self, cmd: BrakeCommand) -> str | None:
        """Zero current and enable off (``cmd``'s heartbeat) to every amplifier whose
        connection works, all at once; one that refuses or fails does not stop the others.
        None when every amplifier took it, else which did not and why (the loop's fault
        log)."""
        values = self._command_values(BrakeCommand(RELEASE, cmd.heartbeat, enable=False))
        self._last_hb = int(cmd.heartbeat) & 0xFFFF
        amps = [c for c in self._conns
                if any(p.device.name in self._amp_devices for p in c.plans)]
        live = [c for c in amps if c.ok]
        _, failures = self._serve({c: self._gen_writes(c, values, amps_only=True)
                                   for c in live})
        problems = [f"{', '.join(p.device.name for p in c.plans)}: not connected"
                    for c in amps if c not in live] + [str(f.error) for f in failures]
        if not problems:
            return None
        return "release not written to " + "; ".join(problems)

    def _serve(self, gens: dict, timeout_s: float | None = None) -> tuple[dict, list]:
        """Run one job per connection, all at once: ({conn: result}, [failures])."""
        if self.concurrency == "select":
            return self._multiplex(gens, timeout_s)
        results: dict = {}
        failures: list[_Failure] = []
        for c, g in gens.items():  # the workers first, so every connection works at once
            if c.worker is not None:
                c.worker.submit(lambda c=c, g=g: self._drive(c, g))
        for c, g in gens.items():
            try:  # every worker's result is collected, whatever happened to the others
                results[c] = self._drive(c, g) if c.worker is None else c.worker.result()
            except _Failure as f:
                failures.append(f)
            except Exception as exc:  # noqa: BLE001 - a surprise is a failure like the others
                failures.append(self._surprise(c, exc))
        return results, failures

    def _surprise(self, c: _Conn, exc: Exception) -> _Failure:
        names = ", ".join(p.device.name for p in c.plans)
        return _Failure(DeviceError(f"{names} (modbus://{c.where}): {type(exc).__name__}: "
                                    f"{exc}"), c.ok)

    def _drive(self, c: _Conn, gen):
        """Run one job with the connection's pymodbus client (threads, serial)."""
        try:
            req = next(gen)
            while True:
                try:
                    res = self._transfer(c, *req)
                except _Failure as f:
                    req = gen.throw(f)
                    continue
                req = gen.send(res)
        except StopIteration as stop:
            return stop.value

    def _multiplex(self, gens: dict, timeout_s: float | None) -> tuple[dict, list]:
        """Run one job per connection over raw non-blocking sockets, every connection's
        request in flight at once, in ``select(2)``: ({conn: result}, [failures])."""
        results: dict = {}
        failures: list[_Failure] = []
        active: dict[int, list] = {}  # fd -> [conn, job, request, deadline]
        clock = time.monotonic

        def advance(c: _Conn, gen, how: int, arg) -> None:
            while True:
                try:
                    req = next(gen) if how == 0 else gen.send(arg) if how == 1 else gen.throw(arg)
                except StopIteration as stop:
                    results[c] = stop.value
                    return
                except _Failure as f:
                    failures.append(f)
                    return
                except Exception as exc:  # noqa: BLE001 - as in _serve
                    failures.append(self._surprise(c, exc))
                    return
                try:
                    self._send(c, req)
                except _Failure as f:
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
                    res = self._receive(c, req)
                except _Failure as f:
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
                    self._drop(c)
                    t = c.timeout_s if timeout_s is None else timeout_s
                    advance(c, gen, 2, _Failure(DeviceTimeout(
                        f"{self._where(c, req[0], req[1])}: no reply within {t * 1e3:g} ms"),
                        False))
        return results, failures

    # ------------------------------------------------------------------ transports
    def _conn_of(self, device: str) -> _Conn:
        for c in self._conns:
            if any(p.device.name == device for p in c.plans):
                return c
        raise KeyError(device)

    @staticmethod
    def _where(c: _Conn, d, t) -> str:
        return f"{d.name} (modbus://{c.where} unit {d.unit}) {t.table.value} @{t.address}"

    def _open(self, c: _Conn, timeout_s: float) -> None:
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

    def _send(self, c: _Conn, req) -> None:
        """Send one request as a Modbus TCP frame on ``c``'s non-blocking socket."""
        d, t, words, read = req
        sock = c.sock
        if sock is None or not c.ok:
            raise _Failure(DeviceDisconnected(f"{self._where(c, d, t)}: not connected"), False)
        c.tid = (c.tid + 1) & 0xFFFF
        frame = _request_frame(c.tid, d.unit, t, words, read)
        try:
            n = sock.send(frame)  # a request/reply link: the send buffer is empty
        except OSError as exc:
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{self._where(c, d, t)}: connection lost "
                                              f"({exc})"), False) from None
        if n != len(frame):
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{self._where(c, d, t)}: request not sent "
                                              f"whole ({n} of {len(frame)} bytes)"), False)

    def _receive(self, c: _Conn, req):
        """What has arrived on ``c``: the reply to ``req`` once it is whole (else
        _INCOMPLETE); a bad reply raises :class:`_Failure`."""
        d, t, _, read = req
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return _INCOMPLETE
        except OSError as exc:
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{self._where(c, d, t)}: connection lost "
                                              f"({exc})"), False) from None
        if not data:
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{self._where(c, d, t)}: connection closed by "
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
        where = self._where(c, d, t)
        if tid != c.tid or proto != 0 or unit != d.unit or buf:
            self._drop(c)
            raise _Failure(DeviceError(f"{where}: unexpected reply (transaction {tid}, unit "
                                       f"{unit}, {len(buf)} bytes more)"), False)
        if fc == t.function | 0x80:
            raise _Failure(DeviceException(f"{where}: Modbus exception {frame[8]} to "
                                           f"function {t.function}"), True)
        if fc != t.function:
            self._drop(c)
            raise _Failure(DeviceError(f"{where}: reply of function {fc} to function "
                                       f"{t.function}"), False)
        if fc in (3, 4, 23):
            n = read.count if fc == 23 else t.count
            if frame[8] != 2 * n or total != 9 + 2 * n:
                raise _Failure(DeviceError(f"{where}: {frame[8] // 2} registers in the reply, "
                                           f"asked for {n}"), True)
            return list(struct.unpack_from(f">{n}H", frame, 9))
        if fc in (1, 2):
            bits = frame[9:9 + frame[8]]
            if len(bits) * 8 < t.count:
                raise _Failure(DeviceError(f"{where}: {len(bits) * 8} bits in the reply, asked "
                                           f"for {t.count}"), True)
            return [(bits[i >> 3] >> (i & 7)) & 1 for i in range(t.count)]
        if total < 12 or struct.unpack_from(">H", frame, 8)[0] != t.address:
            raise _Failure(DeviceError(f"{where}: the write's reply names another address"),
                           True)
        return None

    def _transfer(self, c: _Conn, d, t, words, read=None):
        """One Modbus transaction of transfer ``t`` on connection ``c`` with its pymodbus
        client; a read's words (bits as 0/1); FC23: ``t`` the write, ``read`` the read. A
        failure raises :class:`_Failure`; a transport failure closes ``c``."""
        cl = c.client
        where = self._where(c, d, t)
        if cl is None or not c.ok:
            raise _Failure(DeviceDisconnected(f"{where}: not connected"), False)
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
                raise _Failure(DeviceError(f"{where}: function {fc} not supported"), True)
        except ModbusIOException as exc:
            self._drop(c)
            raise _Failure(DeviceTimeout(f"{where}: no reply within "
                                         f"{c.timeout_s * 1e3:g} ms ({exc})"), False) from None
        except ConnectionException as exc:
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{where}: connection lost ({exc})"),
                           False) from None
        except ModbusException as exc:
            self._drop(c)
            raise _Failure(DeviceError(f"{where}: {exc}"), False) from None
        except OSError as exc:
            self._drop(c)
            raise _Failure(DeviceDisconnected(f"{where}: {exc}"), False) from None
        if rr.isError():
            code = getattr(rr, "exception_code", "?")
            raise _Failure(DeviceException(f"{where}: Modbus exception {code} to function "
                                           f"{fc}"), True)
        if fc in (3, 4, 23):
            regs = rr.registers
            n = read.count if fc == 23 else t.count
            if len(regs) != n:
                raise _Failure(DeviceError(f"{where}: {len(regs)} registers in the reply, "
                                           f"asked for {n}"), True)
            return regs
        if fc in (1, 2):
            return [1 if b else 0 for b in rr.bits[:t.count]]
        return None

    def _command_values(self, cmd: BrakeCommand) -> dict[str, float]:
        m = self.profile.current_max_a
        cur = cmd.current_a
        v: dict[str, float] = {}
        for i, name in enumerate(self._cur_cmd):
            x = float(cur[i])
            if not math.isfinite(x):  # refused, never clamped to the limit (as ModbusDevice)
                raise RegisterMapError(f"{name}: need a finite number, got {x!r}")
            v[name] = min(max(x, 0.0), m[i])
        for name in self._controls:
            b = self._control_bits[name]
            v[name] = ((b.get("enable", 0) if cmd.enable else 0)
                       | (b.get("fault_reset", 0) if cmd.fault_reset else 0))
        if self._heartbeat:
            v["heartbeat"] = int(cmd.heartbeat) & 0xFFFF
        return v

    def _note_rt(self, name: str, dt: float) -> None:
        n = self._rt_n[name]
        self._rt[name][n % RT_WINDOW] = dt * 1e6
        self._rt_n[name] = n + 1

    def _decode(self, d, t, words) -> dict:
        vals = self.layout.decode_transfer(t, words)
        for name, v in vals.items():
            if isinstance(v, float) and not math.isfinite(v):
                s = self.regmap[name]
                raise _Failure(DeviceError(
                    f"{d.name} (modbus://{d.host}:{d.port} unit {d.unit}) {s.table.value} "
                    f"@{s.address}: {name} is {v!r}, not a finite value"), True)
        return vals

    def _drop(self, c: _Conn) -> None:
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

    def _reset_unwrap(self) -> None:
        self._enc_raw: list | None = None
        self._enc_acc = [0.0, 0.0, 0.0, 0.0]
        self._time_raw: int | None = None
        self._time_us = 0
        self._t0 = time.monotonic()

    def _frame(self, v: dict, cmd: BrakeCommand | None) -> SensorFrame:
        p = self.profile
        # heartbeat echo: the heartbeat just written (or the one before, where the echo
        # lives on another device than the heartbeat and was read while it was written)
        echo = int(v["heartbeat_echo"]) if self._echo else (self._last_hb or 0)
        if self._echo and cmd is not None and self._heartbeat:
            hb = self._last_hb
            if echo != hb and echo != ((hb - 1) & 0xFFFF):
                self._echo_errors += 1
                s = self.regmap["heartbeat_echo"]
                d = self._specs[s.device]
                self._release_all()
                raise DeviceError(f"{d.name} (modbus://{d.host}:{d.port} unit {d.unit}) "
                                  f"{s.table.value} @{s.address}: heartbeat_echo {echo}, "
                                  f"the bench wrote {hb}")
        raw = [v[n] for n in self._enc]
        if self._enc_raw is None:
            self._enc_acc = [float(x) for x in raw]
        else:
            acc, prev = self._enc_acc, self._enc_raw
            for i in range(4):
                mod = self._enc_mod[i]
                d = raw[i] - prev[i]
                if mod is not None:  # wrap-safe difference at the counter's width
                    d = (d + mod / 2) % mod - mod / 2
                acc[i] += d
        self._enc_raw = raw
        sc, sg, off = self._scale, p.encoder_sign, p.encoder_offset_rad
        acc = self._enc_acc
        theta = tuple(sg[i] * acc[i] * sc + off[i] for i in range(4))
        fs = p.force_scale
        force = (float(v["force_x_n"]) * fs[0], float(v["force_y_n"]) * fs[1])
        if self._measured:
            current = tuple(float(v[n]) for n in self._cur_meas)
        elif cmd is not None:
            m = p.current_max_a
            current = tuple(min(max(float(x), 0.0), m[i]) if x == x else 0.0
                            for i, x in enumerate(cmd.current_a))
        else:
            current = RELEASE
        if self._brake_status:
            faulted = enabled_all = False
            enabled_all = True
            for n in self._brake_status:
                b, w = self._status_bits[n], int(v[n])
                if w & b.get("fault", 0):
                    faulted = True
                if "enabled" in b and not w & b["enabled"]:
                    enabled_all = False
            if not any("enabled" in self._status_bits[n] for n in self._brake_status):
                enabled_all = cmd is not None and cmd.enable
            status = (int(StatusBits.ENABLED) if enabled_all and not faulted else 0) | (
                int(StatusBits.FAULT) if faulted else 0)
            faults = int(FaultBits.AMPLIFIER) if faulted else 0
        else:
            status = int(v.get("status", 0))
            faults = int(v.get("faults", 0))
        self._reads_ok += 1
        counter = int(v["sample_counter"]) if self._counter_sig else self._reads_ok & 0xFFFFFFFF
        if self._time_sig:
            tr = int(v["plant_time_us"])
            if self._time_raw is None:
                self._time_us = tr
            else:
                self._time_us += (tr - self._time_raw) & 0xFFFFFFFF
            self._time_raw = tr
            t_s = self._time_us * 1e-6
        elif self.cycle_period_s is not None:
            t_s = self._reads_ok * self.cycle_period_s
        else:
            t_s = time.monotonic() - self._t0
        return SensorFrame(theta, force, status, faults, counter, t_s, echo, current)
