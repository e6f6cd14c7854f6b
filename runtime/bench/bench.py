"""The bench: the rig (a device, and for ``rig="emulator"`` the emulator process per scene),
the control-loop thread and the log writer, in the bench process.

For ``rig = "emulator"`` the bench owns the emulator: an emulator *process* per scene (the
emulated hand script is part of the plant), restarted when an experiment brings its own hand
script, in the mode asked for (``lockstep`` or ``realtime``), and supervised
(:mod:`.supervision`). Its real-time policy (the loop's CPU, the helper threads' priority,
keep-awake) is :mod:`brakebench.realtime`'s.
"""

from __future__ import annotations

import json
import secrets
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from brakebench.control.cycle import CycleConfig, resolve_cycle_engine
from brakebench.control.design import Design, design_from_dict, load_design
from brakebench.control.estimator import VelocityFilter, parse_velocity_filter
from brakebench.control.loop import (
    ControlLoop,
    EStop,
    LoopConfig,
    LoopRefused,
    LoopRequest,
    State,
    SwapDevice,
)
from brakebench.control.passive import ControlParams
from brakebench.device.layout import RigLayout
from brakebench.device.profile import load_profile, wall_stiffness_limit

from brakebench.jit import compile_notice
from brakebench.realtime.accounting import CpuMeter, PeerWatch
from brakebench.realtime.cpus import (
    claim_rt_cpu,
    keep_off_rt_cpus,
    kernel_preemption,
    set_home_cpus,
)
from brakebench.realtime.process import helper_threads_realtime, realtime_refused

from ..logwriter import LogWriter
from .config import BenchConfig, check_profile_rig, layout_of
from .numerics import lockstep_period_us, plant_numerics
from .requests import Refused
from .stdout import say_compiling
from .supervision import EmulatorChild, supervise


def load_design_spec(spec: str | dict) -> Design:
    return design_from_dict(spec) if isinstance(spec, dict) else load_design(spec)


def _emulator_note(text: str) -> None:
    say_compiling(text, "emulator")


def _warm_codec(dev):
    """Compile (or load) the device's compiled codec now, in this thread and saying so on a
    cache miss, rather than in the loop thread's first connect, where the start's wait for
    fresh samples would count it."""
    jit = getattr(dev, "_jit", None)  # ModbusDevice: its compiled FC23 codec, where it has one
    if jit is not None:
        from brakebench.device import framecodec

        with compile_notice("the device codec", framecodec.compiled_functions(), 4,
                            say_compiling):
            jit.prepare()
    return dev


def _peer_describer(peer: PeerWatch):
    return lambda: "emulator " + peer.describe()


class Bench:
    """The bench: its rig (and emulator child), the loop, the log writer; what it answers is
    :mod:`.api`'s."""

    def __init__(self, cfg: BenchConfig):
        if realtime_refused():
            cfg = replace(cfg, realtime=False, emulator_priority="normal")
        self.cfg = cfg
        self.data_dir = Path(cfg.data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.design_spec = cfg.design
        self.design = load_design_spec(self.design_spec)
        self.profile = load_profile(cfg.profile, self.design.limits)
        self.rig = cfg.rig
        self.mode = cfg.emulator_mode if self.rig in ("emulator", "fake") else "realtime"
        self.rate_hz = float(cfg.rate_hz)
        fake = self.rig == "fake"  # a stand-in rig: no real-time scheduling, no spinning
        rt = self.mode == "realtime" and not fake and cfg.realtime
        #: the CPU of the loop thread and the emulator
        if cfg.cpus:  # the CPUs of the process that started this one, before it kept off
            try:
                set_home_cpus(cfg.cpus)
            except (OSError, ValueError):
                pass
        self.rt_cpu = claim_rt_cpu() if rt else None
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
        self.helper_rt = helper_threads_realtime() if rt else {"sched_fifo": False}
        self.keep_awake = None
        if cfg.keep_awake and self.mode == "realtime" and not fake:
            from brakebench.realtime.keepawake import KeepAwake

            self.keep_awake = KeepAwake()
        self.emulator: EmulatorChild | None = None
        self.peer: PeerWatch | None = None  #: the emulator, for reply-timeout messages
        self.rig_lock = threading.RLock()  # emulator swaps: requests and the supervisor
        self.scene_doc: dict | None = None
        self.emulator_priority: dict = {"policy": "normal"}
        self._retired = None
        self.log = LogWriter(self.data_dir)
        self.last_started: str | None = None
        #: the plant the running emulator models: fidelity, plant step, integrator, sources
        self.plant_numerics: dict = {}
        # lockstep: an emulator started with the first experiment's scene stays frozen while
        # the bench idles, so that experiment can run on it without a restart
        self.fresh_scene = cfg.scene if self.mode == "lockstep" else None
        device = self._make_device(scene_doc=cfg.scene)
        params = ControlParams(tau_max_nm=self.profile.effective_torque_max_nm)
        cycle = CycleConfig(self.design, cfg.controller, params,
                            self.profile.torque_constant_nm_per_a, self.profile.current_max_a)
        vf = parse_velocity_filter(cfg.velocity_filter) if cfg.velocity_filter \
            else VelocityFilter()
        kmax, ksrc = wall_stiffness_limit(self.profile, self.design)
        if resolve_cycle_engine(cfg.cycle_engine, self.mode) == "compiled":
            from brakebench.control import cycle as control_cycle

            # here, not in the loop's constructor, to say so when numba's cache misses
            with compile_notice("the control cycle", control_cycle.compiled_functions(), 8,
                                say_compiling):
                control_cycle.warm_up()
        lcfg = LoopConfig(rate_hz=self.rate_hz, mode=self.mode, velocity_filter=vf,
                          realtime=cfg.realtime and not fake,
                          **({"spin_s": 0.0, "spin_min_s": 0.0} if fake else {}),  # no spin
                          cpu=self.rt_cpu, cycle_engine=cfg.cycle_engine,
                          wall_stiffness_max_n_per_m=kmax, wall_stiffness_source=ksrc,
                          force_max_n=self.profile.force_max_n,
                          **({"idle_rate_hz": float(cfg.idle_rate_hz)}
                             if cfg.idle_rate_hz is not None else {}),
                          **({"spin_quantile": float(cfg.spin_quantile)}
                             if cfg.spin_quantile is not None else {}))
        self.loop = ControlLoop(device, cycle, lcfg, sink=self.log)
        self.cpu = CpuMeter()
        self.status_lock = threading.Lock()  # the CPU meter's windows: one status at a time
        self.closing = threading.Event()
        self.supervisor: dict[str, Any] = {"emulator_restarts": 0, "gave_up": False,
                                           "events": []}
        self.loop.start()
        if self.rig == "emulator":
            threading.Thread(target=supervise, args=(self,), name="brakebench-supervisor",
                             daemon=True).start()

    # -- the rig
    def _make_device(self, scene_doc: dict | None):
        if self.rig == "fake":
            from brakebench.device.fake import FakeDevice

            from ..fakerig import fake_frame_fn

            return FakeDevice(period_s=1.0 / self.rate_hz, frame_fn=fake_frame_fn(self.design))
        layout = layout_of(self.profile)
        if layout is not None or self.rig == "profile":
            return self._make_profile_device(layout, scene_doc)
        from brakebench.device.modbus import ModbusDevice

        self.scene_doc = scene_doc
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
            return self._slow_link(_warm_codec(dev))
        return self._slow_link(_warm_codec(ModbusDevice.from_url(self.rig, self.profile,
                                                                 timeout)))

    def _start_emulator(self, scene_doc: dict | None, key: str | None,
                        extra: dict | None = None) -> None:
        """Start the emulator process for ``scene_doc`` (``extra``: more of its options); the
        one it replaces is retired, stopped once the loop has let go of it (see _swap_rig)."""
        old = self.emulator
        opts, self.plant_numerics = self.plant_numerics_for(scene_doc)
        opts.update(extra or {})
        if self.mode == "realtime":
            opts.setdefault("priority", self.cfg.emulator_priority)
            if self.rt_cpu is not None:
                opts.setdefault("cpu", self.rt_cpu)
        self.emulator = EmulatorChild.start(self.design_spec, scene_doc, self.mode,
                                              self.rate_hz, self.data_dir, opts, key,
                                              on_note=_emulator_note)
        # what the emulator runs (``auto`` resolved there), not what was asked
        self.plant_numerics["plant_engine"] = self.emulator.ready.plant_engine
        self.emulator_priority = {"policy": opts.get("priority", "normal"),
                                  "said": self.emulator.banner}
        self._retired = old  # stopped once the loop has let go of it (see _swap_rig)

    def _make_profile_device(self, layout, scene_doc: dict | None):
        """A profile with ``devices``: its devices over Modbus, one connection each, talked to
        at once (:class:`brakebench.device.multidevice.MultiDevice`)."""
        check_profile_rig(self.rig, layout is not None, self.profile.name)
        from brakebench.device.multidevice import MultiDevice

        self.scene_doc = scene_doc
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
        return self._slow_link(MultiDevice(layout, self.profile, timeout, cycle_period_s=period))

    def _profile_file(self) -> str:
        """The profile as a file the emulator can read (a path as given, or a dict written)."""
        spec = self.cfg.profile
        if isinstance(spec, dict):
            p = self.data_dir / "emulator" / "profile.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(spec))
            return str(p)
        return str(Path(spec).resolve())

    def plant_numerics_for(self, scene_doc: dict | None) -> tuple[dict, dict]:
        return plant_numerics(self.cfg.emulator_options, scene_doc, self.mode, self.rate_hz)

    def _slow_link(self, dev):
        """:attr:`TestHooks.link_delay_s` on the device's first connect (runs in the loop
        thread): a stand-in for a slow host."""
        delay = self.cfg.test_hooks.link_delay_s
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

    def wait_ready(self, what: str, timeout_s: float | None = None) -> None:
        """Wait until the loop has a link and fresh samples (what arming and a start need).

        A freshly started emulator answers only once the loop's connect and first exchanges
        have run, which on a loaded host takes a while after the process is up.
        """
        timeout_s = float(self.cfg.ready_timeout_s or 10.0) if timeout_s is None else timeout_s
        t_end = time.monotonic() + timeout_s
        while True:
            if self.loop.status()["rig"]["link_ok"] and self.loop.fresh_cycles >= 3:
                return
            if time.monotonic() >= t_end:
                raise Refused(f"{what}: timed out after {timeout_s:g} s waiting for the link to "
                              "the rig and fresh sensor data")
            time.sleep(0.01)

    def swap_rig(self, scene_doc: dict | None) -> None:
        """Restart the emulator with a new scene and hand the loop the new device (idle only)."""
        with self.rig_lock:
            self.swap_rig_locked(scene_doc)

    def swap_rig_locked(self, scene_doc: dict | None) -> None:
        # a planned restart: the link events it causes (the old emulator starved while the new
        # one starts, refused reconnects) are information in the fault log, not warnings
        log = self.loop.fault_log
        log.planned = "emulator restart for the experiment's scene"
        try:
            dev = self._make_device(scene_doc)
            try:
                self.loop.submit(SwapDevice(dev), timeout_s=10.0)
            finally:
                old, self._retired = self._retired, None
                if old is not None:
                    old.stop()
            log.append((time.time(), self.loop.state.value, "emulator restarted for the "
                        "experiment's scene (planned)"), "info")
            self.wait_ready("the new emulator")
        finally:
            log.planned = None

    # -- supervision of the emulator process
    def note(self, text: str) -> None:
        """A supervision event: in the status, the fault log and on stderr."""
        ev = self.supervisor["events"]
        ev.append([time.time(), text])
        del ev[:-10]
        self.loop.fault_log.append((time.time(), self.loop.state.value, text))
        print(f"brakebench bench: {text}", file=sys.stderr, flush=True)

    def wait_released(self, timeout_s: float = 5.0) -> None:
        """The loop leaves a faulted or idle state only by request: wait until it is in one
        (a lost link latches from any other state within a cycle)."""
        t_end = time.monotonic() + timeout_s
        while self.loop.state not in (State.IDLE, State.FAULTED):
            if time.monotonic() > t_end:
                raise Refused(f"the loop is still {self.loop.state.value}")
            time.sleep(0.01)

    def loop_request(self, request: LoopRequest, timeout_s: float = 5.0) -> Any:
        """``request`` handed to the loop; its refusal as :class:`Refused`."""
        try:
            return self.loop.submit(request, timeout_s=timeout_s)
        except LoopRefused as exc:
            raise Refused(str(exc)) from None

    def close(self) -> None:
        self.closing.set()
        try:
            if self.loop.alive:
                try:
                    self.loop.submit(EStop(), timeout_s=1.0)
                except LoopRefused:
                    pass
            self.loop.stop()
        finally:
            self.log.close()
            if self.emulator is not None:
                self.emulator.stop()
            if self.keep_awake is not None:
                self.keep_awake.stop()

