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


def status(bench: Bench, request: Status) -> dict:
    with bench.status_lock:
        return _status(bench)


def _status(bench: Bench) -> dict:
    st = bench.loop.status()
    st["rig"]["kind_requested"] = bench.rig
    st["rig"]["design"] = bench.design.name
    st["rig"]["emulator_mode"] = bench.mode if bench.rig in ("emulator", "fake") else None
    st["realtime"]["helper_threads"] = bench.helper_rt
    st["realtime"]["cpus"] = bench.cpus
    st["realtime"]["kernel_preemption"] = bench.kernel_preemption
    st["realtime"]["keep_awake"] = bench.keep_awake.info() if bench.keep_awake else None
    if bench.emulator is not None:
        st["rig"]["emulator_pid"] = bench.emulator.pid
        st["rig"]["emulator_alive"] = bench.emulator.proc.poll() is None
    #: why the bench interrupts the link on purpose now (e.g. an emulator restart), or None
    st["rig"]["planned_interruption"] = bench.loop.fault_log.planned
    st["supervisor"] = {**bench.supervisor, "events": list(bench.supervisor["events"])}
    st["cost"], throttle = _cost(bench)
    st["realtime"].update(throttle)
    return st


def _cost(bench: Bench) -> tuple[dict, dict]:
    """CPU of this process and the emulator's (% of one core), the loop thread's run-queue
    wait and whether it means RT throttling."""
    pids = {"bench": os.getpid()}
    if bench.emulator is not None:
        pids["emulator"] = bench.emulator.pid
    c = bench.cpu.sample(pids, bench.loop.native_id, bench.rt_cpu)
    if bench.peer is not None:
        bench.peer.mark()  # a reply timeout says what the emulator did since this poll
    wait, per_wake = c["loop_wait_ms_per_s"], c["loop_wait_us_per_wake"]
    fifo = bool(bench.loop.realtime.get("sched_fifo"))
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


def timing(bench: Bench, request: Timing) -> dict:
    t = bench.loop.timing(window=request.window)
    t["realtime"] = {k: v for k, v in bench.loop.realtime.items() if not k.startswith("_")}
    t["realtime"]["helper_threads"] = bench.helper_rt
    t["realtime"]["cpus"] = bench.cpus
    t["realtime"]["kernel_preemption"] = bench.kernel_preemption
    t["realtime"]["keep_awake"] = bench.keep_awake.info() if bench.keep_awake else None
    t["rate_hz"] = bench.rate_hz
    t["device"] = bench.loop.device.info()
    t["emulator_priority"] = bench.emulator_priority
    return t


def forward(bench: Bench, request: LoopRequest) -> None:
    """A loop request that needs nothing of the bench: to the loop as it is."""
    bench.loop_request(request)


def set_walls(bench: Bench, request: SetWallDocs) -> None:
    walls = request.walls
    if not isinstance(walls, list):
        raise ExperimentError("walls", "need a list of wall objects")
    parsed = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
    if len(parsed) + len(bench.loop.shapes) > MAX_PRIMITIVES:
        raise ExperimentError("walls", f"at most {MAX_PRIMITIVES} primitives per scene "
                              f"counting shapes ({len(bench.loop.shapes)} shapes set)")
    if parsed and bench.rig == "emulator":
        check_fidelity(Fidelity(**bench.plant_numerics.get("fidelity", {})), parsed)
    bench.loop_request(SetWalls(parsed))


def set_scene(bench: Bench, request: SetSceneDocs) -> None:
    """Walls and shapes at once (the service's scene): no count check against the old."""
    walls, shapes = request.walls, request.shapes
    if not isinstance(walls, list):
        raise ExperimentError("walls", "need a list of wall objects")
    pw = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
    ps = parse_shapes(shapes, len(pw))
    if (pw or ps) and bench.rig == "emulator":
        check_fidelity(Fidelity(**bench.plant_numerics.get("fidelity", {})), pw + ps)
    bench.loop_request(SetScene(pw, ps))


def set_shapes(bench: Bench, request: SetShapeDocs) -> None:
    """The scene's circles, polygons and guides (the ``shapes`` list of an experiment)."""
    parsed = parse_shapes(request.shapes, len(bench.loop.walls))
    if parsed and bench.rig == "emulator":
        check_fidelity(Fidelity(**bench.plant_numerics.get("fidelity", {})), parsed)
    bench.loop_request(SetShapes(parsed))


def set_controller(bench: Bench, request: SetController) -> None:
    CycleConfig(bench.design, request.controller)  # validates
    bench.loop_request(request)


def start_experiment(bench: Bench, request: StartExperiment) -> None:
    experiment_id, doc = request.experiment_id, request.doc
    if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
        raise ExperimentError("experiment_id", "must be 1-100 characters of A-Z a-z 0-9 _ . - "
                              f"(not starting with a symbol), got {experiment_id!r}")
    exp = parse_experiment(doc)
    bench.loop.check_limits(exp.walls, exp.shapes)  # the loop checks again; before a swap
    if isinstance(doc, dict) and "design" in doc:
        want = load_design_spec(doc["design"])
        if (want.l_m, want.k) != (bench.design.l_m, bench.design.k):
            raise ExperimentError("design", f"the bench runs design {bench.design.name!r}; "
                                  f"this experiment needs {want.name!r} (restart the bench "
                                  "with that design)")
    if abs(exp.control_rate_hz - bench.rate_hz) > 1e-9:
        raise ExperimentError("control_rate_hz",
                              f"the bench loop runs at {bench.rate_hz:g} Hz;"
                              f" got {exp.control_rate_hz:g}"
                              " (restart the bench with that rate)")
    if (Path(bench.data_dir) / "logs" / experiment_id).exists():
        raise ExperimentError("experiment_id", f"{experiment_id!r} already has a log")
    st = bench.loop.state
    if st not in (State.IDLE, State.ARMED):
        fault = bench.loop.fault if st is State.FAULTED else None
        raise Refused(f"start_experiment: not allowed in state {st.value}"
                      + (f" (fault: {fault}; reset it first)" if fault else ""))
    if bench.rig == "emulator" and exp.hand is not None:
        fresh = bench.fresh_scene is not None and bench.fresh_scene == doc
        bench.fresh_scene = None
        if not fresh or st is State.ARMED:
            if st is State.ARMED:
                bench.loop_request(Disarm())
            bench.swap_rig(doc)
    elif bench.rig == "emulator":
        # no hand: the experiment runs on the emulator already up; it must model what the
        # experiment asks for
        want, _ = bench.plant_numerics_for(doc)
        for key in ("plant_step_s", "integrator"):
            if getattr(exp, key) is not None and want[key] != bench.plant_numerics.get(key):
                raise ExperimentError(key, f"the emulator runs {key} = "
                                      f"{bench.plant_numerics.get(key)!r}; this experiment "
                                      f"needs {want[key]!r} (give it a hand script, or "
                                      "restart the bench with that setting)")
        check_fidelity(Fidelity(**bench.plant_numerics.get("fidelity", {})), exp.scene)
    if bench.rig != "fake":
        # every path waits for the link: a fresh emulator (the scene the bench started
        # with) or a rig that has just reconnected may not have delivered samples yet
        bench.wait_ready("start_experiment")
    bench.last_started = experiment_id
    numerics = run_numerics(bench.plant_numerics if bench.rig == "emulator" else {},
                            bench.rig, doc, exp, sources=bench.cfg.knob_sources)
    dinfo = bench.loop.device.info()
    if "substitutes" in dinfo:  # a profile's devices: what stands in for what they lack
        numerics["substitutes"] = dinfo["substitutes"]
        numerics["devices"] = [{k: d[k] for k in ("name", "url", "unit", "cycle_functions")}
                               for d in dinfo["devices"]]
    # the log's copy of the document is made here, not in the loop thread
    bench.loop_request(Start(experiment_id, exp, numerics, exp.to_dict()),
                      timeout_s=bench.cfg.test_hooks.start_request_timeout_s or 5.0)


def experiment_summary(bench: Bench, request: ExperimentSummary) -> dict | None:
    eid = request.experiment_id or bench.last_started
    if eid is None:
        return None
    s = bench.loop.summaries.get(eid)
    if s is None:
        return None
    if not bench.log.wait_idle(0.0):
        return None  # files are still being written
    return s


def log_files(bench: Bench, request: LogFiles) -> dict:
    experiment_id = request.experiment_id
    if not isinstance(experiment_id, str) or not EXPERIMENT_ID.match(experiment_id):
        raise ExperimentError("experiment_id", f"invalid id {experiment_id!r}")
    d = bench.data_dir / "logs" / experiment_id
    if not d.is_dir():
        raise ExperimentError("experiment_id", f"no log for {experiment_id!r}")
    return _log_files(d)


def telemetry(bench: Bench, request: Telemetry) -> list:
    return bench.loop.telemetry_since(int(request.since_seq))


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
