"""A lockstep experiment without a socket: the loop and the emulated rig in one process.

The same code runs as over Modbus TCP, with the socket taken out:

* the loop is :class:`brakebench.control.loop.ControlLoop` (its thread, states and book-keeping);
* the device is :class:`brakebench.device.modbus.ModbusDevice` (current clamping, encoder
  and clock unwrapping) whose cycle hands the rig the command and takes back its inputs as
  the values the registers carry (:class:`InProcessDevice`; with ``frames=True`` each FC23
  frame, as :class:`brakebench.device.fc23.Fc23Link` packs it, goes to the emulator's PDU
  handler :func:`brakebench.emulator.modbus_tcp.handle_pdu` instead of a TCP connection);
* the rig is :class:`brakebench.emulator.rig.EmulatedRig`, built by
  :func:`brakebench.emulator.server.build_rig` with the options the bench process gives its
  emulator child (:func:`brakebench.runtime.bench.numerics.plant_numerics`).

So a lockstep run gives the rows the Modbus path gives, bit for bit, apart from the three
columns that time the host (``lateness_us``, ``compute_us``, ``io_us``;
``tests/integration/test_inprocess.py``). Only lockstep: a realtime plant keeps time with
the wall clock, which needs its own process.

    result = run_experiment(json.load(open("examples/wall_following.json")), design="before")
    result.summary["max_gamma_deg"], result.table      # table: pyarrow.Table when rows=True
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from brakebench.control.cycle import CycleConfig, resolve_cycle_engine
from brakebench.control.design import Design, design_from_dict, load_design
from brakebench.control.estimator import VelocityFilter, parse_velocity_filter
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import ControlLoop, LoopConfig, State
from brakebench.control.loopstate import LOG_COLUMNS
from brakebench.control.passive import ControlParams
from brakebench.device.codec import _FLOAT_MAX
from brakebench.device.fc23 import Fc23Link
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import DeviceProfile, load_profile, wall_stiffness_limit
from brakebench.device.protocol import (
    BrakeCommand,
    DeviceDisconnected,
    DeviceError,
    DeviceException,
    SensorFrame,
)
from brakebench.emulator.modbus_tcp import handle_pdu
from brakebench.emulator.rig import EmulatedRig, ModbusError

from .bench.numerics import lockstep_period_us, plant_numerics, run_numerics
from .exchange import InProcessResult, _direct_scales
from .logwriter import INT_COLUMNS, LogWriter

#: columns that time the host, not the plant: they differ between any two runs
TIMING_COLUMNS = ("lateness_us", "compute_us", "io_us", "period_us")


class PduLink(Fc23Link):
    """:class:`Fc23Link` whose frames go to the rig's PDU handler instead of a socket: the
    request is packed and the reply checked and unpacked exactly as over TCP."""

    def __init__(self, rig: EmulatedRig, clock: Callable[[], float], unit: int,
                 read_address: int, read_count: int, write_address: int, write_count: int):
        super().__init__("inprocess", 0, unit, read_address, read_count, write_address,
                         write_count, timeout_s=1.0)
        self.rig, self.clock = rig, clock
        self._open = False

    @property
    def connected(self) -> bool:
        return self._open

    def connect(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def transact_request(self) -> bytearray:
        return self.transact_bytes(bytes(self.request[self.body_offset:]))

    def transact_bytes(self, body: bytes) -> bytearray:
        where = f"unit {self.unit} @{self.read_address}"
        if not self._open:
            raise DeviceDisconnected(f"{where}: not connected")
        self._tid = tid = (self._tid + 1) & 0xFFFF
        frame = self._req_head.pack(tid, 0, self._req_len, self.unit, 23, *self._head) + body
        resp = handle_pdu(self.rig, self.unit, frame[7:], self.clock())
        if resp[0] == 23 | 0x80:
            raise DeviceException(f"{where}: Modbus exception {resp[1]}")
        if resp[0] != 23 or resp[1] != 2 * self._read_count or len(resp) != 2 + resp[1]:
            raise DeviceError(f"{where}: unexpected reply (function {resp[0]})")
        return bytearray(7) + resp  # the registers from offset 9, as in a TCP reply


def _pdu(rig: EmulatedRig, clock, unit: int, pdu: bytes, where: str) -> bytes:
    resp = handle_pdu(rig, unit, pdu, clock())
    if resp[0] & 0x80:
        raise DeviceException(f"unit {unit} @{where}: Modbus exception {resp[1]}")
    return resp


_F32 = struct.Struct("<f")
class InProcessDevice(ModbusDevice):
    """:class:`ModbusDevice` on an :class:`EmulatedRig` in this process.

    The cycle: by default a value exchange (:meth:`EmulatedRig.exchange_values`) that does
    what encoding the command, the FC23 and decoding the reply do, without the words: the
    currents rounded to their register's resolution, the forces to float32, the counters as
    they are. Where a value falls outside what the registers carry (a NaN command, a force
    beyond float32) or a fault injection is active it takes the word path instead, which
    raises or reads what the registers give. ``frames=True``: every cycle's FC23 as a PDU
    through :class:`PduLink`, packed and checked as over TCP. Both give the Modbus path's log
    bit for bit (``tests/integration/test_inprocess.py``). The configuration, single writes and
    reads go as FC16/FC3 PDUs to the same handler (what pymodbus sends for them).
    """

    #: the value exchange unwraps its frames in ``_frame_from``, so its word path keeps the
    #: Python codec too: one unwrapping state
    compiled_codec = False

    def __init__(self, rig: EmulatedRig, profile: DeviceProfile | None = None,
                 clock: Callable[[], float] = time.monotonic, frames: bool = False):
        super().__init__("inprocess", 0, profile)
        if not self.fc23:
            raise ValueError("profile: the in-process device needs a one-unit map (FC23)")
        self.rig, self.clock = rig, clock
        self._direct = None if frames else _direct_scales(self.regmap, rig)
        #: cycles exchanged as values (the rest went as words)
        self.value_cycles = 0

    def exchange(self, cmd: BrakeCommand) -> SensorFrame:
        scales = self._direct
        rig = self.rig
        cur = cmd.current_a
        if scales is None or self._link is None or rig.injecting or len(cur) != 4:
            return super().exchange(cmd)
        m = self.profile.current_max_a
        sc = scales[0]
        try:  # what _command_words encodes and the rig decodes: round(c / scale) * scale
            if not (math.isfinite(cur[0]) and math.isfinite(cur[1]) and math.isfinite(cur[2])
                    and math.isfinite(cur[3])):
                raise ValueError  # NaN, ±inf: refused by the word path, never clamped
            k0 = round(min(max(float(cur[0]), 0.0), m[0]) / sc[0])
            k1 = round(min(max(float(cur[1]), 0.0), m[1]) / sc[1])
            k2 = round(min(max(float(cur[2]), 0.0), m[2]) / sc[2])
            k3 = round(min(max(float(cur[3]), 0.0), m[3]) / sc[3])
        except (ValueError, OverflowError, TypeError):  # NaN, inf: the word path's error
            return super().exchange(cmd)
        if not (0 <= k0 <= 0xFFFF and 0 <= k1 <= 0xFFFF and 0 <= k2 <= 0xFFFF
                and 0 <= k3 <= 0xFFFF):
            return super().exchange(cmd)
        bits = (1 if cmd.enable else 0) | (2 if cmd.fault_reset else 0)
        hb = int(cmd.heartbeat) & 0xFFFF
        now = self.clock()
        v = rig.exchange_values((bits, hb, k0, k1, k2, k3), bits, hb,
                                (k0 * sc[0], k1 * sc[1], k2 * sc[2], k3 * sc[3]), now)
        if v is not None:
            st, ft, echo, _late, counter, t_us, fx, fy, e0, e1, e2, e3, c0, c1, c2, c3 = v
            sc = scales[1]
            try:
                if not (-_FLOAT_MAX <= fx <= _FLOAT_MAX and -_FLOAT_MAX <= fy <= _FLOAT_MAX
                        and st <= 0xFFFF and ft <= 0xFFFF and echo <= 0xFFFF):
                    raise ValueError
                fx, fy = _F32.unpack(_F32.pack(fx))[0], _F32.unpack(_F32.pack(fy))[0]
                k0, k1, k2, k3 = (round(c0 / sc[0]), round(c1 / sc[1]), round(c2 / sc[2]),
                                  round(c3 / sc[3]))
                if not (0 <= k0 <= 0xFFFF and 0 <= k1 <= 0xFFFF and 0 <= k2 <= 0xFFFF
                        and 0 <= k3 <= 0xFFFF):
                    raise ValueError
            except (ValueError, OverflowError, TypeError):
                v = None  # what the registers make of it: the word path below
            else:
                self.value_cycles += 1
                return self._frame_from(st, ft, echo, counter, t_us, (e0, e1, e2, e3),
                                        (fx, fy), (k0 * sc[0], k1 * sc[1], k2 * sc[2],
                                                   k3 * sc[3]))
        inp = self._in_spans[0]
        try:
            words = rig.read(inp.unit_id, inp.address, inp.count, now)
        except ModbusError as exc:
            raise DeviceException(f"unit {inp.unit_id} @{inp.address}: Modbus exception "
                                  f"{exc.code}") from None
        return self._frame_words(words)

    def info(self) -> dict:
        return {**super().info(), "kind": "inprocess", "url": "inprocess://emulator",
                "cycle_transport": "inprocess"}

    def connect(self, setup_timeout_s: float = 1.0) -> None:  # noqa: ARG002 - no timeouts
        self.close()
        self._configure_pdus()
        cmd, inp = self._cmd_spans[0], self._in_spans[0]
        link = PduLink(self.rig, self.clock, cmd.unit_id, inp.address, inp.count,
                       cmd.address, cmd.count)
        link.connect()
        self._link = link
        self._reset_unwrap()

    def _configure_pdus(self) -> None:
        rm, rig, clock = self.regmap, self.rig, self.clock
        if "watchdog_timeout_ms" in rm:
            s = rm["watchdog_timeout_ms"]
            w = rm.encode({"watchdog_timeout_ms": self.profile.watchdog_timeout_ms})
            _pdu(rig, clock, s.unit_id, struct.pack(">BHHBH", 16, s.address, 1, 2,
                                                    w[(s.unit_id, s.address)]), s.address)
        if "encoder_counts_per_rev" in rm:
            s = rm["encoder_counts_per_rev"]
            r = _pdu(rig, clock, s.unit_id, struct.pack(">BHH", 3, s.address, s.words),
                     s.address)
            words = struct.unpack_from(f">{s.words}H", r, 2)
            rig_cpr = rm.decode(s.unit_id, s.address, list(words))[s.name]
            if rig_cpr and rig_cpr != self.profile.encoder_counts_per_rev:
                raise DeviceError(
                    "encoder_counts_per_rev: the profile says"
                    f" {self.profile.encoder_counts_per_rev}"
                    f" but the rig reports {rig_cpr} (unit {s.unit_id} @{s.address})")

    def write(self, cmd: BrakeCommand) -> None:
        if self._link is None:
            raise DeviceDisconnected("inprocess: not connected")
        for unit, (start, words) in self._command_words(cmd).items():
            n = len(words)
            _pdu(self.rig, self.clock, unit,
                 struct.pack(f">BHHB{n}H", 16, start, n, 2 * n, *words), start)

    def release(self, cmd: BrakeCommand) -> str | None:
        """The loop's release at a latch (:meth:`ModbusDevice.release`), written to the rig
        in this process: None when written, else why not (never a TCP connection)."""
        try:
            self.write(cmd)
        except (DeviceError, OSError) as exc:
            return f"release not written: {exc}"
        return None

    def read(self) -> SensorFrame:
        if self._link is None:
            raise DeviceDisconnected("inprocess: not connected")
        blocks = {}
        for sp in self._in_spans:
            r = _pdu(self.rig, self.clock, sp.unit_id,
                     struct.pack(">BHH", 3, sp.address, sp.count), sp.address)
            blocks[sp.unit_id] = (sp.address, list(struct.unpack_from(f">{sp.count}H", r, 2)))
        return self._frame(blocks)


class MemorySink:
    """A :class:`brakebench.control.loop.LogSink` that keeps the rows in memory (the table of
    :func:`run_experiment` with ``rows=True``)."""

    error: str | None = None

    def __init__(self) -> None:
        self.rows: list[tuple] = []
        self.meta: dict | None = None
        self.summary: dict | None = None

    def begin(self, experiment_id: str, meta: dict) -> str:  # noqa: ARG002
        self.rows, self.meta = [], meta
        return f"memory://{experiment_id}"

    def row(self, values: tuple) -> None:
        self.rows.append(values)

    def end(self, summary: dict) -> None:
        self.summary = summary

    def table(self) -> pa.Table:
        a = np.array(self.rows, dtype=float).reshape(len(self.rows), len(LOG_COLUMNS))
        cols = [pa.array(a[:, j].astype(np.int64) if c in INT_COLUMNS else a[:, j])
                for j, c in enumerate(LOG_COLUMNS)]
        return pa.table(cols, names=list(LOG_COLUMNS))


def _design(spec: str | dict | Design) -> Design:
    if isinstance(spec, Design):
        return spec
    return design_from_dict(spec) if isinstance(spec, dict) else load_design(spec)


@dataclass
class Point:
    """Everything one lockstep run needs before it starts: the parsed document, the design,
    the profile, the rig, the loop's configuration and the numerics to record."""

    doc: dict
    exp: Any
    design: Design
    profile: DeviceProfile
    rig: EmulatedRig
    cycle: CycleConfig
    loop_config: LoopConfig
    plant_info: dict


def build_point(doc: dict, *, design: str | dict | Design | None = None,
                controller: str | None = None, profile: str | dict | None = None,
                emulator_options: dict | None = None,
                velocity_filter: str | None = None, cycle_engine: str = "python") -> Point:
    """The rig and the loop's configuration for ``doc``, as the bench process builds them
    for its emulator child in lockstep. ``design`` / ``controller`` override the document's;
    ``cycle_engine`` is the loop's :attr:`LoopConfig.cycle_engine` (``python``, ``compiled``
    or ``auto``, which is ``python`` in lockstep). Raises ``ValueError`` naming the field for
    a bad document or engine."""
    resolve_cycle_engine(cycle_engine, "lockstep")  # validates, before the rig is built
    doc = dict(doc)
    if design is not None:
        doc["design"] = design.name if isinstance(design, Design) else design
    if controller is not None:
        doc["controller"] = controller
    exp = parse_experiment(doc)
    d = design if isinstance(design, Design) else _design(doc.get("design", "after"))
    prof = load_profile(profile, d.limits)
    rate = exp.control_rate_hz
    opts, info = plant_numerics(emulator_options, doc, "lockstep", rate)
    from brakebench.emulator.server import build_rig

    rig = build_rig(design=d, mode="lockstep", script=doc,
                    lockstep_period_us=lockstep_period_us(rate),
                    plant_step_s=opts.get("plant_step_s"),
                    integrator=opts.get("integrator") or "implicit",
                    plant_engine=info["plant_engine"])
    cycle = CycleConfig(d, exp.controller, ControlParams(tau_max_nm=prof.effective_torque_max_nm),
                        prof.torque_constant_nm_per_a, prof.current_max_a)
    vf = parse_velocity_filter(velocity_filter) if velocity_filter else VelocityFilter()
    # as the bench process configures its loop for an emulator rig in lockstep
    kmax, ksrc = wall_stiffness_limit(prof, d)
    lcfg = LoopConfig(rate_hz=rate, mode="lockstep", velocity_filter=vf, realtime=False,
                      spin_s=200e-6, spin_min_s=30e-6, reconnect_interval_s=0.5,
                      cycle_engine=cycle_engine, wall_stiffness_max_n_per_m=kmax,
                      wall_stiffness_source=ksrc, force_max_n=prof.force_max_n)
    return Point(doc, exp, d, prof, rig, cycle, lcfg, info)


def run_point(point: Point, device=None, *, data_dir: str | Path | None = None,
              experiment_id: str | None = None, rows: bool = False,
              transport: str = "inprocess", timeout_s: float | None = None,
              on_start: Callable[[EmulatedRig], None] | None = None,
              compute: Callable[..., Any] | None = None,
              knob_sources: dict | None = None,
              numerics_extra: dict | None = None) -> InProcessResult:
    """Run ``point`` on ``device`` (default: :class:`InProcessDevice` on its rig) with the
    control loop, until its summary is in. ``compute``: the loop's per-cycle math (default
    :func:`brakebench.control.cycle.compute_cycle`; see :class:`ControlLoop`). See
    :func:`run_experiment`."""
    exp = point.exp
    dev = device if device is not None else InProcessDevice(point.rig, point.profile)
    writer = LogWriter(data_dir) if data_dir is not None else None
    mem = MemorySink() if rows else None
    sink = _Tee(writer, mem) if writer and mem else (writer or mem)
    if experiment_id is None:
        experiment_id = f"{exp.name}-inprocess"
    loop = ControlLoop(dev, point.cycle, point.loop_config, sink=sink,
                       compute=compute)
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    loop.start()
    try:
        _wait(lambda: loop.fresh_cycles >= 3 or loop.state is State.FAULTED, 30.0,
              "the rig gave no fresh samples")
        numerics = run_numerics(point.plant_info, "emulator", point.doc, exp, transport,
                                sources=knob_sources)
        numerics = {**numerics, **(numerics_extra or {})}
        loop.request("start", experiment_id, exp, numerics, timeout_s=30.0)
        if on_start is not None:
            on_start(point.rig)
        limit = timeout_s if timeout_s is not None else max(60.0, 30.0 * exp.duration_s)
        _wait(lambda: experiment_id in loop.summaries, limit,
              f"the experiment did not end within {limit:g} s")
        if writer is not None:
            writer.wait_idle(60.0)
    finally:
        loop.stop()
        if writer is not None:
            writer.close()
    summary = loop.summaries[experiment_id]
    figures = {"cycles": loop.cycles, "overruns": loop.overruns, "io_errors": loop.io_errors,
               "link_down_cycles": loop.link_down_cycles, "faults": loop.fault_count,
               "fault": loop.fault, "plant_steps": point.rig.plant_steps}
    return InProcessResult(summary=summary, loop=figures,
                           table=mem.table() if mem is not None else None,
                           log_dir=summary.get("log_path") if writer is not None else None,
                           cpu_s=time.process_time() - t_cpu,
                           wall_s=time.perf_counter() - t_wall)


def run_experiment(doc: dict, *, design: str | dict | Design | None = None,
                   controller: str | None = None, data_dir: str | Path | None = None,
                   experiment_id: str | None = None, rows: bool = False,
                   profile: str | dict | None = None, emulator_options: dict | None = None,
                   velocity_filter: str | None = None, timeout_s: float | None = None,
                   on_start: Callable[[EmulatedRig], None] | None = None,
                   compute: Callable[..., Any] | None = None,
                   cycle_engine: str = "python",
                   knob_sources: dict | None = None,
                   lockstep_engine: str = "loop") -> InProcessResult:
    """Run one experiment document in lockstep, in this process, and return its summary.

    ``design`` and ``controller`` override the document's (as ``brakebench run --design``).
    ``data_dir``: write the log as the bench does (``DATA/logs/<experiment_id>/``: meta,
    Arrow segments, summary, Parquet, CSV); ``rows``: keep the rows as a table instead (or
    as well, when both). ``on_start(rig)`` runs once the experiment has started. Raises
    ``ValueError`` naming the field for a bad document, ``TimeoutError`` when the run does
    not end within ``timeout_s`` (default: 30 s per experiment second, at least 60 s).
    ``compute``: another implementation of the loop's per-cycle math (:class:`ControlLoop`).
    ``emulator_options={"plant_engine": "compiled"}``: the numba plant step;
    ``cycle_engine="compiled"``: the numba control cycle (``CompiledCycle``;
    default ``python``, whose logs are bit-identical on every machine).
    ``summary["numerics"]["cycle_engine"]`` records which computed the run.
    ``lockstep_engine="fused"``: the whole cycle compiled, one call per block of cycles
    (:mod:`brakebench.runtime.fused`: the compiled plant and cycle, the same log); a scene
    it cannot run goes to the loop, with ``numerics["lockstep_engine_fallback"]`` saying why
    (``numerics["lockstep_engine"]`` records the engine that ran: ``loop`` or ``fused``).
    """
    from .fused import check_lockstep_engine

    extra = None
    if check_lockstep_engine(lockstep_engine) == "fused" and compute is None \
            and on_start is None:
        from .fused import run_fused, unsupported

        point = build_point(doc, design=design, controller=controller, profile=profile,
                            emulator_options={**(emulator_options or {}),
                                              "plant_engine": "compiled"},
                            velocity_filter=velocity_filter, cycle_engine="compiled")
        why = unsupported(point)
        if why is None:
            return run_fused(point, data_dir=data_dir, experiment_id=experiment_id, rows=rows,
                             knob_sources=knob_sources)
        extra = {"lockstep_engine_requested": "fused", "lockstep_engine_fallback": why}
    elif lockstep_engine == "fused":
        extra = {"lockstep_engine_requested": "fused",
                 "lockstep_engine_fallback": "a plugged-in compute or on_start hook"}
    point = build_point(doc, design=design, controller=controller, profile=profile,
                        emulator_options=emulator_options, velocity_filter=velocity_filter,
                        cycle_engine=cycle_engine)
    return run_point(point, data_dir=data_dir, experiment_id=experiment_id, rows=rows,
                     timeout_s=timeout_s, on_start=on_start, compute=compute,
                     knob_sources=knob_sources, numerics_extra=extra)


class _Tee:
    """Two sinks as one (the log files and the in-memory rows)."""

    def __init__(self, a, b):
        self.a, self.b = a, b

    @property
    def error(self) -> str | None:
        return self.a.error or self.b.error

    def begin(self, experiment_id: str, meta: dict) -> str:
        self.b.begin(experiment_id, meta)
        return self.a.begin(experiment_id, meta)

    def row(self, values: tuple) -> None:
        self.a.row(values)
        self.b.row(values)

    def end(self, summary: dict) -> None:
        self.a.end(summary)
        self.b.end(summary)


def _wait(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    delay = 1e-3
    while not pred():
        if time.monotonic() > t_end:
            raise TimeoutError(what)
        time.sleep(delay)
        delay = min(delay * 2, 0.02)


def deterministic_columns(table: pa.Table) -> list[str]:
    """The columns a lockstep run determines (all but :data:`TIMING_COLUMNS`)."""
    return [c for c in table.column_names if c not in TIMING_COLUMNS]


def log_bits(table: pa.Table) -> dict[str, bytes]:
    """The bytes of every column a lockstep run determines, for a bit-for-bit comparison
    (NaN included: Arrow's ``equals`` finds NaN unequal to itself). ``cycle`` counts from the
    run's first row: the loop's idle cycles before the start depend on the host."""
    out = {}
    for c in deterministic_columns(table):
        a = table.column(c).to_numpy()
        if c == "cycle" and a.size:
            a = a - a[0]
        out[c] = np.ascontiguousarray(a).tobytes()
    return out


def summary_figures(summary: dict) -> dict[str, Any]:
    """The summary's plant figures (what two transports must agree on): not the wall times
    and not ``overruns``, which count the host's late cycles (paced ones while stopping)."""
    keys = ("status", "reason", "duration_s", "controller", "max_gamma_deg", "stuck_s",
            "stuck_moving_s", "stop_hits", "jammed_s", "jammed_moving_s", "max_penetration_m",
            "distance_along_wall_m", "cycles",
            "reference_forces_used", "achieved_rate_hz")
    return {k: summary.get(k) for k in keys}
