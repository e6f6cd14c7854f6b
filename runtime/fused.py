"""The fused lockstep engine: a whole lockstep experiment in one compiled call per block of
cycles (:mod:`brakebench.runtime.kernels.lockstep`).

It runs what :func:`brakebench.runtime.inprocess.run_point` runs -- the loop, the in-process
device and the lockstep rig -- but without a thread, a device object or a rig object per
cycle: the kernels each of them calls (the device's codec, the amplifier, the plant step with
the hand's script, the sensors, the estimator, the cycle) run in one compiled loop over
preallocated arrays. Python sees only block boundaries: progress, cancellation, the fault
reason and the log rows, handed to the same :class:`~brakebench.runtime.logwriter.LogWriter`
with the same metadata and summary.

It computes the compiled engines' run (``--plant-engine compiled --cycle-engine compiled``):
the same rows, apart from the host-timing columns (NaN here) and the loop's cycle count
before the start (three idle cycles here, as many as the host took there). It covers the
memoryless controllers on walls, circles and polygons, the ``diff`` and ``lowpass``
velocity filters, the rigid plant's implicit integrator and hand scripts without
``follow_path``, without sensor noise; :func:`unsupported` says why another scene is not
(:func:`brakebench.runtime.inprocess.run_experiment` then runs the loop instead).

    from brakebench.runtime.inprocess import build_point
    from brakebench.runtime.fused import run_fused
    result = run_fused(build_point(doc, emulator_options={"plant_engine": "compiled"},
                                   cycle_engine="compiled"))
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
from brakebench.control.controller_settings import apply_settings
from brakebench.control.cycle import (
    CONTROLLER_CODES,
    ESTIMATOR_KINDS,
    _refused,
    pack_config_array,
    pack_scene,
)
from brakebench.control.estimator import parse_velocity_filter
from brakebench.control.fme import LABELS
from brakebench.control.loop.supervision import LinkSupervision
from brakebench.control.loopstate import (
    LOG_COLUMNS,
    IllegalTransition,
    LoopRefused,
    clock_note,
    fault_names,
)
from brakebench.control.model.enums import LOCKSTEP_ENGINES
from brakebench.device.modbus import ModbusDevice
from brakebench.emulator.plant import pieces

from brakebench import jit

from .bench.numerics import run_numerics
from .exchange import InProcessResult, _direct_scales
from .logwriter import INT_COLUMNS, LogWriter

_KERNEL = "brakebench.runtime.kernels.lockstep"
#: cycles per compiled call (one second of a 1 kHz run)
BLOCK_CYCLES = 1000
#: the loop's idle cycles before a start (run_point waits for three fresh samples)
IDLE_CYCLES = 3


_warm = False


def _kernels():
    """The compiled kernel module, warmed once per process (loaded from numba's cache, or
    compiled with a notice on stderr)."""
    global _warm
    K = jit.compiled(_KERNEL)
    if not _warm:
        with jit.compile_notice("the fused lockstep cycle", (K.prelude, K.run_block), 40,
                                jit.stderr_say("lockstep")):
            K.warm_up()
        _warm = True
    return K


def check_lockstep_engine(name: str) -> str:
    """``name`` if it is a lockstep engine, else ``ValueError`` naming the choices."""
    if name not in LOCKSTEP_ENGINES:
        raise ValueError(f"lockstep_engine: must be one of {list(LOCKSTEP_ENGINES)}, "
                         f"got {name!r}")
    return name


def fallback_note(summary: dict) -> str | None:
    """One line for a run that asked for the fused engine and ran the loop: why."""
    why = (summary.get("numerics") or {}).get("lockstep_engine_fallback")
    return None if why is None else f"--lockstep-engine fused: ran the loop instead ({why})"


def _run_config(point):
    """The loop's cycle configuration and velocity filter for the point's experiment, as
    ``RunLifecycle._begin_experiment`` makes them."""
    exp = point.exp
    cfg = replace(point.cycle, controller=exp.controller,
                  params=apply_settings(point.cycle.params, exp))
    vf = point.loop_config.velocity_filter
    if exp.velocity_filter is not None:
        vf = parse_velocity_filter(exp.velocity_filter)
    return cfg, vf


def unsupported(point) -> str | None:
    """Why the fused engine cannot run ``point`` (one line), or None when it can."""
    if not jit.available():
        return "it needs numba"
    exp = point.exp
    cfg, vf = _run_config(point)
    if cfg.controller not in CONTROLLER_CODES:
        return (f"controller {cfg.controller!r} has a memory (the fused cycle runs "
                f"{sorted(CONTROLLER_CODES)})")
    if pack_scene(exp.walls, exp.shapes) is None:
        return "the scene has a guide (the fused cycle runs walls, circles and polygons)"
    if vf.kind not in ESTIMATOR_KINDS:
        return f"velocity filter {vf.kind!r} (the fused cycle runs {list(ESTIMATOR_KINDS)})"
    rig = point.rig
    plant = rig.plant
    if plant.kinematic or plant.config.integrator != "implicit":
        return "the plant is not the rigid one with the implicit integrator"
    if plant.hand is not None and pieces(plant.hand) is None:
        return "the hand script has a follow_path piece (its targets come from Python)"
    if plant.config.fidelity.sensor_noise and plant.config.force_noise_n > 0:
        return "the force sensor has noise (drawn from Python's random)"
    if rig.amp.watchdog_enabled:
        return "the lockstep watchdog is on (it keeps wall-clock time)"
    if _direct_scales(ModbusDevice("inprocess", 0, point.profile).regmap, rig) is None:
        return "the register map is not the native one the value exchange reproduces"
    return None


def _constants(K, point, cfg, dev) -> np.ndarray:
    exp, prof, lc, rig = point.exp, point.profile, point.loop_config, point.rig
    cmd_sc, in_sc = _direct_scales(dev.regmap, rig)
    D = np.zeros(K.N_D)
    D[K.D_CMD_SCALE:K.D_CMD_SCALE + 4] = cmd_sc
    D[K.D_IN_SCALE:K.D_IN_SCALE + 4] = in_sc
    D[K.D_CMAX:K.D_CMAX + 4] = prof.current_max_a
    D[K.D_CPR] = float(rig.plant.design.limits.encoder_counts_per_rev)
    D[K.D_ENC_SCALE] = dev._scale
    D[K.D_ENC_SIGN:K.D_ENC_SIGN + 4] = prof.encoder_sign
    D[K.D_ENC_OFF:K.D_ENC_OFF + 4] = prof.encoder_offset_rad
    D[K.D_FORCE_SCALE:K.D_FORCE_SCALE + 2] = prof.force_scale
    pcfg = rig.plant.config
    D[K.D_BIAS:K.D_BIAS + 2] = pcfg.force_bias_n
    D[K.D_RESOLUTION] = pcfg.force_resolution_n
    tol = lc.current_tolerance_a
    D[K.D_TOL] = tol if tol is not None else math.inf
    D[K.D_CUR_LIM] = max(3, math.ceil(lc.current_mismatch_s * lc.rate_hz))
    D[K.D_FORCE_MAX2] = math.inf if lc.force_max_n is None else lc.force_max_n ** 2
    D[K.D_DURATION] = exp.duration_s
    D[K.D_EPS_V] = cfg.params.handle_speed_eps_m_per_s
    D[K.D_EPS_F] = cfg.params.hand_force_eps_n
    period = rig.lockstep_period_us * 1e-6
    n = max(1, math.ceil(period / rig.options.step_s - 1e-9))
    D[K.D_NSUB], D[K.D_DT] = n, period / n
    D[K.D_LIM:K.D_LIM + 4] = cfg.current_max_a
    if exp.walls:
        w = exp.walls[0]
        D[K.D_WALL] = 1.0
        D[K.D_WALL_P:K.D_WALL_P + 2] = w.point_m
        D[K.D_WALL_N:K.D_WALL_N + 2] = w.normal
    D[K.D_RELEASE] = lc.release_cycles
    return D


def _reason(K, U, F, cfg, D) -> str:
    """The latch reason, in the loop's words (its own functions where it has them)."""
    code = int(U[K.U_FAULT])
    aux = int(U[K.U_AUX])
    if code == K.FAULT_CURRENT:
        m = tuple(F[K.F_M:K.F_M + 4].tolist())
        c = tuple(F[K.F_C:K.F_C + 4].tolist())
        ns = SimpleNamespace(cycle_cfg=cfg, _cur_tol=float(D[K.D_TOL]),
                             _cmd=SimpleNamespace(current_a=c),
                             _cur_bad=int(U[K.U_FAULT_CUR_BAD]))
        return (LinkSupervision._over_limit(ns, m) if aux
                else LinkSupervision._current_reason(ns, m, c))
    if code == K.FAULT_AMP:
        return f"amplifier fault bits 0x{aux:x} ({fault_names(aux)})"
    if code == K.FAULT_FORCE:
        f0, f1 = F[K.F_FORCE:K.F_FORCE + 2].tolist()
        return (f"handle force {math.hypot(f0, f1):.1f} N above the profile's force_max_n "
                f"{math.sqrt(D[K.D_FORCE_MAX2]):g} N")
    if code == K.FAULT_NONFINITE:
        return "non-finite sensor data (NaN/inf)"
    if code == K.FAULT_CYCLE:
        return _refused(cfg, aux, tuple(F[K.F_P:K.F_P + 2].tolist()),
                        tuple(F[K.F_THETA:K.F_THETA + 4].tolist()), float(F[K.F_ERR])).reason
    if code == K.FAULT_REFUSED:
        return LinkSupervision._command_refused(tuple(F[K.F_CUR:K.F_CUR + 4].tolist()),
                                                tuple(cfg.current_max_a),
                                                tuple(F[K.F_TAU:K.F_TAU + 4].tolist()))
    return "faulted"


def _arm_check(K, status: int, faults: int, cfg, F) -> None:
    """The start's arm check on the last idle cycle (``ControlLoop._healthy``): the loop's
    :class:`LoopRefused` for a frame with fault bits or a refused cycle."""
    if faults:
        raise LoopRefused(f"start: rig reports faults 0x{faults:x}")
    if status == 4:  # the loop latched it while idle: the start is an illegal transition
        raise IllegalTransition("start: not allowed in state faulted (fault: non-finite "
                                "sensor data (NaN/inf))")
    if status:
        reason = _refused(cfg, status, tuple(F[K.F_P:K.F_P + 2].tolist()),
                          tuple(F[K.F_THETA:K.F_THETA + 4].tolist()), float(F[K.F_ERR])).reason
        raise LoopRefused(f"start: {reason}")


_ERRORS = {1: "a plant step gave a value that is not finite",
           2: "a sensor value the registers cannot carry",
           3: "a value outside what the registers carry"}


def table_of(L: np.ndarray) -> pa.Table:
    """The log rows ``L`` as the table :class:`~brakebench.runtime.inprocess.MemorySink`
    makes."""
    cols = [pa.array(L[:, j].astype(np.int64) if c in INT_COLUMNS else L[:, j])
            for j, c in enumerate(LOG_COLUMNS)]
    return pa.table(cols, names=list(LOG_COLUMNS))


def run_fused(point, *, data_dir: str | Path | None = None, experiment_id: str | None = None,
              rows: bool = False, transport: str = "inprocess",
              knob_sources: dict | None = None, block_cycles: int = BLOCK_CYCLES,
              progress: Callable[[float, float], None] | None = None,
              cancel: Callable[[], bool] | None = None, numerics_extra: dict | None = None):
    """Run ``point`` (:func:`brakebench.runtime.inprocess.build_point`, built with the
    compiled plant engine) with the fused engine and return its
    :class:`~brakebench.runtime.inprocess.InProcessResult`. ``progress(t_s, duration_s)``
    after every block; ``cancel()`` True ends the run there (status ``stopped``). Raises
    ``ValueError`` with :func:`unsupported`'s reason for a point it cannot run, and
    ``RuntimeError`` where a value falls outside what it computes (run the loop instead)."""
    why = unsupported(point)
    if why is not None:
        raise ValueError(f"lockstep_engine: fused cannot run this experiment: {why}")
    K = _kernels()
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    exp, rig = point.exp, point.rig
    cfg, vf = _run_config(point)
    dev = ModbusDevice("inprocess", 0, point.profile)  # the device's constants
    from brakebench.control.loop import ControlLoop

    # the loop's one limit check of a start: the stiffness of every wall and shape
    ControlLoop(dev, point.cycle, replace(point.loop_config, cycle_engine="python")
                ).check_limits(exp.walls, exp.shapes)
    plant = rig.plant
    if plant._jit is None:
        raise ValueError("lockstep_engine: fused runs the compiled plant engine "
                         "(build the point with plant_engine 'compiled')")
    plant.load(rig.state)
    _, P, S, inp, out, pc = plant._jit
    P, S, inp, out = P.copy(), S.copy(), np.zeros_like(inp), np.zeros_like(out)
    pc = pc if pc is not None else np.empty((0, K.plant.N_PIECE))
    sv = np.zeros(K.plant.N_SENSE)
    a, c = rig.amp.state, rig.amp.inputs
    Pc = pack_config_array(cfg)
    W, Sh, E = pack_scene(exp.walls, exp.shapes, arrays=True)
    X = np.array(jit.interpreted("brakebench.control.kernels.estimator").start(
        vf.kind == "lowpass", vf.cutoff_hz))
    D = _constants(K, point, cfg, dev)
    U = np.zeros(K.N_U, dtype=np.int64)
    F = np.zeros(K.N_F)
    F[K.F_T0] = math.nan
    motion = exp.hand.motion_intervals() if exp.hand is not None else ()
    M = np.array(motion, dtype=np.float64).reshape(-1, 2)
    numerics = run_numerics(point.plant_info, "emulator", point.doc, exp, transport,
                            sources=knob_sources)
    numerics = {"velocity_filter_source": ("experiment" if exp.velocity_filter is not None
                                           else "bench"),
                **numerics, "velocity_filter": vf.spec,
                "control_rate_hz": point.loop_config.rate_hz, "cycle_engine": "compiled",
                "lockstep_engine": "fused", **(numerics_extra or {})}
    if experiment_id is None:
        experiment_id = f"{exp.name}-inprocess"
    a, st, faults = K.prelude(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X.copy(), D, U, F,
                              IDLE_CYCLES)
    _arm_check(K, st, faults, cfg, F)
    U[K.U_STATE], U[K.U_STARTED] = K.RUNNING, 1
    writer = LogWriter(data_dir) if data_dir is not None else None
    started_at = time.time()
    log_path = None
    if writer is not None:
        log_path = writer.begin(experiment_id, {
            "experiment": exp.to_dict(), "columns": list(LOG_COLUMNS),
            "rate_hz": point.loop_config.rate_hz, "mode": "lockstep",
            "clock": clock_note("lockstep"), "numerics": numerics})
    kept: list[np.ndarray] = []
    status, reason = "completed", "duration reached"
    try:
        L = np.empty((block_cycles, K.N_COLUMNS))
        while True:
            a, n = K.run_block(P, S, inp, out, pc, sv, a, c, Pc, W, Sh, E, X, D, U, F, M, L,
                               block_cycles)
            if n:
                if writer is not None:
                    writer.rows(L[:n])  # one Arrow record batch
                if rows:
                    kept.append(L[:n].copy())
            if U[K.U_ERROR]:
                raise RuntimeError(
                    f"lockstep_engine: fused: {_ERRORS.get(int(U[K.U_ERROR]), 'an error')} at "
                    f"cycle {int(U[K.U_CYCLE])}; run it with the loop (--lockstep-engine loop)")
            if U[K.U_DONE]:
                if U[K.U_DONE] == 2:
                    status, reason = "faulted", _reason(K, U, F, cfg, D)
                break
            if writer is not None and writer.error is not None:  # as the loop: the run stops
                status, reason = "faulted", writer.error
                break
            if progress is not None:
                progress(float(F[K.F_T]), exp.duration_s)
            if cancel is not None and cancel():
                status, reason = "stopped", "cancelled"
                break
    except BaseException:
        if writer is not None:
            writer.end({"id": experiment_id, "status": "faulted", "reason": "fused engine "
                        "error", "numerics": numerics})
            writer.close()
        raise
    cycles = int(U[K.U_CYCLES])
    dur = float(F[K.F_T])
    seen = int(U[K.U_SEEN])
    summary = {
        "id": experiment_id, "status": status, "reason": reason, "started_at": started_at,
        "ended_at": time.time(), "duration_s": dur, "controller": exp.controller,
        "max_gamma_deg": math.degrees(float(F[K.F_MAX_GAMMA])),
        "stuck_s": float(F[K.F_STUCK]), "stuck_moving_s": float(F[K.F_STUCK_MOVING]),
        "stop_hits": int(U[K.U_STOP_HITS]), "jammed_s": float(F[K.F_JAMMED]),
        "jammed_moving_s": float(F[K.F_JAMMED_MOVING]),
        "max_penetration_m": float(F[K.F_MAX_PEN]),
        "distance_along_wall_m": float(F[K.F_DIST]),
        "achieved_rate_hz": cycles / dur if dur > 0 else 0.0,
        "wall_time_s": time.perf_counter() - t_wall, "overruns": 0, "cycles": cycles,
        "reference_forces_used": [LABELS[j] for j in range(8) if seen >> j & 1],
        "log_path": log_path, "mode": "lockstep", "numerics": numerics,
    }
    if writer is not None:
        writer.end(summary)
        writer.wait_idle(60.0)
        writer.close()
    fault = reason if status == "faulted" else None
    figures = {"cycles": int(U[K.U_CYCLE]), "overruns": 0, "io_errors": 0,
               "link_down_cycles": 0, "faults": 1 if fault else 0, "fault": fault,
               "plant_steps": int(U[K.U_COUNTER]) * int(D[K.D_NSUB])}
    table = None
    if rows:
        table = table_of(np.concatenate(kept) if kept else np.empty((0, K.N_COLUMNS)))
    return InProcessResult(summary=summary, loop=figures, table=table,
                           log_dir=log_path, cpu_s=time.process_time() - t_cpu,
                           wall_s=time.perf_counter() - t_wall)
