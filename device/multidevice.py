"""A rig of several Modbus devices, described by a profile's ``devices`` and ``signals``.

:class:`MultiDevice` implements the loop's :class:`~brakebench.device.protocol.Device` for a
:class:`~brakebench.device.layout.RigLayout`: an encoder card, brake amplifiers and a force
sensor, each its own Modbus device, none of them speaking brakebench's register map.

* One connection per ``host:port`` (devices sharing one, with different units, share it),
  each a pymodbus sync client with the device's short timeout and ``retries=0``.
* Each cycle runs every device's transfers of :meth:`RigLayout.plans` (writes first, then
  reads, in plan order) on every connection **at once** (:mod:`~brakebench.device.transport`:
  the connections, the Modbus TCP frames and how they are served). Words are encoded and
  decoded by the layout (:meth:`RigLayout.encode_transfer`, :meth:`RigLayout.decode_transfer`):
  no second codec here.
* Roles (signal names) become the :class:`SensorFrame` (:mod:`~brakebench.device.rigframe`)
  as :class:`ModbusDevice` builds it:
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
import time
from collections.abc import Callable, Mapping
from dataclasses import replace

import numpy as np

from brakebench import jit

from . import codec
from .kernels import codec as _kernels
from .profile import DeviceProfile
from .protocol import RELEASE, BrakeCommand, DeviceDisconnected, DeviceError, SensorFrame
from .rigframe import EchoMismatch, RigFrames
from .signals import BRAKES, RegisterMapError
from .transport import CONCURRENCY, Conn, Failure, Transport

__all__ = ["CONCURRENCY", "MultiDevice"]

#: round trips kept per device for info()'s percentiles
RT_WINDOW = 4096
#: connect and configuration writes: at least this patient
SETUP_TIMEOUT_S = 1.0
#: the register codec's current clamp, on Python floats
_clamp = jit.interpreted(_kernels).clamp


class MultiDevice:
    """The :class:`Device` of a profile with ``devices``: see the module's docstring."""

    def __init__(self, layout, profile: DeviceProfile, timeout_s: float | None = None,
                 concurrency: str = "select", cycle_period_s: float | None = None):
        if concurrency not in CONCURRENCY:
            raise ValueError(f"concurrency: must be one of {list(CONCURRENCY)}, "
                             f"got {concurrency!r}")
        #: see :data:`~brakebench.device.transport.CONCURRENCY`
        self.concurrency = concurrency
        #: a lockstep plant without plant_time_us: t_s counts its periods (one per good
        #: exchange), not host time, so a lockstep log does not depend on the host's speed
        self.cycle_period_s = cycle_period_s
        self.layout = layout
        self.profile = profile
        self.regmap = layout.regmap
        self._plans = tuple(layout.plans())
        self._specs = {p.device.name: p.device for p in self._plans}
        conns: dict[tuple[str, int], Conn] = {}
        for plan in self._plans:
            d = plan.device
            t = timeout_s if timeout_s is not None else d.timeout_s
            c = conns.get((d.host, d.port))
            if c is None:
                c = conns[(d.host, d.port)] = Conn(d.host, int(d.port), float(t))
            else:  # a shared connection waits as long as its most patient device
                c.timeout_s = max(c.timeout_s, float(t))
            c.plans.append(plan)
        self._conns: tuple[Conn, ...] = tuple(conns.values())
        self._io = Transport(self._conns, concurrency)
        self._frames = RigFrames(layout, profile, cycle_period_s)
        names = {s.name for s in self.regmap}
        self._cur_cmd = tuple(f"brake{i}_current_cmd_a" for i in BRAKES)
        self._controls = tuple(n for n in ("command", *(f"brake{i}_control" for i in BRAKES))
                               if n in names)
        self._control_bits = {n: layout.bits(n) for n in self._controls}
        self._heartbeat = "heartbeat" in names
        #: the devices that take a current or a control word (released on any fault)
        self._amp_devices = frozenset(
            self.regmap[n].device for n in (*self._cur_cmd, *self._controls))
        self._rt = {name: np.full(RT_WINDOW, np.nan) for name in self._specs}
        self._rt_n = dict.fromkeys(self._specs, 0)
        self._last_hb: int | None = None

    # ------------------------------------------------------------------ the protocol
    def info(self) -> dict:
        devices = []
        for plan in self._plans:
            d = plan.device
            a = self._rt[d.name]
            a = a[~np.isnan(a)]
            devices.append({
                "name": d.name, "url": f"modbus://{d.host}:{d.port}", "unit": d.unit,
                "timeout_s": self._io.conn_of(d.name).timeout_s,
                "functions": sorted(d.functions),
                "watchdog_timeout_ms": d.watchdog_timeout_ms,
                "transfers_per_cycle": plan.requests,
                "cycle_functions": sorted({t.function for t in (*plan.writes, *plan.reads)}),
                "roundtrip_us": {"p50": float(np.percentile(a, 50)) if a.size else None,
                                 "p99": float(np.percentile(a, 99)) if a.size else None,
                                 "n": int(a.size)}})
        wds = [d.watchdog_timeout_ms for d in self._specs.values() if d.watchdog_timeout_ms]
        subs = self._frames.substitutes()
        return {"kind": "modbus-multi", "profile": self.profile.name,
                "layout": self.layout.name, "devices": devices,
                "connections": [c.where for c in self._conns],
                "transactions_per_cycle": sum(p.requests for p in self._plans),
                "concurrency": self.concurrency, "substitutes": subs,
                "timeout_s": max(c.timeout_s for c in self._conns),
                # the loop's reset check: the shortest of the devices' own watchdogs
                "watchdog_timeout_ms": min(wds) if wds else None,
                "heartbeat_echo_errors": self._frames.echo_errors, "fc23": any(
                    t.function == 23 for p in self._plans for t in (*p.writes, *p.reads))}

    def connect(self, setup_timeout_s: float = SETUP_TIMEOUT_S) -> None:
        """Open every connection, write each device's watchdog where the profile names its
        signal, and start the workers (``threads``). A failure closes what was opened and
        raises."""
        self.close()
        codec.prepare()  # not between two requests of the first exchange
        patient = max(setup_timeout_s, max(c.timeout_s for c in self._conns))
        try:
            for c in self._conns:
                self._io.open(c, max(setup_timeout_s, c.timeout_s))
            gens = {c: self._gen_configure(c) for c in self._conns}
            _, failures = self._io.serve(gens, timeout_s=patient)
            if failures:
                raise failures[0].error
            for c in self._conns:
                if c.client is not None:
                    c.client.comm_params.timeout_connect = c.timeout_s
        except BaseException:
            self.close()
            raise
        self._io.start_workers()
        self._frames.reset()
        self._last_hb = None

    def close(self) -> None:
        self._io.close()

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
        out, failures = self._io.serve({c: self._gen_probe(c) for c in self._conns})
        if failures:
            raise failures[0].error
        merged: dict[str, float] = {}
        for c in self._conns:
            merged.update(out[c])
        return merged

    # ------------------------------------------------------------------ the jobs
    # A job is a generator per connection: it yields one request at a time, (device, transfer,
    # words, the FC23 pair's read or None), is sent the reply (a read's words, bits as 0/1) or
    # thrown the Failure, and returns its result. _serve runs the jobs of every connection.
    def _gen_configure(self, c: Conn):
        """The watchdog of each device on ``c`` whose profile has the host write it."""
        for plan in c.plans:
            d = plan.device
            if d.watchdog_signal is None or d.watchdog_timeout_ms is None:
                continue
            t = self.layout.single_transfer(d.watchdog_signal, write=True)
            words = self.layout.encode_transfer(t, {d.watchdog_signal: d.watchdog_timeout_ms})
            try:
                yield (d, t, words, None)
            except Failure as f:
                raise Failure(type(f.error)(f"watchdog: {f.error}"), f.connection_ok) from None
        return {}

    def _gen_probe(self, c: Conn):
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

    def _gen_writes(self, c: Conn, values: Mapping[str, float], amps_only: bool = False):
        first: Failure | None = None
        for plan in c.plans:
            d = plan.device
            if amps_only and d.name not in self._amp_devices:
                continue
            try:
                for t in plan.writes:  # an FC23 pair's write goes with its read (discarded)
                    yield (d, t, self.layout.encode_transfer(t, values),
                           plan.reads[0] if t.function == 23 else None)
            except Failure as f:
                if not f.connection_ok:
                    raise
                first = first or f  # an exception from one device: go on with the others
        if first is not None:
            raise first
        return {}

    def _gen_reads(self, c: Conn):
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

    def _gen_exchange(self, c: Conn, values: Mapping[str, float]):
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
    def _run_cycle(self, job_of: Callable[[Conn], object], release_on_failure: bool) -> dict:
        """Run ``job_of(conn)`` on every connection at once; merge their results.

        On a failure anywhere (and ``release_on_failure``): zero current and enable off to
        every amplifier on a connection that still works, then raise the first failure."""
        for c in self._conns:
            if c.client is None and c.sock is None:
                raise DeviceDisconnected(f"modbus://{c.where}: not connected")
        results, failures = self._io.serve({c: job_of(c) for c in self._conns})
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
        _, failures = self._io.serve({c: self._gen_writes(c, values, amps_only=True)
                                   for c in live})
        problems = [f"{', '.join(p.device.name for p in c.plans)}: not connected"
                    for c in amps if c not in live] + [str(f.error) for f in failures]
        if not problems:
            return None
        return "release not written to " + "; ".join(problems)

    def _command_values(self, cmd: BrakeCommand) -> dict[str, float]:
        m = self.profile.current_max_a
        cur = cmd.current_a
        v: dict[str, float] = {}
        for i, name in enumerate(self._cur_cmd):
            x = float(cur[i])
            if not math.isfinite(x):  # refused, never clamped to the limit (as ModbusDevice)
                raise RegisterMapError(f"{name}: need a finite number, got {x!r}")
            v[name] = _clamp(x, m[i])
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
                raise Failure(DeviceError(
                    f"{d.name} (modbus://{d.host}:{d.port} unit {d.unit}) {s.table.value} "
                    f"@{s.address}: {name} is {v!r}, not a finite value"), True)
        return vals

    def _frame(self, v: dict, cmd: BrakeCommand | None) -> SensorFrame:
        try:
            return self._frames.frame(v, cmd, self._last_hb)
        except EchoMismatch as exc:  # released first, as every fault
            self._release_all()
            raise DeviceError(str(exc)) from None
