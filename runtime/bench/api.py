"""What the bench process answers: one handler per request type
(:mod:`brakebench.runtime.bench.requests`), in :data:`HANDLERS`, and :func:`handle`.

Handlers run in the request threads (the owner's channel, the read channel). The documents a
command carries are parsed and checked here (the wall and shape lists, an experiment); the loop
gets its typed request (:mod:`brakebench.control.loop.requests`) and checks the limits again.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from brakebench.control.cycle import CycleConfig
from brakebench.control.experiment import (
    MAX_PRIMITIVES,
    ExperimentError,
    Fidelity,
    check_fidelity,
    parse_experiment,
    parse_shapes,
    parse_wall,
)
from brakebench.control.loop import (
    Arm,
    Disarm,
    EStop,
    LoopRequest,
    Reset,
    SetController,
    SetScene,
    SetShapes,
    SetWalls,
    Start,
    State,
    Stop,
)

from brakebench.realtime.accounting import (
    THROTTLE_WAIT_MS_PER_S,
    THROTTLE_WAIT_US_PER_WAKE,
    rt_budget,
)

from ..logwriter import log_files as _log_files
from .bench import Bench, load_design_spec
from .numerics import run_numerics
from .requests import (
    ExperimentSummary,
    LogFiles,
    Refused,
    SetSceneDocs,
    SetShapeDocs,
    SetWallDocs,
    StartExperiment,
    Status,
    Telemetry,
    Timing,
    request_name,
)

EXPERIMENT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}$")
#: steal on the loop's CPU (% over the status window) from which the status says so in words
STEAL_NOTE_PCT = 1.0


def status(self: Bench, request: Status) -> dict:
    with self.status_lock:
        return _status(self)


def _status(self: Bench) -> dict:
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
    st["cost"], throttle = _cost(self)
    st["realtime"].update(throttle)
    return st

def _cost(self: Bench) -> tuple[dict, dict]:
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

def timing(self: Bench, request: Timing) -> dict:
    t = self.loop.timing(window=request.window)
    t["realtime"] = {k: v for k, v in self.loop.realtime.items() if not k.startswith("_")}
    t["realtime"]["helper_threads"] = self.helper_rt
    t["realtime"]["cpus"] = self.cpus
    t["realtime"]["kernel_preemption"] = self.kernel_preemption
    t["realtime"]["keep_awake"] = self.keep_awake.info() if self.keep_awake else None
    t["rate_hz"] = self.rate_hz
    t["device"] = self.loop.device.info()
    t["emulator_priority"] = self.emulator_priority
    return t

def forward(self: Bench, request: LoopRequest) -> None:
    """A loop request that needs nothing of the bench: to the loop as it is."""
    self.loop_request(request)


def set_walls(self: Bench, request: SetWallDocs) -> None:
    walls = request.walls
    if not isinstance(walls, list):
        raise ExperimentError("walls", "need a list of wall objects")
    parsed = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
    if len(parsed) + len(self.loop.shapes) > MAX_PRIMITIVES:
        raise ExperimentError("walls", f"at most {MAX_PRIMITIVES} primitives per scene "
                              f"counting shapes ({len(self.loop.shapes)} shapes set)")
    if parsed and self.rig == "emulator":
        check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), parsed)
    self.loop_request(SetWalls(parsed))


def set_scene(self: Bench, request: SetSceneDocs) -> None:
    """Walls and shapes at once (the service's scene): no count check against the old."""
    walls, shapes = request.walls, request.shapes
    if not isinstance(walls, list):
        raise ExperimentError("walls", "need a list of wall objects")
    pw = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
    ps = parse_shapes(shapes, len(pw))
    if (pw or ps) and self.rig == "emulator":
        check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), pw + ps)
    self.loop_request(SetScene(pw, ps))


def set_shapes(self: Bench, request: SetShapeDocs) -> None:
    """The scene's circles, polygons and guides (the ``shapes`` list of an experiment)."""
    parsed = parse_shapes(request.shapes, len(self.loop.walls))
    if parsed and self.rig == "emulator":
        check_fidelity(Fidelity(**self.plant_numerics.get("fidelity", {})), parsed)
    self.loop_request(SetShapes(parsed))


def set_controller(self: Bench, request: SetController) -> None:
    CycleConfig(self.design, request.controller)  # validates
    self.loop_request(request)


def start_experiment(self: Bench, request: StartExperiment) -> None:
    experiment_id, doc = request.experiment_id, request.doc
    if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
        raise ExperimentError("experiment_id", "must be 1-100 characters of A-Z a-z 0-9 _ . - "
                              f"(not starting with a symbol), got {experiment_id!r}")
    exp = parse_experiment(doc)
    self.loop.check_limits(exp.walls, exp.shapes)  # the loop checks again; before a swap
    if isinstance(doc, dict) and "design" in doc:
        want = load_design_spec(doc["design"])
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
        fresh = self.fresh_scene is not None and self.fresh_scene == doc
        self.fresh_scene = None
        if not fresh or st is State.ARMED:
            if st is State.ARMED:
                self.loop_request(Disarm())
            self.swap_rig(doc)
    elif self.rig == "emulator":
        # no hand: the experiment runs on the emulator already up; it must model what the
        # experiment asks for
        want, _ = self.plant_numerics_for(doc)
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
        self.wait_ready("start_experiment")
    self.last_started = experiment_id
    numerics = run_numerics(self.plant_numerics if self.rig == "emulator" else {},
                            self.rig, doc, exp, sources=self.cfg.knob_sources)
    dinfo = self.loop.device.info()
    if "substitutes" in dinfo:  # a profile's devices: what stands in for what they lack
        numerics["substitutes"] = dinfo["substitutes"]
        numerics["devices"] = [{k: d[k] for k in ("name", "url", "unit", "cycle_functions")}
                               for d in dinfo["devices"]]
    # the log's copy of the document is made here, not in the loop thread
    self.loop_request(Start(experiment_id, exp, numerics, exp.to_dict()),
                      timeout_s=self.cfg.test_hooks.start_request_timeout_s or 5.0)


def experiment_summary(self: Bench, request: ExperimentSummary) -> dict | None:
    eid = request.experiment_id or self.last_started
    if eid is None:
        return None
    s = self.loop.summaries.get(eid)
    if s is None:
        return None
    if not self.log.wait_idle(0.0):
        return None  # files are still being written
    return s

def log_files(self: Bench, request: LogFiles) -> dict:
    experiment_id = request.experiment_id
    if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
        raise ExperimentError("experiment_id", f"invalid id {experiment_id!r}")
    d = self.data_dir / "logs" / experiment_id
    if not d.is_dir():
        raise ExperimentError("experiment_id", f"no log for {experiment_id!r}")
    return _log_files(d)


def telemetry(self: Bench, request: Telemetry) -> list:
    return self.loop.telemetry_since(int(request.since_seq))



#: request type → its handler
HANDLERS: dict[type, Callable[[Bench, Any], Any]] = {
    Status: status, Timing: timing, Telemetry: telemetry,
    ExperimentSummary: experiment_summary, LogFiles: log_files,
    Arm: forward, Disarm: forward, Reset: forward, EStop: forward, Stop: forward,
    SetController: set_controller, SetWallDocs: set_walls, SetShapeDocs: set_shapes,
    SetSceneDocs: set_scene, StartExperiment: start_experiment,
}


def handle(bench: Bench, request: object) -> Any:
    """Answer ``request`` (:class:`Refused` for a type the bench does not serve)."""
    fn = HANDLERS.get(type(request))
    if fn is None:
        served = ", ".join(sorted(request_name(t) for t in HANDLERS))
        raise Refused(f"unknown request {request_name(request)!r} (the bench serves {served})")
    return fn(bench, request)
