"""The bench process: device, control-loop thread, command channel, telemetry, log writer.

Started by :meth:`brakebench.runtime.client.BenchClient.spawn` as
``python -m brakebench.runtime.benchproc``. It reads one JSON line of configuration on stdin,
opens a ``multiprocessing.connection`` listener on 127.0.0.1 (port chosen by the OS, authenticated
with the key from the config), prints ``{"address": [host, port], "pid": …, "rt_cpu": …}`` on
stdout and serves requests until told to close or until its parent's channel goes away.

The loop has this interpreter to itself apart from the request thread, which only copies
small dicts: the service's HTTP load lives in another process (measured: sharing the GIL with
FastAPI drops a 1 kHz loop to ~812 Hz). ``sys.setswitchinterval`` is lowered so the loop
thread gets the GIL back within ~0.5 ms when the request thread is busy.

For ``rig = "emulator"`` the process also owns the emulator: an emulator *process* per scene
(the emulated hand script is part of the plant), restarted when an experiment brings its own
hand script, in the mode asked for (``lockstep`` or ``realtime``).
"""

from __future__ import annotations

import gc
import json
import math
import os
import re
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from dataclasses import asdict, replace
from multiprocessing import AuthenticationError
from multiprocessing.connection import Connection, answer_challenge, deliver_challenge
from pathlib import Path
from typing import Any

from brakebench.control.cycle import CycleConfig, resolve_cycle_engine
from brakebench.control.design import Design, design_from_dict, load_design
from brakebench.control.estimator import VelocityFilter, parse_velocity_filter
from brakebench.control.experiment import (
    MAX_PRIMITIVES,
    ExperimentError,
    Fidelity,
    check_fidelity,
    parse_experiment,
    parse_shapes,
    parse_wall,
)
from brakebench.control.loop import ControlLoop, LoopConfig, LoopRefused, State
from brakebench.control.model.enums import ENGINES
from brakebench.control.model.limits import plant_step_s
from brakebench.control.passive import ControlParams
from brakebench.device.layout import RigLayout
from brakebench.device.profile import load_profile, wall_stiffness_limit

from brakebench.jit import compile_notice

from .client import _layout_of, check_profile_rig
from .cpustat import (
    THROTTLE_WAIT_MS_PER_S,
    THROTTLE_WAIT_US_PER_WAKE,
    CpuMeter,
    PeerWatch,
    rt_budget,
)
from .logwriter import LogWriter
from .logwriter import log_files as _log_files
from .rtcpu import claim_rt_cpu, keep_off_rt_cpus, kernel_preemption, set_home_cpus

EXPERIMENT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}$")


class Refused(Exception):
    """Sent back to the client as BenchError."""


def _load_design(spec: str | dict) -> Design:
    return design_from_dict(spec) if isinstance(spec, dict) else load_design(spec)


#: SCHED_FIFO priority of the bench process's other threads (request, log writer): below the
#: emulator (40) and the loop (50), above every ordinary process
HELPER_FIFO_PRIORITY = 30


def helper_threads_realtime() -> dict:
    """Put this thread (and the threads it starts from now on) at SCHED_FIFO 30.

    The loop thread shares the GIL with the request and log-writer threads. If one of those
    holds the GIL and is preempted by an ordinary process on a busy CPU, the loop thread waits
    for the GIL until that thread runs again - an unbounded priority inversion (seen as 50 ms+
    stalls and comms-watchdog faults while the service was under load). At SCHED_FIFO they run
    whenever they are runnable, so the GIL comes back within the switch interval.
    Children started later are reset to SCHED_OTHER (``brakebench.runtime.emulatorproc``).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HELPER_FIFO_PRIORITY))
    except (OSError, AttributeError) as exc:
        return {"sched_fifo": False, "note": f"helper threads at SCHED_OTHER: {exc}"}
    return {"sched_fifo": True, "fifo_priority": HELPER_FIFO_PRIORITY}


#: Test hooks that stand in for a slow, loaded host (seconds; unset or 0: off):
#: the bench process's start (before it reports its address), and the loop's first connect.
START_DELAY_ENV = "BRAKEBENCH_TEST_START_DELAY_S"
LINK_DELAY_ENV = "BRAKEBENCH_TEST_LINK_DELAY_S"
#: tests: how long a start waits for the loop to take it (default 5 s); past it, not applied
START_REQUEST_TIMEOUT_ENV = "BRAKEBENCH_TEST_START_REQUEST_TIMEOUT_S"


def _env_delay_s(name: str) -> float:
    try:
        return max(0.0, float(os.environ.get(name, "0") or 0))
    except ValueError:
        return 0.0


#: set once the address line is out: nobody reads this process's stdout after it
_ADDRESS_SENT = threading.Event()


def say_compiling(text: str, who: str = "bench") -> None:
    """A compile notice (:func:`brakebench.jit.compile_notice`; ``who``: the bench or
    its emulator, whose notices are passed on): on stderr; and before the address line also on
    stdout as ``{"note": text, "compiling": bool}``, for :meth:`BenchClient.spawn`, whose start
    timeout does not run while a compile does."""
    print(f"brakebench {who}: {text}", file=sys.stderr, flush=True)
    if not _ADDRESS_SENT.is_set():
        print(json.dumps({"note": text, "compiling": text.startswith("compiling ")}),
              flush=True)


def _emulator_note(text: str) -> None:
    say_compiling(text, "emulator")


def _warm_codec(dev):
    """Compile (or load) the device's compiled codec now, in this thread and saying so on a
    cache miss, rather than in the loop thread's first connect, where the start's wait for
    fresh samples would count it."""
    jit = getattr(dev, "_jit", None)  # ModbusDevice: its compiled FC23 codec, where it has one
    if jit is not None:
        from brakebench.device import framecodec

        with compile_notice("the device codec", framecodec.compiled_functions(), 2,
                            say_compiling):
            jit.prepare()
    return dev


def _peer_describer(peer: PeerWatch):
    return lambda: "emulator " + peer.describe()


def _delay_first_connect(dev):
    """Apply :data:`LINK_DELAY_ENV` to the device's first connect (runs in the loop thread)."""
    delay = _env_delay_s(LINK_DELAY_ENV)
    if delay <= 0:
        return dev
    connect = dev.connect
    first = [True]

    def slow_connect(*args, **kwargs):
        if first[0]:
            first[0] = False
            time.sleep(delay)
        return connect(*args, **kwargs)

    dev.connect = slow_connect
    return dev


def _knob_source(doc: dict, exp, key: str) -> str:
    """Where an experiment's knob came from: the document itself or its accuracy preset."""
    if exp.accuracy is not None and doc.get(key) is None:
        return f"preset {exp.accuracy}"
    return "experiment"


def plant_numerics(emulator_options: dict | None, scene_doc: dict | None, mode: str,
                   rate_hz: float) -> tuple[dict, dict]:
    """The emulator's options for a scene and what they resolve to, with their sources.

    An experiment's ``plant_step_s`` / ``integrator`` take precedence over the bench's
    ``emulator_options``; the fidelity is the scene's (chosen from its walls when the
    document gives none), or the emulator's default ``rigid`` without a scene. Shared by the
    bench process and the in-process runner (:mod:`brakebench.runtime.inprocess`), so both
    build the same plant and record the same numerics.
    """
    options = dict(emulator_options or {})
    exp = parse_experiment(scene_doc) if scene_doc is not None else None
    sources = {}
    for key in ("plant_step_s", "integrator"):
        val = getattr(exp, key) if exp is not None else None
        if val is not None:
            options[key], sources[key] = val, _knob_source(scene_doc, exp, key)
        else:
            sources[key] = "bench" if options.get(key) is not None else "default"
    step = plant_step_s(options.get("plant_step_s"), mode)  # checked, or the mode's default
    info = {"plant_step_s": step, "plant_step_source": sources["plant_step_s"],
            "integrator": options.get("integrator") or "implicit",
            "integrator_source": sources["integrator"],
            "plant_engine": lockstep_engine(options.get("plant_engine"))
            if mode == "lockstep" else options.get("plant_engine") or "auto",
            # what was asked; plant_engine is what runs (the emulator resolves ``auto``)
            "plant_engine_requested": options.get("plant_engine") or "auto"}
    if mode == "lockstep":  # the emulator splits each period into equal steps <= step
        period = lockstep_period_us(rate_hz) * 1e-6
        info["plant_step_effective_s"] = period / max(1, math.ceil(period / step - 1e-9))
    if exp is not None:
        info["fidelity"] = asdict(exp.fidelity)
        info["fidelity_source"] = exp.fidelity_source
    else:
        info["fidelity"] = asdict(Fidelity())
        info["fidelity_source"] = "emulator default (no scene)"
    return options, info


#: the plant engine in the emulator's "listening on ..." line
_BANNER_ENGINE = re.compile(r"plant engine (\w+)")


def lockstep_engine(plant_engine: str | None) -> str:
    """The plant engine a lockstep emulator runs for ``--plant-engine`` (``auto`` keeps the
    Python step in lockstep: :func:`brakebench.emulator.server.resolve_engine`)."""
    if plant_engine is not None and plant_engine not in ENGINES:
        raise ValueError(f"plant_engine: must be auto, python or compiled, got {plant_engine!r}")
    return "compiled" if plant_engine == "compiled" else "python"


#: the numerics key that records where each document knob came from
KNOB_SOURCE_KEYS = {"plant_step_s": "plant_step_source", "integrator": "integrator_source",
                    "velocity_filter": "velocity_filter_source",
                    "control_rate_hz": "control_rate_hz_source", "fidelity": "fidelity_source",
                    "accuracy": "accuracy_source"}
#: the source of a knob given on the command line (``brakebench run --plant-step-s …``)
COMMAND_LINE = "command line"


def run_numerics(plant_info: dict, rig: str, doc: dict, exp, transport: str = "modbus",
                 sources: dict | None = None) -> dict:
    """What a run records of its numerics (metadata and summary): the plant's resolved knobs,
    the rig, the transport between loop and rig (``modbus`` or ``inprocess``), the accuracy
    preset and where the velocity filter and the control rate came from. ``sources`` names
    the document keys another layer set (``{"plant_step_s": "command line"}`` for
    ``brakebench run``): where such a knob would read ``experiment``, it reads that instead."""
    numerics = dict(plant_info)
    numerics["rig"] = rig
    numerics["transport"] = transport
    numerics["accuracy"] = exp.accuracy
    if exp.accuracy is not None:
        numerics["accuracy_source"] = "experiment"
    numerics["velocity_filter_source"] = (_knob_source(doc, exp, "velocity_filter")
                                          if exp.velocity_filter is not None else "bench")
    # the loop runs at the bench's rate; a document that names it must agree (checked at start)
    numerics["control_rate_hz_source"] = ("experiment" if doc.get("control_rate_hz") is not None
                                          else "bench")
    for key, src in (sources or {}).items():
        name = KNOB_SOURCE_KEYS.get(key)
        if name is not None and numerics.get(name) == "experiment":
            numerics[name] = src
    return numerics


def lockstep_period_us(rate_hz: float) -> int:
    """The lockstep emulator's period for a loop rate (what the bench starts it with)."""
    return max(10, round(1e6 / rate_hz))


#: emulator supervision: poll interval, failed restarts in a row before giving up, first
#: back-off (doubled per failure)
SUPERVISE_POLL_S = 0.1
#: steal on the loop's CPU (% over the status window) from which the status says so in words
STEAL_NOTE_PCT = 1.0

SUPERVISE_RETRIES = 5
SUPERVISE_BACKOFF_S = 0.25


#: set (to anything but "" or "0") in the environment: no bench of this process tree takes
#: real-time priority (the test suite sets it, so it can run beside a bench that does)
NO_REALTIME_ENV = "BRAKEBENCH_NO_REALTIME"


class Bench:
    def __init__(self, cfg: dict):
        if os.environ.get(NO_REALTIME_ENV, "") not in ("", "0"):
            cfg = {**cfg, "realtime": False, "emulator_priority": "normal"}
        self.cfg = cfg
        self.data_dir = Path(cfg["data_dir"])
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.design_spec = cfg.get("design", "after")
        self.design = _load_design(self.design_spec)
        self.profile = load_profile(cfg.get("profile"), self.design.limits)
        self.rig = cfg.get("rig", "emulator")
        self.mode = cfg.get("emulator_mode", "realtime") if self.rig == "emulator" else "realtime"
        if self.rig == "fake":
            self.mode = cfg.get("emulator_mode", "realtime")
        self.rate_hz = float(cfg.get("rate_hz", 1000.0))
        fake = self.rig == "fake"  # a stand-in rig: no real-time scheduling, no spinning
        rt = self.mode == "realtime" and not fake and bool(cfg.get("realtime", True))
        #: the CPU of the loop thread and the emulator
        if cfg.get("cpus"):  # the CPUs of the process that started this one, before it kept off
            try:
                set_home_cpus(cfg["cpus"])
            except (OSError, ValueError):
                pass
        self.rt_cpu = cfg.get("rt_cpu", claim_rt_cpu()) if rt else None
        # before the bench starts its threads: every thread of this process (imports start
        # some), the threads started from now on (the loop pins itself) and the emulator's
        # process keep off the CPUs other benches claimed. Not off this one's own: its request
        # and log threads hold the GIL the loop needs, and on another bench's CPU that bench's
        # real-time threads would outrank them (the likely cause of a watchdog trip beside a
        # second bench: docs/control.md)
        self.cpus = {"loop": self.rt_cpu, **keep_off_rt_cpus(self.rt_cpu, all_threads=True,
                                                             include_own=True)}
        self.kernel_preemption = kernel_preemption()
        # before any thread is started: the log writer thread inherits this thread's policy
        self.helper_rt = (helper_threads_realtime() if self.mode == "realtime" and not fake
                          and bool(cfg.get("realtime", True)) else {"sched_fifo": False})
        self.keep_awake = None
        if cfg.get("keep_awake") and self.mode == "realtime" and not fake:
            from .keepawake import KeepAwake

            self.keep_awake = KeepAwake()
        self.emulator = None
        self.peer: PeerWatch | None = None  #: the emulator, for reply-timeout messages
        self._rig_lock = threading.RLock()  # emulator swaps: requests and the supervisor
        self._scene_doc: dict | None = None
        self.emulator_priority: dict = {"policy": "normal"}
        self._retired = None
        self.log = LogWriter(self.data_dir)
        self.last_started: str | None = None
        #: the plant the running emulator models: fidelity, plant step, integrator, sources
        self.plant_numerics: dict = {}
        # lockstep: an emulator started with the first experiment's scene stays frozen while
        # the bench idles, so that experiment can run on it without a restart
        self._fresh_scene = cfg.get("scene") if self.mode == "lockstep" else None
        device = self._make_device(scene_doc=cfg.get("scene"))
        params = ControlParams(tau_max_nm=self.profile.effective_torque_max_nm)
        cycle = CycleConfig(self.design, cfg.get("controller", "coercive"), params,
                            self.profile.torque_constant_nm_per_a, self.profile.current_max_a)
        vf = parse_velocity_filter(cfg["velocity_filter"]) if cfg.get(
            "velocity_filter") else VelocityFilter()
        kmax, ksrc = wall_stiffness_limit(self.profile, self.design)
        if resolve_cycle_engine(str(cfg.get("cycle_engine", "auto")), self.mode) == "compiled":
            from brakebench.control import cycle as control_cycle

            # here, not in the loop's constructor, to say so when numba's cache misses
            with compile_notice("the control cycle", control_cycle.compiled_functions(), 4,
                                say_compiling):
                control_cycle.warm_up()
        lcfg = LoopConfig(rate_hz=self.rate_hz, mode=self.mode, velocity_filter=vf,
                          realtime=bool(cfg.get("realtime", True)) and not fake,
                          spin_s=0.0 if fake else 200e-6, spin_min_s=0.0 if fake else 30e-6,
                          reconnect_interval_s=float(cfg.get("reconnect_interval_s", 0.5)),
                          cpu=self.rt_cpu, cycle_engine=str(cfg.get("cycle_engine", "auto")),
                          wall_stiffness_max_n_per_m=kmax, wall_stiffness_source=ksrc,
                          force_max_n=self.profile.force_max_n,
                          **({"idle_rate_hz": float(cfg["idle_rate_hz"])}
                             if cfg.get("idle_rate_hz") is not None else {}),
                          **({"spin_quantile": float(cfg["spin_quantile"])}
                             if cfg.get("spin_quantile") is not None else {}))
        self.loop = ControlLoop(device, cycle, lcfg, sink=self.log)
        self.cpu = CpuMeter()
        self._status_lock = threading.Lock()  # the CPU meter's windows: one status at a time
        self._closing = threading.Event()
        self.supervisor: dict[str, Any] = {"emulator_restarts": 0, "gave_up": False,
                                           "events": []}
        self.loop.start()
        if self.rig == "emulator":
            threading.Thread(target=self._supervise, name="brakebench-supervisor",
                             daemon=True).start()

    # -- the rig
    def _make_device(self, scene_doc: dict | None):
        if self.rig == "fake":
            from brakebench.device.fake import FakeDevice

            from .fakerig import fake_frame_fn

            return FakeDevice(period_s=1.0 / self.rate_hz, frame_fn=fake_frame_fn(self.design))
        layout = _layout_of(self.profile)
        if layout is not None or self.rig == "profile":
            return self._make_profile_device(layout, scene_doc)
        from brakebench.device.modbus import ModbusDevice

        self._scene_doc = scene_doc
        lockstep = self.mode == "lockstep"
        # lockstep replies wait on the CPU, not on a deadline: a generous timeout
        timeout = max(self.profile.timeout_s, 2.0) if lockstep else self.profile.timeout_s
        if self.rig == "emulator":
            key = secrets.token_hex(8)  # this emulator commands only for this bench's device
            self._start_emulator(scene_doc, key)
            dev = ModbusDevice("127.0.0.1", self.emulator.port, self.profile, timeout,
                               master_key=key)
            self.peer = PeerWatch(self.emulator.pid)
            dev.describe_peer = _peer_describer(self.peer)
            dev.peer_runnable = self.peer.runnable
            return _delay_first_connect(_warm_codec(dev))
        return _delay_first_connect(_warm_codec(ModbusDevice.from_url(self.rig, self.profile,
                                                                      timeout)))

    def _start_emulator(self, scene_doc: dict | None, key: str | None,
                        extra: dict | None = None) -> None:
        """Start the emulator process for ``scene_doc`` (``extra``: more of its options); the
        one it replaces is retired, stopped once the loop has let go of it (see _swap_rig)."""
        from .emulatorproc import EmulatorProcess

        old = self.emulator
        opts, self.plant_numerics = self._plant_numerics(scene_doc)
        opts.update(extra or {})
        if self.mode == "realtime":
            opts.setdefault("priority", self.cfg.get("emulator_priority", "normal"))
            if self.rt_cpu is not None:
                opts.setdefault("cpu", self.rt_cpu)
        self.emulator = EmulatorProcess.start(self.design_spec, scene_doc, self.mode,
                                              self.rate_hz, self.data_dir, opts, key,
                                              on_note=_emulator_note)
        said = _BANNER_ENGINE.search(self.emulator.banner)
        if said and said.group(1) != self.plant_numerics.get("plant_engine"):
            # what the emulator runs (``auto`` resolved there), not what was asked
            self.plant_numerics["plant_engine"] = said.group(1)
        self.emulator_priority = {"policy": opts.get("priority", "normal"),
                                  "said": self.emulator.banner}
        self._retired = old  # stopped once the loop has let go of it (see _swap_rig)

    def _make_profile_device(self, layout, scene_doc: dict | None):
        """A profile with ``devices``: its devices over Modbus, one connection each, talked to
        at once (:class:`brakebench.device.multidevice.MultiDevice`)."""
        check_profile_rig(self.rig, layout is not None, self.profile.name)
        from brakebench.device.multidevice import MultiDevice

        self._scene_doc = scene_doc
        timeout = period = None  # each device's own timeout; host time
        if self.rig == "emulator":  # the emulator serves the profile's devices on free ports
            self._start_emulator(scene_doc, None, {"profile": self._profile_file(),
                                                   "free_ports": True})
            bound = self.emulator.devices
            missing = [d.name for d in layout.devices if d.name not in bound]
            if missing:
                raise OSError(f"emulator: did not say where device {missing[0]} listens")
            layout = RigLayout(layout.name, tuple(
                replace(d, host=bound[d.name][0], port=bound[d.name][1])
                for d in layout.devices), layout.regmap, layout.substitutes)
            self.peer = PeerWatch(self.emulator.pid)
            if self.mode == "lockstep":  # replies wait on the CPU, not on a deadline
                timeout = max(self.profile.timeout_s, 2.0)
                period = lockstep_period_us(self.rate_hz) * 1e-6
        return _delay_first_connect(MultiDevice(layout, self.profile, timeout,
                                                cycle_period_s=period))

    def _profile_file(self) -> str:
        """The profile as a file the emulator can read (a path as given, or a dict written)."""
        spec = self.cfg.get("profile")
        if isinstance(spec, dict):
            p = self.data_dir / "emulator" / "profile.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(spec))
            return str(p)
        return str(Path(spec).resolve())

    def _plant_numerics(self, scene_doc: dict | None) -> tuple[dict, dict]:
        return plant_numerics(self.cfg.get("emulator_options"), scene_doc, self.mode,
                              self.rate_hz)

    def _wait_ready(self, what: str, timeout_s: float | None = None) -> None:
        """Wait until the loop has a link and fresh samples (what arming and a start need).

        A freshly started emulator answers only once the loop's connect and first exchanges
        have run, which on a loaded host takes a while after the process is up.
        """
        timeout_s = float(self.cfg.get("ready_timeout_s") or 10.0) if timeout_s is None \
            else timeout_s
        t_end = time.monotonic() + timeout_s
        while True:
            if self.loop.status()["rig"]["link_ok"] and self.loop.fresh_cycles >= 3:
                return
            if time.monotonic() >= t_end:
                raise Refused(f"{what}: timed out after {timeout_s:g} s waiting for the link to "
                              "the rig and fresh sensor data")
            time.sleep(0.01)

    def _swap_rig(self, scene_doc: dict | None) -> None:
        """Restart the emulator with a new scene and hand the loop the new device (idle only)."""
        with self._rig_lock:
            self._swap_rig_locked(scene_doc)

    def _swap_rig_locked(self, scene_doc: dict | None) -> None:
        # a planned restart: the link events it causes (the old emulator starved while the new
        # one starts, refused reconnects) are information in the fault log, not warnings
        log = self.loop.fault_log
        log.planned = "emulator restart for the experiment's scene"
        try:
            dev = self._make_device(scene_doc)
            try:
                self.loop.request("swap_device", dev, timeout_s=10.0)
            finally:
                old, self._retired = self._retired, None
                if old is not None:
                    old.stop()
            log.append((time.time(), self.loop.state.value, "emulator restarted for the "
                        "experiment's scene (planned)"), "info")
            self._wait_ready("the new emulator")
        finally:
            log.planned = None

    # -- supervision of the emulator process
    def _note(self, text: str) -> None:
        ev = self.supervisor["events"]
        ev.append([time.time(), text])
        del ev[:-10]
        self.loop.fault_log.append((time.time(), self.loop.state.value, text))
        print(f"brakebench bench: {text}", file=sys.stderr, flush=True)

    def _supervise(self) -> None:
        """Restart an emulator process that died (``kill -9``, a crash). The loop has already
        lost its link (a fault when the brakes could be on; the emulator's currents died with
        it); a new emulator with the same scene is started and handed to the loop, so a fault
        reset can clear. Bounded: at most :data:`SUPERVISE_RETRIES` failed restarts in a row,
        with a doubling back-off; an emulator that stayed up a minute resets the count."""
        failures = 0
        up_since = time.monotonic()
        while not self._closing.wait(SUPERVISE_POLL_S):
            emu = self.emulator
            if emu is None or emu.proc.poll() is None:
                if failures and time.monotonic() - up_since > 60.0:
                    failures = 0
                continue
            code = emu.proc.returncode
            if emu is not self.emulator:  # a retired one (a scene swap stopped it): not a death
                continue
            if failures >= SUPERVISE_RETRIES:
                if not self.supervisor["gave_up"]:
                    self.supervisor["gave_up"] = True
                    self._note(f"emulator process exited (code {code}); gave up after "
                               f"{failures} failed restarts: restart the bench")
                continue
            wait = SUPERVISE_BACKOFF_S * 2 ** failures
            self._note(f"emulator process exited (code {code}); restarting in {wait:g} s "
                       f"(attempt {failures + 1} of {SUPERVISE_RETRIES})")
            if self._closing.wait(wait):
                return
            try:
                self._wait_released()
                with self._rig_lock:
                    if self.emulator is not emu:
                        continue  # replaced meanwhile (a new scene)
                    self._swap_rig_locked(self._scene_doc)
            except Exception as exc:  # noqa: BLE001 - count it and back off
                failures += 1
                self._note(f"emulator restart failed: {type(exc).__name__}: {exc}")
                continue
            failures = 0
            up_since = time.monotonic()
            self.supervisor["emulator_restarts"] += 1
            self._note(f"emulator restarted (pid {self.emulator.pid}); "
                       "reset the fault to continue")

    def _wait_released(self, timeout_s: float = 5.0) -> None:
        """The loop leaves a faulted or idle state only by request: wait until it is in one
        (a lost link latches from any other state within a cycle)."""
        t_end = time.monotonic() + timeout_s
        while self.loop.state not in (State.IDLE, State.FAULTED):
            if time.monotonic() > t_end:
                raise Refused(f"the loop is still {self.loop.state.value}")
            time.sleep(0.01)

    # -- requests (request thread)
    def handle(self, method: str, args: tuple, kwargs: dict) -> Any:
        fn = getattr(self, "rq_" + method, None)
        if fn is None:
            raise Refused(f"unknown method {method!r}")
        return fn(*args, **kwargs)

    def _loop_request(self, name: str, *args: Any, timeout_s: float = 5.0) -> Any:
        try:
            return self.loop.request(name, *args, timeout_s=timeout_s)
        except LoopRefused as exc:
            raise Refused(str(exc)) from None

    def rq_status(self) -> dict:
        with self._status_lock:
            return self._status()

    def _status(self) -> dict:
        st = self.loop.status()
        st["rig"]["kind_requested"] = self.rig
        st["rig"]["design"] = self.design.name
        st["rig"]["emulator_mode"] = self.mode if self.rig in ("emulator", "fake") else None
        st["realtime"]["helper_threads"] = self.helper_rt
        st["realtime"]["cpus"] = self.cpus
        st["realtime"]["kernel_preemption"] = self.kernel_preemption
        st["realtime"]["keep_awake"] = self.keep_awake.info() if self.keep_awake else None
        if self.emulator is not None:
            st["rig"]["emulator_pid"] = self.emulator.pid
            st["rig"]["emulator_alive"] = self.emulator.proc.poll() is None
        #: why the bench interrupts the link on purpose now (e.g. an emulator restart), or None
        st["rig"]["planned_interruption"] = self.loop.fault_log.planned
        st["supervisor"] = {**self.supervisor, "events": list(self.supervisor["events"])}
        st["cost"], throttle = self._cost()
        st["realtime"].update(throttle)
        return st

    def _cost(self) -> tuple[dict, dict]:
        """CPU of this process and the emulator's (% of one core), the loop thread's run-queue
        wait and whether it means RT throttling."""
        pids = {"bench": os.getpid()}
        if self.emulator is not None:
            pids["emulator"] = self.emulator.pid
        c = self.cpu.sample(pids, self.loop.native_id, self.rt_cpu)
        if self.peer is not None:
            self.peer.mark()  # a reply timeout says what the emulator did since this poll
        wait, per_wake = c["loop_wait_ms_per_s"], c["loop_wait_us_per_wake"]
        fifo = bool(self.loop.realtime.get("sched_fifo"))
        long_waits = (wait is not None and per_wake is not None
                      and wait > THROTTLE_WAIT_MS_PER_S and per_wake > THROTTLE_WAIT_US_PER_WAKE)
        throttled = fifo and long_waits
        note = None
        if throttled:
            note = (f"RT throttling: the loop thread (SCHED_FIFO) waited {wait:.0f} ms/s for a "
                    f"CPU ({per_wake:.0f} µs per wake-up); the kernel's real-time budget is "
                    f"spent")
        elif long_waits:
            note = f"the loop thread waited {wait:.0f} ms/s for a CPU (no real-time priority)"
        steal = c["loop_cpu_steal_pct"]
        if steal is not None and steal >= STEAL_NOTE_PCT:
            note = ((note + "; ") if note else "") + (
                f"host steal {steal:.0f} % of the loop's CPU: the hypervisor ran something else"
                " there, and the loop misses the deadlines that fall in it")
        cpu = {k: v for k, v in c["cpu_pct"].items()}
        known = [v for v in cpu.values() if v is not None]
        cost = {"cpu_pct": cpu, "total_cpu_pct": sum(known) if known else None,
                "window_s": c["window_s"]}
        return cost, {"loop_wait_ms_per_s": wait, "loop_wait_us_per_wake": per_wake,
                      "emulator_wait_ms_per_s": c["emulator_wait_ms_per_s"],
                      "emulator_wait_us_per_wake": c["emulator_wait_us_per_wake"],
                      "throttled": throttled,
                      "throttle_note": note, "steal_pct": c["steal_pct"],
                      "loop_cpu_steal_pct": steal, **rt_budget()}

    def rq_timing(self, window: int | None = None) -> dict:
        t = self.loop.timing(window=window)
        t["realtime"] = {k: v for k, v in self.loop.realtime.items() if not k.startswith("_")}
        t["realtime"]["helper_threads"] = self.helper_rt
        t["realtime"]["cpus"] = self.cpus
        t["realtime"]["kernel_preemption"] = self.kernel_preemption
        t["realtime"]["keep_awake"] = self.keep_awake.info() if self.keep_awake else None
        t["rate_hz"] = self.rate_hz
        t["device"] = self.loop.device.info()
        t["emulator_priority"] = self.emulator_priority
        return t

    def rq_arm(self) -> None:
        self._loop_request("arm")

    def rq_disarm(self) -> None:
        self._loop_request("disarm")

    def rq_reset_fault(self) -> None:
        self._loop_request("reset")

    def rq_estop(self) -> None:
        self._loop_request("estop")

    def rq_set_walls(self, walls: list) -> None:
        if not isinstance(walls, list):
            raise ExperimentError("walls", "need a list of wall objects")
        parsed = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
        if len(parsed) + len(self.loop.shapes) > MAX_PRIMITIVES:
            raise ExperimentError("walls", f"at most {MAX_PRIMITIVES} primitives per scene "
                                  f"counting shapes ({len(self.loop.shapes)} shapes set)")
        if parsed and self.rig == "emulator":
            check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), parsed)
        self._loop_request("set_walls", parsed)

    def rq_set_scene(self, walls: list, shapes: list) -> None:
        """Walls and shapes at once (the service's scene): no count check against the old."""
        if not isinstance(walls, list):
            raise ExperimentError("walls", "need a list of wall objects")
        pw = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
        ps = parse_shapes(shapes, len(pw))
        if (pw or ps) and self.rig == "emulator":
            check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), pw + ps)
        self._loop_request("set_scene", pw, ps)

    def rq_set_shapes(self, shapes: list) -> None:
        """The scene's circles, polygons and guides (the ``shapes`` list of an experiment)."""
        parsed = parse_shapes(shapes, len(self.loop.walls))
        if parsed and self.rig == "emulator":
            check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), parsed)
        self._loop_request("set_shapes", parsed)

    def rq_set_controller(self, name: str) -> None:
        CycleConfig(self.design, name)  # validates
        self._loop_request("controller", name)

    def rq_start_experiment(self, experiment_id: str, doc: dict) -> None:
        if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
            raise ExperimentError("experiment_id", "must be 1-100 characters of A-Z a-z 0-9 _ . - "
                                  f"(not starting with a symbol), got {experiment_id!r}")
        exp = parse_experiment(doc)
        self.loop.check_limits(exp.walls, exp.shapes)  # the loop checks again; before a swap
        if isinstance(doc, dict) and "design" in doc:
            want = _load_design(doc["design"])
            if (want.l_m, want.k) != (self.design.l_m, self.design.k):
                raise ExperimentError("design", f"the bench runs design {self.design.name!r}; "
                                      f"this experiment needs {want.name!r} (restart the bench "
                                      "with that design)")
        if abs(exp.control_rate_hz - self.rate_hz) > 1e-9:
            raise ExperimentError("control_rate_hz",
                                  f"the bench loop runs at {self.rate_hz:g} Hz;"
                                  f" got {exp.control_rate_hz:g}"
                                  " (restart the bench with that rate)")
        if (Path(self.data_dir) / "logs" / experiment_id).exists():
            raise ExperimentError("experiment_id", f"{experiment_id!r} already has a log")
        st = self.loop.state
        if st not in (State.IDLE, State.ARMED):
            fault = self.loop.fault if st is State.FAULTED else None
            raise Refused(f"start_experiment: not allowed in state {st.value}"
                          + (f" (fault: {fault}; reset it first)" if fault else ""))
        if self.rig == "emulator" and exp.hand is not None:
            fresh = self._fresh_scene is not None and self._fresh_scene == doc
            self._fresh_scene = None
            if not fresh or st is State.ARMED:
                if st is State.ARMED:
                    self._loop_request("disarm")
                self._swap_rig(doc)
        elif self.rig == "emulator":
            # no hand: the experiment runs on the emulator already up; it must model what the
            # experiment asks for
            want, _ = self._plant_numerics(doc)
            for key in ("plant_step_s", "integrator"):
                if getattr(exp, key) is not None and want[key] != self.plant_numerics.get(key):
                    raise ExperimentError(key, f"the emulator runs {key} = "
                                          f"{self.plant_numerics.get(key)!r}; this experiment "
                                          f"needs {want[key]!r} (give it a hand script, or "
                                          "restart the bench with that setting)")
            check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), exp.scene)
        if self.rig != "fake":
            # every path waits for the link: a fresh emulator (the scene the bench started
            # with) or a rig that has just reconnected may not have delivered samples yet
            self._wait_ready("start_experiment")
        self.last_started = experiment_id
        numerics = run_numerics(self.plant_numerics if self.rig == "emulator" else {},
                                self.rig, doc, exp, sources=self.cfg.get("knob_sources"))
        dinfo = self.loop.device.info()
        if "substitutes" in dinfo:  # a profile's devices: what stands in for what they lack
            numerics["substitutes"] = dinfo["substitutes"]
            numerics["devices"] = [{k: d[k] for k in ("name", "url", "unit", "cycle_functions")}
                                   for d in dinfo["devices"]]
        # the log's copy of the document is made here, not in the loop thread
        self._loop_request("start", experiment_id, exp, numerics, exp.to_dict(),
                           timeout_s=_env_delay_s(START_REQUEST_TIMEOUT_ENV) or 5.0)

    def rq_stop_experiment(self) -> None:
        self._loop_request("stop")

    def rq_experiment_summary(self, experiment_id: str | None = None) -> dict | None:
        eid = experiment_id or self.last_started
        if eid is None:
            return None
        s = self.loop.summaries.get(eid)
        if s is None:
            return None
        if not self.log.wait_idle(0.0):
            return None  # files are still being written
        return s

    def rq_log_files(self, experiment_id: str) -> dict:
        if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
            raise ExperimentError("experiment_id", f"invalid id {experiment_id!r}")
        d = self.data_dir / "logs" / experiment_id
        if not d.is_dir():
            raise ExperimentError("experiment_id", f"no log for {experiment_id!r}")
        return _log_files(d)

    def rq_telemetry(self, since_seq: int) -> list:
        return self.loop.telemetry_since(int(since_seq))

    def close(self) -> None:
        self._closing.set()
        try:
            if self.loop.alive:
                try:
                    self.loop.request("estop", timeout_s=1.0)
                except LoopRefused:
                    pass
            self.loop.stop()
        finally:
            self.log.close()
            if self.emulator is not None:
                self.emulator.stop()
            if self.keep_awake is not None:
                self.keep_awake.stop()


def serve(cfg: dict) -> None:
    sys.setswitchinterval(0.0005)
    import logging

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # faults are reported, not logged
    authkey = bytes.fromhex(cfg["authkey"])
    listener = socket.create_server(("127.0.0.1", 0), backlog=8)
    bench = None
    try:
        bench = Bench(cfg)
    except Exception as exc:
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
        listener.close()
        raise SystemExit(2) from None
    # E-stop out of band: the client signals SIGUSR1, which this (main, request-serving) thread
    # handles between bytecodes even while it is busy with another request such as an emulator
    # swap; the loop latches the fault within one period.
    signal.signal(signal.SIGUSR1, lambda signum, frame: bench.loop.estop_nowait())
    # Everything allocated so far (modules, numpy, pyarrow, pymodbus) lives as long as the
    # process: move it out of the collector's view, so a full collection scans only what
    # was allocated since, and does not pause the loop thread for milliseconds.
    gc.collect()
    gc.freeze()
    delay = _env_delay_s(START_DELAY_ENV)
    if delay:
        time.sleep(delay)
    print(json.dumps({"address": list(listener.getsockname()[:2]), "pid": os.getpid(),
                      "rt_cpu": bench.rt_cpu}),
          flush=True)
    _ADDRESS_SENT.set()
    stop = threading.Event()

    def on_term(signum, frame):  # noqa: ARG001
        stop.set()
        try:
            listener.close()
        except OSError:
            pass

    signal.signal(signal.SIGTERM, on_term)
    try:
        while not stop.is_set():
            try:
                sock, peer = listener.accept()
            except OSError:
                break
            conn = _authenticate(sock, authkey, peer)
            if conn is None:
                continue  # refused and logged: keep listening for the owner
            # while the owner is served here, its read channel is accepted on another thread
            threading.Thread(target=_accept_reads, args=(listener, authkey, bench),
                             name="brakebench-reads", daemon=True).start()
            if _serve_conn(bench, conn):
                break
    finally:
        bench.close()
        try:
            listener.close()
        except OSError:
            pass


#: how long a connecting client may take over the authentication handshake
HANDSHAKE_TIMEOUT_S = 5.0


def _authenticate(sock: socket.socket, authkey: bytes, peer) -> Connection | None:
    """The HMAC challenge both ways (as ``multiprocessing.connection.Listener.accept``), or
    None for a client that fails it, closes early or stalls: the owner must still be able to
    connect after a wrong-key, connect-and-close or silent connection."""
    sock.setblocking(True)
    conn = Connection(sock.detach())
    # a client that never answers would hold the only accepting thread: cut it off
    timer = threading.Timer(HANDSHAKE_TIMEOUT_S, _shutdown_fd, (conn.fileno(),))
    timer.daemon = True
    timer.start()
    try:
        deliver_challenge(conn, authkey)
        answer_challenge(conn, authkey)
        return conn
    except (AuthenticationError, EOFError, OSError) as exc:
        print(f"brakebench bench: refused a connection from {peer[0]}:{peer[1]} "
              f"({type(exc).__name__}: {exc or 'closed'})", file=sys.stderr, flush=True)
        conn.close()
        return None
    finally:
        timer.cancel()


def _shutdown_fd(fd: int) -> None:
    try:
        s = socket.socket(fileno=os.dup(fd))
    except OSError:
        return
    try:
        s.shutdown(socket.SHUT_RDWR)  # the blocked read returns EOF
    except OSError:
        pass
    finally:
        s.close()


#: what the read channel serves: reads that never wait for the loop or the rig
READ_METHODS = frozenset({"status", "telemetry", "timing", "experiment_summary", "log_files"})


def _accept_reads(listener: socket.socket, authkey: bytes, bench: Bench) -> None:
    """Serve the owner's read channel: status, telemetry and the other reads, on their own
    thread, so that a command that takes seconds (an experiment start that starts an emulator,
    a reset) does not freeze the page's status and telemetry. One read connection at a time;
    it needs the same key as the owner's."""
    while True:
        try:
            sock, peer = listener.accept()
        except OSError:
            return  # the listener closed: the process is shutting down
        conn = _authenticate(sock, authkey, peer)
        if conn is not None:
            _serve_conn(bench, conn, READ_METHODS)


def _serve_conn(bench: Bench, conn, only: frozenset[str] | None = None) -> bool:
    """Serve one client connection. Returns True when the client asked the process to close
    (or, for the owner's channel, went away). ``only``: the methods this channel serves (a
    read channel: its end or a ``close`` on it ends only the channel)."""
    with conn:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return only is None  # the owner is gone: shut down (brakes released in close)
            method, args, kwargs = msg
            if method == "close":
                conn.send(("ok", None))
                return only is None
            if only is not None and method not in only:
                conn.send(("refused", f"{method}: the read channel serves only "
                                      f"{', '.join(sorted(only))}"))
                continue
            try:
                result = bench.handle(method, tuple(args), dict(kwargs))
                reply = ("ok", result)
            except ValueError as exc:
                reply = ("value_error", str(exc))
            except Refused as exc:
                reply = ("refused", str(exc))
            except Exception as exc:  # report, keep serving
                reply = ("refused", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            try:
                conn.send(reply)
            except (EOFError, OSError):
                return True


def main() -> None:
    # Ctrl-C in a terminal reaches the whole process group; the owner (service or CLI) decides
    # how to shut down and closes the channel, so the bench ignores SIGINT itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # logs, summaries and emulator files are research data of one user: 0600 files, 0700 dirs
    os.umask(0o077)
    line = sys.stdin.readline()
    cfg = json.loads(line)
    serve(cfg)


if __name__ == "__main__":
    main()
