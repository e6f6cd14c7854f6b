"""The control loop thread: read → compute → write against absolute deadlines, and its states.

Each cycle::

    frame = device.exchange(command computed last cycle)      # one FC23 where the map allows
    checks (transport error, amplifier fault bits, stale counter, NaN)  → fault
    θ̇B = estimator(frame);  result = compute_cycle(...)         # pure, plain floats
    next command = result currents (only when armed/running; zeros otherwise)

:class:`ControlLoop` is the thread and the cycle; its parts live beside it: the pacing
(:mod:`.pacing`), the timing rings (:mod:`.timingstats`), the link and fault supervision
(:mod:`.supervision`), the requests and their dispatch (:mod:`.requests`, :mod:`.dispatch`),
the run lifecycle (:mod:`.lifecycle`), the status (:mod:`.status`) and the thread's
real-time policy (:mod:`brakebench.realtime.loopthread`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from brakebench.device.protocol import (
    RELEASE,
    BrakeCommand,
    Device,
    DeviceError,
    SensorFrame,
)
from brakebench.device.registers import FaultBits

from brakebench import jit
from brakebench.realtime import loopthread as realtime_policy

from ..cycle import (
    NO_DECISION,
    CycleConfig,
    CycleResult,
    compute_cycle,
    resolve_cycle_engine,
    sensor_finite,
)
from ..estimator import VelocityEstimator, VelocityFilter
from ..eventlog import EventLog
from ..experiment import Experiment, Wall
from ..loopstate import (
    FAST_STATES,
    STATE_CODES,
    ExperimentRun,
    LoopRefused,
    State,
    TelemetryCodec,
    account,
    apply_transition,
    fault_names,
    log_row,
)
from .config import LogSink, LoopConfig
from .dispatch import RequestHandling
from .lifecycle import RunLifecycle
from .pacing import DeadlineWait, Pacing
from .requests import Ticket
from .status import LoopStatus
from .supervision import LinkSupervision
from .timingstats import TimingRings

S = State
_F_WATCHDOG = int(FaultBits.WATCHDOG)
#: the per-cycle checks' predicates, written once (the fused lockstep cycle runs them compiled)
_acc = jit.interpreted("brakebench.control.kernels.account")
_current_disagrees = _acc.current_disagrees
_force_over = _acc.force_over
_command_ok = _acc.command_ok
#: the zero-current commands the loop sets every idle/stopping/faulted cycle (values are
#: immutable, so one instance each instead of a new dataclass per cycle)
_RELEASE_ENABLED = BrakeCommand(RELEASE, 0, enable=True)
_RELEASE_DISABLED = BrakeCommand(RELEASE, 0, enable=False)


def _failed_result(reason: str) -> CycleResult:
    """The result of a cycle whose computation raised: not ok, nothing commanded."""
    nan2 = (math.nan, math.nan)
    return CycleResult(nan2, nan2, (0.0, 0.0), 0.0, NO_DECISION, RELEASE, False, reason)


def _compute_failed(exc: Exception) -> CycleResult:
    return _failed_result(f"control computation failed: {type(exc).__name__}: {exc}")


class ControlLoop(RequestHandling, LinkSupervision, RunLifecycle, Pacing, LoopStatus):
    """The loop thread around :func:`brakebench.control.cycle.compute_cycle`."""

    def __init__(self, device: Device, cycle: CycleConfig, cfg: LoopConfig | None = None,
                 walls: Sequence[Wall] = (), sink: LogSink | None = None,
                 on_experiment_end: Callable[[dict], None] | None = None,
                 on_experiment_start: Callable[[str, Experiment, float], None] | None = None,
                 compute: Callable[..., CycleResult] | None = None):
        """``compute``: the per-cycle math, called as :func:`compute_cycle` is (config,
        walls, brake angles, brake velocities, force, shapes, sample time, memory) and
        returning a :class:`CycleResult`; another implementation of the same math plugs in
        here (None: the one :attr:`LoopConfig.cycle_engine` names)."""
        self.device = device
        self.cycle_cfg = cycle
        self.cfg = cfg or LoopConfig()
        self.sink = sink
        self.on_experiment_end = on_experiment_end
        self.on_experiment_start = on_experiment_start
        self.state = S.IDLE
        self.fault: str | None = None
        #: (wall time, state, reason), each with its severity (control/eventlog.py)
        self.fault_log = EventLog()
        self.walls: tuple[Wall, ...] = tuple(walls)
        self.shapes: tuple = ()  #: circles, polygons, guides (control/shapes.py)
        #: what a controller with a memory carried out of the last cycle (CycleResult.memory)
        self._ctl_memory: object = None
        self.realtime: dict[str, Any] = {"requested": False}
        self.run: ExperimentRun | None = None
        self.last_summary: dict | None = None
        self.summaries: dict[str, dict] = {}
        self._requests: deque[Ticket] = deque()
        self._estop_nowait: Ticket | None = None  # the last e-stop queued without waiting
        self._wake = threading.Event()  # set by request(): ends an idle wait at once
        self._pending: list[Ticket] = []
        self._quit = threading.Event()
        self._thread: threading.Thread | None = None
        self.native_id: int | None = None  #: the loop thread's kernel thread id
        self._hb = 0
        self._held = False
        self._cmd = BrakeCommand(RELEASE, 0, enable=False)
        self._last_frame: SensorFrame | None = None
        self._last_counter: int | None = None
        self._stale_run = 0
        self._fresh_cycles = 0  # consecutive cycles with a new, healthy sample
        self._link_ok = False
        self._next_reconnect = 0.0
        self._release_left = 0
        # measured-current watch: consecutive disagreeing cycles and the limits in cycles at
        # the full and the idle rate (the one in force is set with the period)
        self._cur_bad = 0
        tol = self.cfg.current_tolerance_a
        self._cur_tol = tol if tol is not None else math.inf
        self._cur_lim_full = max(3, math.ceil(self.cfg.current_mismatch_s * self.cfg.rate_hz))
        self._cur_lim_idle = max(3, math.ceil(self.cfg.current_mismatch_s
                                              * (self.cfg.idle_rate_hz or self.cfg.rate_hz)))
        self._cur_lim = self._cur_lim_idle
        self._reset_pending: Ticket | None = None
        self._reset_cycles = 0
        self._idle_reset = False  # a watchdog trip while idle is being cleared
        self.last_result: CycleResult | None = None
        #: the stiffest wall or shape taken [N/m], and whose limit it is (check_limits)
        kd = cycle.design.limits.wall_stiffness_max_n_per_m
        kc = self.cfg.wall_stiffness_max_n_per_m
        self.wall_stiffness_max_n_per_m, self._kmax_source = (
            (kc, self.cfg.wall_stiffness_source) if kc is not None and kc < kd else
            (kd, f"limits.wall_stiffness_max_n_per_m of design {cycle.design.name!r}"))
        self.check_limits(self.walls)
        fmax = self.cfg.force_max_n
        self._force_max2 = math.inf if fmax is None else fmax * fmax  #: [N²], per cycle
        #: "python" or "compiled": which code computes the cycle (LoopConfig.cycle_engine)
        self.cycle_engine = resolve_cycle_engine(self.cfg.cycle_engine, self.cfg.mode)
        self._compute = compute_cycle
        if compute is not None:
            self._compute, self.cycle_engine = compute, "plugged-in"
        elif self.cycle_engine == "compiled":
            from ..cycle import cycle_function  # imports numba: only here

            self._compute = cycle_function()  # loaded from numba's cache before the first cycle
        #: the sensor check, the velocity estimate and the cycle in one compiled call
        #: (CompiledCycle.step) while the estimator is a CompiledEstimator; None: in Python
        self._step: Callable[..., CycleResult | None] | None = None
        self._est = self._estimator(self.cfg.velocity_filter)
        # timing statistics (ring buffers, microseconds)
        self._stats = TimingRings(self.cfg.stats_window)
        self._lat_us = 0.0  #: this cycle's wake-up lateness (µs)
        self.period_now_s = 1.0 / self.cfg.rate_hz  #: the period in force (idle or full)
        self._waiter = DeadlineWait(self.cfg)  #: the full-rate wait and its adaptive spin
        self.cycles = 0
        self.overruns = 0
        self.missed = 0
        self.io_errors = 0
        self.fault_count = 0  #: faults latched since start
        self.link_error: str | None = None  #: the last failed transaction, for the status
        # replies: when the last one came, the largest gap between two in this and the last
        # second (why a watchdog trips, in the words of a refused reset)
        self._last_reply_t = 0.0
        self._gap_cur = self._gap_prev = 0.0
        self._gap_bucket_t = 0.0
        self.link_down_cycles = 0
        self._t_start: float | None = None
        self._seq = 0
        self._telemetry: deque[bytes] = deque(maxlen=5000)
        self._tcodec = TelemetryCodec()
        self._decim = max(1, int(round(self.cfg.rate_hz / self.cfg.telemetry_hz)))
        idle_hz = self.cfg.idle_rate_hz or self.cfg.rate_hz
        self._decim_idle = max(1, int(round(idle_hz / self.cfg.telemetry_hz)))

    # ------------------------------------------------------------------ public, any thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="brakebench-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Release the brakes and end the thread."""
        self._quit.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _estimator(self, vf: VelocityFilter):
        """The velocity estimator for ``vf``: compiled with the compiled cycle where it can be
        (and :attr:`_step` set to use it), else the Python one."""
        if self.cycle_engine == "compiled":
            from ..cycle import ESTIMATOR_KINDS, CompiledEstimator

            if vf.kind in ESTIMATOR_KINDS:
                self._step = self._compute.step
                return CompiledEstimator(vf, n=4)
        self._step = None
        return VelocityEstimator(vf, n=4)

    # ------------------------------------------------------------------ loop thread
    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        self.realtime = realtime_policy.claim(self.cfg)
        try:
            self._connect()
            self._pace()
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        try:
            if self._link_ok:
                self._hb = (self._hb + 1) & 0xFFFF
                self.device.write(BrakeCommand(RELEASE, self._hb, enable=False))
        except (DeviceError, OSError):
            pass
        if self.run is not None:
            self._end_experiment("stopped", "bench shut down")  # the service's word too
        try:
            self.device.close()
        except (DeviceError, OSError):
            pass
        realtime_policy.release(self.realtime)
        for r in list(self._requests) + self._pending:
            r.finish(error=LoopRefused("the control loop stopped"))

    def _go(self, event: str) -> None:
        """Change the state by ``event``: the one way it changes (the state table's
        :func:`brakebench.control.loopstate.apply_transition`; an illegal event raises)."""
        self.state = apply_transition(self.state, event, self.fault)

    # -- one cycle
    def _cycle(self, wake: float, lateness: float, prev_wake: float | None,
               period: float) -> None:
        perf = time.perf_counter
        if self._wake.is_set():  # clear() takes the event's lock: only when set
            self._wake.clear()
        while self._requests:
            self._handle(self._requests.popleft())
        # the command to send: zero unless armed/running (and never after a fault). In lockstep
        # an idle bench repeats its heartbeat: a repeated heartbeat is not a valid command, so
        # the emulated plant (and its hand script) stays frozen until the bench arms or runs.
        hold = (self.cfg.mode == "lockstep" and self.state in (S.IDLE, S.FAULTED)
                and self._reset_pending is None)
        self._held = hold
        if not hold:
            self._hb = (self._hb + 1) & 0xFFFF
        cmd = self._cmd
        reset_bit = (self._reset_pending is not None and self._reset_cycles == 0) or (
            self._idle_reset and self.cycles & 1 == 0)  # a rising edge every other cycle
        cmd = BrakeCommand(cmd.current_a, self._hb, cmd.enable, reset_bit)
        t_io0 = perf()
        frame = None
        if not self._link_ok:
            self._reconnect(wake)
        else:
            try:
                frame = self.device.exchange(cmd)
            except DeviceError as exc:  # _link_lost releases first, then closes
                self._link_lost(f"{exc.kind}: {exc}")
            except Exception as exc:  # pymodbus or decoding surprises: same treatment
                self._link_lost(f"device error: {type(exc).__name__}: {exc}")
        t_io1 = perf()
        result = None
        if frame is None and self.run is not None and self.state is S.FAULTED:
            self._end_experiment("faulted", self.run.stop_reason)  # no rows to log
        if frame is not None:
            last = self._last_reply_t
            if last:
                g = t_io1 - last
                if g > self._gap_cur:
                    self._gap_cur = g
                if t_io1 - self._gap_bucket_t > 1.0:
                    self._gap_prev, self._gap_cur, self._gap_bucket_t = self._gap_cur, 0.0, t_io1
            self._last_reply_t = t_io1
            result = self._process(frame)
        t_c1 = perf()
        st = self._stats
        W = st.n
        i = self.cycles % W
        ndl = st.ndl
        st.dlmark[i] = ndl
        # the deadline ring holds each run cycle's lateness too (the log row takes it from here)
        self._lat_us = st.dlat[ndl % W] = lateness * 1e6
        st.ndl = ndl + 1
        st.per[i] = (wake - prev_wake) * 1e6 if prev_wake is not None else 1e6 / self.cfg.rate_hz
        if frame is not None:
            st.io[i] = (t_io1 - t_io0) * 1e6
            st.cmp[i] = (t_c1 - t_io1) * 1e6
        else:  # no transaction this cycle (link down): keep it out of the percentiles
            st.io[i] = st.cmp[i] = math.nan
            self.link_down_cycles += 1
        if prev_wake is not None and wake - prev_wake > 1.5 * period and not (
                self.cfg.mode == "lockstep" and self.state is S.RUNNING):
            self.overruns += 1
        self.cycles += 1
        if frame is not None and result is not None:
            self._record(frame, result, i,
                         self._decim if period * self.cfg.rate_hz < 1.5 else self._decim_idle)

    def _process(self, frame: SensorFrame) -> CycleResult | None:
        cfg = self.cfg
        # freshness: the sample counter must move
        if self._held:  # lockstep idle: the plant is frozen on purpose; a good read is fresh
            self._stale_run = 0
            self._fresh_cycles += 1
        elif self._last_counter is not None and frame.counter == self._last_counter:
            self._stale_run += 1
            self._fresh_cycles = 0
            if self._stale_run >= cfg.stale_limit and self.state is not S.FAULTED:
                self._latch(f"stale sample counter: no new sample for {self._stale_run} cycles")
        else:
            self._stale_run = 0
            self._fresh_cycles += 1
        self._last_counter = frame.counter
        self._last_frame = frame
        # Measured against commanded current, in every state: current the bench did not ask
        # for (another Modbus master, a stuck amplifier) or a coil that does not follow. The
        # command compared is the one this reply answers (self._cmd until the next is set).
        m, c = frame.current_a, self._cmd.current_a
        if _current_disagrees(m, c, self._cur_tol):
            self._cur_bad += 1
            if self.state is not S.FAULTED:
                over = self._over_limit(m)  # above the profile's limit: nobody asked for it
                if over is not None or self._cur_bad >= self._cur_lim:
                    self._latch(over or self._current_reason(m, c))
        else:
            self._cur_bad = 0
        if self.run is not None and getattr(self.sink, "error", None) is not None:
            self._latch(self.sink.error)  # the log cannot be written: stop the run at once
        if frame.faults and self.state is not S.FAULTED:
            if frame.faults == _F_WATCHDOG and self.state is S.IDLE:
                # the link was interrupted while idle: the brakes were released and nothing
                # was commanded, so the trip is noted and cleared, like the lost link itself
                if not self._idle_reset:
                    self.fault_log.append((time.time(), self.state.value,
                                           "rig watchdog tripped while idle (link interrupted);"
                                           " cleared with a fault reset"))
                    self._idle_reset = True
                self._fresh_cycles = 0
            else:
                self._latch(f"amplifier fault bits 0x{frame.faults:x} "
                            f"({fault_names(frame.faults)})")
        elif self._idle_reset:
            self._idle_reset = False
        f0, f1 = frame.force_n
        if _force_over(f0, f1, self._force_max2) and self.state in FAST_STATES:  # brakes on
            self._latch(f"handle force {math.hypot(f0, f1):.1f} N above the profile's "
                        f"force_max_n {self.cfg.force_max_n:g} N")
        step = self._step
        result = None
        if step is not None:  # the check, the estimate and the cycle in one compiled call
            try:
                result = step(self.cycle_cfg, self.walls, self.shapes, self._est,
                              not self._stale_run, frame.theta_b_rad, frame.force_n, frame.t_s,
                              self._ctl_memory)
            except Exception as exc:  # noqa: BLE001 - a failing controller releases and faults
                result = _compute_failed(exc)
        if result is None:  # the Python path, or a frame that is not finite
            if self.state is not S.FAULTED and not sensor_finite(frame.theta_b_rad,
                                                                 frame.force_n):
                self._latch("non-finite sensor data (NaN/inf)")
                if self.run is not None:  # no row can be computed from this frame
                    self._end_experiment("faulted", self.run.stop_reason)
                return None
            est = self._est
            if self._stale_run:
                omega = est.velocity
            else:
                omega = est.update(frame.t_s, frame.theta_b_rad) or est.velocity
            try:
                result = self._compute(self.cycle_cfg, self.walls, frame.theta_b_rad, omega,
                                       frame.force_n, self.shapes, frame.t_s, self._ctl_memory)
            except Exception as exc:  # noqa: BLE001 - a failing controller releases and faults
                result = _compute_failed(exc)
        self._ctl_memory = result.memory
        self.last_result = result
        # the next command
        st = self.state
        if st in (S.ARMED, S.RUNNING):
            c = result.current_a
            m = self.cycle_cfg.current_max_a
            tau = result.decision.tau_nm
            if not result.ok:
                self._latch(result.reason)
            elif _command_ok(c, m, tau):  # within [0, the limit], finite torques
                self._cmd = BrakeCommand(c, 0, True)
            else:  # never sent: refused, never clamped (a NaN or ±inf torque would clamp to
                # the full current limit)
                self._latch(self._command_refused(c, m, tau))
        elif st is S.STOPPING:
            self._cmd = _RELEASE_ENABLED
            self._release_left -= 1
            if self._release_left <= 0:
                run = self.run
                self._go("released")
                if run is not None:
                    self._end_experiment(run.stop_status or "completed", run.stop_reason)
        elif st is S.FAULTED:
            self._cmd = _RELEASE_DISABLED
            run = self.run
            if run is not None:
                self._release_left -= 1
                if self._release_left <= 0:
                    self._end_experiment("faulted", run.stop_reason)
            req = self._reset_pending
            if req is not None:
                self._reset_cycles += 1
                if self._reset_cycles >= 3 and self._fresh_cycles >= 2 and not frame.faults:
                    self._reset_pending = None
                    self.fault = None
                    self._go("reset")
                    req.finish()
                elif self._reset_cycles > max(10, int(0.05 * cfg.rate_hz)):
                    self._reset_pending = None
                    bits = (f"0x{frame.faults:x} ({fault_names(frame.faults)})" if frame.faults
                            else "no fresh samples")
                    why = self.reset_blocker()
                    req.finish(error=LoopRefused(
                        f"reset: rig not healthy: {why}" if why
                        else f"reset: rig not healthy ({bits})"))
        else:
            self._cmd = _RELEASE_DISABLED
        # experiment progress
        run = self.run
        if run is not None and st is S.RUNNING and result.ok:
            if run.t0_s is None:
                run.t0_s = frame.t_s
            dt = frame.t_s - run.t0_s - run.t_s
            run.t_s = frame.t_s - run.t0_s
            account(run, result, frame, dt, self.walls, self.cycle_cfg.params)
            if run.t_s >= run.experiment.duration_s:
                self._go("finish")
                self._stop_experiment("completed", "duration reached")
        return result

    def _record(self, frame: SensorFrame, r: CycleResult, i: int, decim: int) -> None:
        if self.run is not None and self.sink is not None:
            st = self._stats
            self.sink.row(log_row(self.cycles, frame, STATE_CODES[self.state], self._est.velocity,
                                  r, self._cmd.current_a,
                                  (self._lat_us, st.cmp[i], st.io[i], st.per[i])))
        if self.cycles % decim == 0:
            self._seq += 1
            run = self.run
            self._telemetry.append(self._tcodec.pack(self._seq, frame, r, self._cmd.current_a,
                                                     self.state.value,
                                                     run.t_s if run is not None else None))
