"""The control loop thread: read → compute → write against absolute deadlines, and its states.

This is the one module of ``control/`` that touches clocks and threads. Each cycle::

    frame = device.exchange(command computed last cycle)      # one FC23 where the map allows
    checks (transport error, amplifier fault bits, stale counter, NaN)  → fault
    θ̇B = estimator(frame);  result = compute_cycle(...)         # pure, plain floats
    next command = result currents (only when armed/running; zeros otherwise)

Timing (realtime mode): absolute deadlines t_k = t_0 + k T; sleep until shortly before the
deadline, then spin (the spin adapts to the measured wake-up overshoot of the sleep: its
``spin_quantile``, between ``spin_min_s`` and ``spin_s``); a cycle that finds itself past its
next deadline skips the missed ones (never bursts to catch up). Measured per cycle: wake-up
lateness, period, compute, I/O; an *overrun* is a period above 1.5 T. A skipped deadline counts
in the lateness figures as a cycle at least one period late, so a loop that skips cycles cannot
report a healthy lateness.
Where permitted the thread asks for SCHED_FIFO, holds ``/dev/cpu_dma_latency`` at 0 and locks
the process's memory (``mlockall``); :attr:`ControlLoop.realtime` says what it got.

Rate: the full rate while the brakes may be on (armed, running, stopping, a reset in
progress); ``idle_rate_hz`` while idle or faulted, when the brakes are released and the loop
only keeps the display live and the rig's watchdog fed. An idle wait is an event wait that a
request ends at once, so arming runs at the full rate from the next cycle.
Lockstep mode (emulator advancing one period per command): while an experiment runs the loop
does not sleep at all; otherwise it is paced like realtime so an idle bench does not burn CPU.

States (:class:`State`) change only through :data:`TRANSITIONS`; ``fault``/``estop`` go to
FAULTED from anywhere, and FAULTED leaves only by ``reset`` once the rig reports healthy
(FAULT_RESET is sent for one cycle, then the fault bits must read 0 on fresh samples).
Every fault releases the brakes at once (zero currents, ENABLE off; if the link is gone the
rig's watchdog does it) and latches the reason.

Other threads talk to the loop only through :meth:`ControlLoop.request` (processed at the top
of the next cycle) and read :meth:`status`, :meth:`telemetry_since`.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from brakebench.device.protocol import (
    RELEASE,
    BrakeCommand,
    Device,
    DeviceError,
    DeviceException,
    SensorFrame,
)
from brakebench.device.registers import FaultBits, StatusBits

from ..controller_settings import apply_settings
from ..cycle import (
    NO_DECISION,
    CycleConfig,
    CycleResult,
    compute_cycle,
    resolve_cycle_engine,
    sensor_finite,
)
from ..estimator import VelocityEstimator, VelocityFilter, parse_velocity_filter
from ..eventlog import EventLog
from ..experiment import Experiment, ExperimentError, Wall, check_stiffness
from ..fme import LABELS
from ..loopstate import (  # noqa: F401 - re-exported: the loop's public vocabulary
    ANY_STATE_EVENTS,
    LOG_COLUMNS,
    MODE_CODES,
    STATE_CODES,
    TRANSITIONS,
    ExperimentRun,
    LoopRefused,
    State,
    TelemetryCodec,
    account,
    clock_note,
    fault_names,
    log_row,
    next_state,
    wall_to_dict,
)
from ..shapes import shape_doc

S = State
_F_WATCHDOG = int(FaultBits.WATCHDOG)
_ST_ESTOP_INPUT = int(StatusBits.ESTOP_INPUT)
#: states in which the brakes may carry current: the loop runs at the full rate
_FAST_STATES = frozenset((S.ARMED, S.RUNNING, S.STOPPING))
#: sleep overshoots kept for the adaptive spin (a power of two)
_OVERSHOOT_N = 256
#: the zero-current commands the loop sets every idle/stopping/faulted cycle (values are
#: immutable, so one instance each instead of a new dataclass per cycle)
_RELEASE_ENABLED = BrakeCommand(RELEASE, 0, enable=True)
_RELEASE_DISABLED = BrakeCommand(RELEASE, 0, enable=False)


#: the window of the loop figures in :meth:`ControlLoop.status` (polled by the service)
STATUS_WINDOW_S = 2.0
#: how long a status read waits for the loop to latch an e-stop queued just before it
ESTOP_LATCH_WAIT_S = 0.5


def _failed_result(reason: str) -> CycleResult:
    """The result of a cycle whose computation raised: not ok, nothing commanded."""
    nan2 = (math.nan, math.nan)
    return CycleResult(nan2, nan2, (0.0, 0.0), 0.0, NO_DECISION, RELEASE, False, reason)


def _compute_failed(exc: Exception) -> CycleResult:
    return _failed_result(f"control computation failed: {type(exc).__name__}: {exc}")


def _quantiles(a: np.ndarray) -> tuple[float, float, float]:
    """p50, p99, p99.9 (nearest rank below) by one ``np.partition``.

    Called on the request thread while the loop thread runs: ``np.percentile`` costs
    ~130 µs of fixed overhead per call plus the sort and holds the GIL throughout (a 10 000
    sample window, four arrays: ~1.5 ms per status, measured gaps of up to 4 ms in a
    competing thread); a partition of a 2 000 sample window takes ~20 µs.
    """
    n = a.size
    ks = [int(q * (n - 1)) for q in (0.5, 0.99, 0.999)]
    p = np.partition(a, ks)
    return float(p[ks[0]]), float(p[ks[1]]), float(p[ks[2]])


@dataclass(frozen=True, slots=True)
class LoopConfig:
    rate_hz: float = 1000.0
    mode: str = "realtime"  #: realtime | lockstep
    spin_s: float = 200e-6  #: longest spin (busy-wait) before each deadline
    spin_min_s: float = 30e-6  #: shortest spin; between the two it follows the sleep overshoot
    #: the quantile of the sleep's wake-up overshoot the spin covers (+10 µs); a wake-up later
    #: than that is late by its excess only. Lower spins less (bench/bench_loop.py --only spin)
    spin_quantile: float = 0.9
    #: rate while idle or faulted (brakes released); None: the full rate always
    idle_rate_hz: float | None = 50.0
    realtime: bool = True  #: ask for SCHED_FIFO and cpu_dma_latency (realtime mode only)
    fifo_priority: int = 50
    #: pin the loop thread to this CPU (realtime only; None: anywhere). The bench pins the
    #: emulator to the same CPU: a request then wakes its server without a cross-CPU wake-up
    cpu: int | None = None
    #: consecutive cycles without a new sample before "stale sample counter" (None: by mode)
    stale_limit_cycles: int | None = None
    velocity_filter: VelocityFilter = field(default_factory=VelocityFilter)
    telemetry_hz: float = 100.0
    release_cycles: int = 5  #: zero-current cycles written in STOPPING before IDLE
    #: measured current allowed to differ from the command [A]; None: not watched
    current_tolerance_a: float | None = 0.25
    #: how long a measured current may disagree with the command before it latches: longer
    #: than the coil's settling to within the tolerance (a 5 ms first-order lag settles a 2 A
    #: step to 0.25 A in ~10 ms)
    current_mismatch_s: float = 0.03
    reconnect_interval_s: float = 0.5
    stats_window: int = 1 << 17  #: cycles kept for timing percentiles
    #: the cycle's code: python, compiled (numba, :mod:`brakebench.control.jitcycle`) or auto
    #: (compiled in realtime mode, python in lockstep mode, whose logs stay bit-identical)
    cycle_engine: str = "auto"
    #: the stiffest wall or shape [N/m] the loop takes (set_walls, set_shapes, set_scene,
    #: start); None: the design's ``limits.wall_stiffness_max_n_per_m``, which a lower value
    #: here (a device profile's) replaces; ``wall_stiffness_source`` names it in a refusal
    wall_stiffness_max_n_per_m: float | None = None
    wall_stiffness_source: str = "the loop's wall_stiffness_max_n_per_m"
    #: the largest measured handle force |F| [N] the brakes may hold against (a device
    #: profile's ``force_max_n``): above it, while the brakes may be on (armed, running,
    #: stopping), the loop releases them and latches a fault. None: no limit
    force_max_n: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 10000.0):
            raise ValueError(f"rate_hz: must be in [10, 10000] Hz, got {self.rate_hz!r}")
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"mode: must be realtime or lockstep, got {self.mode!r}")
        if self.idle_rate_hz is not None and not (
                math.isfinite(self.idle_rate_hz) and 50.0 <= self.idle_rate_hz <= self.rate_hz):
            raise ValueError(f"idle_rate_hz: must be in [50, rate_hz] Hz, got "
                             f"{self.idle_rate_hz!r}")
        if self.current_tolerance_a is not None and not (
                math.isfinite(self.current_tolerance_a) and self.current_tolerance_a > 0):
            raise ValueError("current_tolerance_a: must be > 0 A, got "
                             f"{self.current_tolerance_a!r}")
        if not (math.isfinite(self.current_mismatch_s) and 0 < self.current_mismatch_s <= 1.0):
            raise ValueError(f"current_mismatch_s: must be in (0, 1] s, got "
                             f"{self.current_mismatch_s!r}")
        resolve_cycle_engine(self.cycle_engine, self.mode)  # validates
        if not 0.0 <= self.spin_min_s <= self.spin_s <= 1e-3:
            raise ValueError("spin_min_s, spin_s: need 0 <= spin_min_s <= spin_s <= 1 ms")
        if not 0.0 <= self.spin_quantile <= 1.0:
            raise ValueError(f"spin_quantile: must be in [0, 1], got {self.spin_quantile!r}")

    @property
    def stale_limit(self) -> int:
        if self.stale_limit_cycles is not None:
            return self.stale_limit_cycles
        # lockstep: every valid command advances the plant; realtime: allow 5 ms of repeats
        return 2 if self.mode == "lockstep" else max(5, int(math.ceil(0.005 * self.rate_hz)))


class LogSink(Protocol):
    """Where a running experiment's full-rate rows go (runtime.logwriter implements it)."""

    #: why the sink cannot write any more (e.g. "disk full (…)"), or None; read every cycle
    error: str | None

    def begin(self, experiment_id: str, meta: dict) -> str: ...  # returns the log path
    def row(self, values: tuple) -> None: ...
    def end(self, summary: dict) -> None: ...


_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29


def try_realtime(priority: int, cpu: int | None = None) -> dict[str, Any]:
    """Ask for SCHED_FIFO (this thread), /dev/cpu_dma_latency = 0, the process's memory locked
    (``mlockall``: no page fault lands in a cycle) and a 1 ns timer slack for this thread (a
    normal thread's sleeps otherwise end up to 50 µs late). Reports what it got."""
    info: dict[str, Any] = {"sched_fifo": False, "cpu_dma_latency": False, "mlockall": False,
                            "cpu": None, "notes": []}
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})  # pid 0: this thread only
            info["cpu"] = cpu
        except (OSError, ValueError) as exc:
            info["notes"].append(f"CPU {cpu} affinity refused: {exc}")
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            info["mlockall"] = True
        else:
            info["notes"].append(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
        libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except (OSError, AttributeError) as exc:
        info["notes"].append(f"mlockall/prctl unavailable: {exc}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        info["sched_fifo"] = True
        info["fifo_priority"] = priority
    except (OSError, AttributeError, PermissionError) as exc:
        info["notes"].append(f"SCHED_FIFO refused: {exc}")
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, struct.pack("i", 0))
        info["cpu_dma_latency"] = True
        info["_fd"] = fd  # held open for the loop's lifetime; closing it lifts the request
    except OSError as exc:
        info["notes"].append(f"/dev/cpu_dma_latency not held: {exc}")
    return info


_CLAIM_LOCK = threading.Lock()  #: serialises take-or-cancel of a request (rare, never contended)


class _Request:
    __slots__ = ("name", "args", "done", "error", "result", "deadline", "_claim")

    def __init__(self, name: str, args: tuple):
        self.name, self.args = name, args
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.result: Any = None
        self.deadline: float | None = None
        #: None: waiting; "taken": the loop is handling it; "cancelled": its waiter gave up,
        #: so the loop drops it (a start nobody waits for any more never runs)
        self._claim: str | None = None

    def claim(self, how: str) -> bool:
        """Mark the request taken (by the loop) or cancelled (by its waiter, on a timeout);
        False if the other came first."""
        with _CLAIM_LOCK:
            if self._claim is not None:
                return False
            self._claim = how
            return True

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self.done.set()


class DeadlineWait:
    """The wait for a full-rate deadline: sleep until ``spin_s`` before it, then spin to it.

    The spin follows the sleep's wake-up overshoot: every ``_OVERSHOOT_N`` sleeps it becomes
    the overshoot's ``LoopConfig.spin_quantile`` + 10 µs, within ``[spin_min_s, spin_s]``, so a
    host whose timers wake promptly costs little spin and a wake-up later than the quantile is
    late by its excess only. ``bench/bench_loop.py --only spin`` measures it alone."""

    __slots__ = ("_cfg", "_over", "_n", "spin_s")

    def __init__(self, cfg: LoopConfig):
        self._cfg = cfg
        self._over = np.zeros(_OVERSHOOT_N)  #: the last sleeps' overshoots [s]
        self._n = 0
        self.spin_s = cfg.spin_s  #: the spin in force [s]

    def __call__(self, deadline: float, perf=time.perf_counter, sleep=time.sleep) -> None:
        target = deadline - self.spin_s
        wait = target - perf()
        if wait > 0:
            sleep(wait)
            n = self._n
            self._over[n & (_OVERSHOOT_N - 1)] = perf() - target
            self._n = n = n + 1
            if n & (_OVERSHOOT_N - 1) == 0:
                self.spin_s = self.adapt(self._over)
        while perf() < deadline:
            pass

    def adapt(self, over: np.ndarray) -> float:
        """The spin for these overshoots [s]: their ``spin_quantile`` + 10 µs, within the
        limits."""
        cfg = self._cfg
        k = int(cfg.spin_quantile * (over.size - 1))
        q = float(np.partition(over, k)[k])
        return min(cfg.spin_s, max(cfg.spin_min_s, q + 10e-6))


class ControlLoop:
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
        self._requests: deque[_Request] = deque()
        self._estop_nowait: _Request | None = None  # the last e-stop queued without waiting
        self._wake = threading.Event()  # set by request(): ends an idle wait at once
        self._pending: list[_Request] = []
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
        self._reset_pending: _Request | None = None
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
            from ..jitcycle import cycle_function  # imports numba: only here

            self._compute = cycle_function()  # loaded from numba's cache before the first cycle
        #: the sensor check, the velocity estimate and the cycle in one compiled call
        #: (CompiledCycle.step) while the estimator is a CompiledEstimator; None: in Python
        self._step: Callable[..., CycleResult | None] | None = None
        self._est = self._estimator(self.cfg.velocity_filter)
        # timing statistics (ring buffers, microseconds)
        n = self.cfg.stats_window
        self._per = np.zeros(n)
        self._cmp = np.zeros(n)
        self._io = np.zeros(n)
        # lateness per deadline, skipped ones included (at least one period each)
        # (stored negative for a skipped deadline); _dlmark[i]: deadlines recorded before cycle i
        self._dlat = np.zeros(n)
        self._lat_us = 0.0  #: this cycle's wake-up lateness (µs)
        self._dlmark = np.zeros(n, dtype=np.int64)
        self._ndl = 0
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

    def request(self, name: str, *args: Any, timeout_s: float = 5.0) -> Any:
        """Ask the loop for a transition or a change; returns once the loop has handled it.

        Names: arm, disarm, start (experiment_id, Experiment), stop, reset, estop,
        set_walls (tuple of Wall), set_shapes (tuple of shapes), set_scene (walls, shapes).
        Raises :class:`LoopRefused`
        if the state does not allow it, :class:`ExperimentError` (a ``ValueError`` naming the
        field) for a wall or shape above the loop's stiffness limit (:meth:`check_limits`).
        """
        if not self.alive:
            raise LoopRefused("the control loop is not running")
        r = _Request(name, args)
        self._requests.append(r)
        self._wake.set()
        if not r.done.wait(timeout_s):
            if r.claim("cancelled"):  # not taken yet: it never will be
                raise LoopRefused(f"{name}: the loop did not answer within {timeout_s:g} s "
                                  "(not applied)")
            # the loop is handling it: what it decides stands, so wait for the answer
            # (a reset waits for the rig, bounded by the same time again)
            t_end = time.monotonic() + max(timeout_s, 5.0)
            while not r.done.wait(0.05):
                if not self.alive or (name == "reset" and time.monotonic() > t_end):
                    raise LoopRefused(f"{name}: the loop did not answer within "
                                      f"{timeout_s:g} s")
        if r.error is not None:
            raise r.error
        return r.result

    def check_limits(self, walls: Sequence = (), shapes: Sequence = (),
                     walls_path: str = "walls", shapes_path: str = "shapes") -> None:
        """Refuse (:class:`ExperimentError` naming the field and the allowed range) a wall or
        shape stiffer than the loop's limit. Every scene change and start passes here in the
        loop thread; callers may check first (any thread: it reads only the configuration)."""
        kmax, src = self.wall_stiffness_max_n_per_m, self._kmax_source
        for path, prims in ((walls_path, walls), (shapes_path, shapes)):
            for i, p in enumerate(prims):
                check_stiffness(p.stiffness_n_per_m, kmax, f"{path}[{i}].stiffness_n_per_m", src)

    def estop_nowait(self) -> None:
        """Queue an e-stop without waiting: the loop latches it at the top of its next cycle.

        Safe to call from a signal handler or any thread (a deque append is atomic), so an
        e-stop never waits behind another request that is still being served.
        """
        r = _Request("estop", ())
        self._estop_nowait = r
        self._requests.append(r)
        self._wake.set()

    def telemetry_since(self, since_seq: int) -> list[dict]:
        """The buffered telemetry frames after ``since_seq``, oldest first."""
        recs = list(self._telemetry)  # one copy under the GIL; the seqs are consecutive
        if not recs:
            return []
        codec = self._tcodec
        n = codec.seq(recs[-1]) - since_seq
        if n <= 0:
            return []
        return [codec.unpack(t) for t in recs[-n:]]  # n >= 1; past the oldest: all of them

    def timing(self, window: int | None = None) -> dict[str, Any]:
        """Lateness/period/compute/I-O percentiles (µs) over the last ``window`` cycles."""
        n = min(self.cycles, self.cfg.stats_window)
        if window is not None:
            n = min(n, window)
        out: dict[str, Any] = {"cycles": self.cycles, "overruns": self.overruns,
                               "missed_cycles": self.missed, "io_errors": self.io_errors,
                               "link_down_cycles": self.link_down_cycles,
                               "fault_count": self.fault_count}
        elapsed = (time.perf_counter() - self._t_start) if self._t_start else 0.0
        out["achieved_hz"] = self.cycles / elapsed if elapsed > 0 else 0.0
        out["missed_in_window"] = out["deadlines_in_window"] = 0
        if n < 2:
            for k in ("lateness_us", "period_us", "compute_us", "roundtrip_us"):
                out[k] = {"p50": None, "p99": None, "p999": None, "max": None}
            return out
        idx = (self.cycles - n + np.arange(n)) % self.cfg.stats_window
        W = self.cfg.stats_window
        nd = min(W, self._ndl - int(self._dlmark[(self.cycles - n) % W]))
        didx = (self._ndl - nd + np.arange(nd)) % self.cfg.stats_window
        missed_w = int(np.count_nonzero(self._dlat[didx] < 0)) if nd else 0
        out["missed_in_window"] = missed_w
        out["deadlines_in_window"] = nd
        for k, arr, ix in (("lateness_us", self._dlat, didx), ("period_us", self._per, idx),
                           ("compute_us", self._cmp, idx), ("roundtrip_us", self._io, idx)):
            a = np.abs(arr[ix]) if k == "lateness_us" else arr[ix]
            a = a[np.isfinite(a)]
            if a.size == 0:
                out[k] = {"p50": None, "p99": None, "p999": None, "max": None}
                continue
            q = _quantiles(a)
            out[k] = {"p50": q[0], "p99": q[1], "p999": q[2], "max": float(a.max())}
        per = self._per[idx][1:]
        out["achieved_hz_window"] = 1e6 / float(per.mean()) if per.size and per.mean() > 0 else 0.0
        return out

    def reset_blocker(self) -> str | None:
        """Why a fault reset would not clear now, in words (None: nothing known against it)."""
        now = time.perf_counter()
        age_ms = (now - self._last_reply_t) * 1e3 if self._last_reply_t else None
        ago = f"last reply {age_ms:.0f} ms ago" if age_ms is not None else "no reply yet"
        if not self._link_ok:
            return f"no link to the rig: {ago}" + (f" ({self.link_error})"
                                                   if self.link_error else "")
        f = self._last_frame
        if f is None:
            return "no sensor data from the rig yet"
        if f.status & _ST_ESTOP_INPUT:
            return "the rig's e-stop input is pressed"
        wd_ms = self.device.info().get("watchdog_timeout_ms")
        gap_ms = max(self._gap_prev, self._gap_cur) * 1e3
        if f.faults & _F_WATCHDOG and wd_ms and gap_ms > wd_ms:
            return (f"rig watchdog still tripping: the largest gap between replies in the last "
                    f"second was {gap_ms:.0f} ms (limit {wd_ms} ms); {ago}")
        if age_ms is not None and wd_ms and age_ms > wd_ms:
            return f"rig watchdog still tripping: {ago} (limit {wd_ms} ms)"
        return None

    def health(self, t: dict) -> tuple[str, list[str]]:
        """``ok`` | ``degraded`` | ``failing`` for the loop figures of :meth:`timing`, with the
        reasons: so that no healthy figure is shown beside a failing one."""
        reasons_fail, reasons_deg = [], []
        period_us = self.period_now_s * 1e6
        nd = t.get("deadlines_in_window") or 0
        if nd:
            pct = 100.0 * t["missed_in_window"] / nd
            if pct > 0.5:
                reasons_fail.append(f"{pct:.1f} % of deadlines skipped")
            elif t["missed_in_window"]:
                reasons_deg.append(f"{t['missed_in_window']} deadlines skipped")
        p99 = t["lateness_us"]["p99"]
        if p99 is not None:
            if p99 > period_us:
                reasons_fail.append(f"lateness p99 {p99:.0f} µs > one period")
            elif p99 > 0.25 * period_us:
                reasons_deg.append(f"lateness p99 {p99:.0f} µs")
        if not self._link_ok:
            reasons_fail.append("no link to the rig")
        if reasons_fail:
            return "failing", reasons_fail + reasons_deg
        return ("degraded" if reasons_deg else "ok"), reasons_deg

    @property
    def fresh_cycles(self) -> int:
        """Consecutive cycles with a new, healthy sample (arming needs 3)."""
        return self._fresh_cycles

    def status(self) -> dict[str, Any]:
        # a status read after an e-stop shows it: wait (briefly) for the loop to latch it
        r = self._estop_nowait
        if r is not None and not r.done.is_set() and self.alive:
            r.done.wait(ESTOP_LATCH_WAIT_S)
        # the last STATUS_WINDOW_S at the rate the loop runs now (idle or full)
        t = self.timing(window=max(2, int(STATUS_WINDOW_S / self.period_now_s)))
        f = self._last_frame
        run = self.run
        exp = None
        if run is not None:
            dur = run.experiment.duration_s
            exp = {"id": run.experiment_id, "t_s": run.t_s,
                   "progress": min(1.0, run.t_s / dur) if dur > 0 else 0.0}
        rt = {k: v for k, v in self.realtime.items() if not k.startswith("_")}
        health, reasons = self.health(t)
        return {
            "state": self.state.value,
            "fault": self.fault,
            "rig": {"link_ok": self._link_ok, "last_link_error": self.link_error,
                    **self.device.info(),
                    "status_bits": f.status if f else None, "fault_bits": f.faults if f else None,
                    "sample_counter": f.counter if f else None, "t_s": f.t_s if f else None},
            "loop": {"achieved_hz": t.get("achieved_hz_window", t["achieved_hz"]),
                     "lateness_us": {k: t["lateness_us"][k] for k in ("p50", "p99", "p999")},
                     "overruns": self.overruns, "cycles": self.cycles,
                     "missed_cycles": self.missed, "rate_hz": self.cfg.rate_hz,
                     "rate_hz_now": 1.0 / self.period_now_s,
                     "idle_rate_hz": self.cfg.idle_rate_hz,
                     "missed_in_window": t["missed_in_window"],
                     "spin_us": self._waiter.spin_s * 1e6,
                     "health": health, "health_reasons": reasons,
                     "mode": self.cfg.mode, "controller": self.cycle_cfg.controller,
                     "cycle_engine": self.cycle_engine},
            "reset_blocker": self.reset_blocker() if self.state is S.FAULTED else None,
            "experiment": exp,
            "walls": [wall_to_dict(w) for w in self.walls],
            "shapes": [shape_doc(s) for s in self.shapes],
            "realtime": rt,
            "faults": self.fault_log.recent(10),  # the kept faults and the last ten events
        }

    def _estimator(self, vf: VelocityFilter):
        """The velocity estimator for ``vf``: compiled with the compiled cycle where it can be
        (and :attr:`_step` set to use it), else the Python one."""
        if self.cycle_engine == "compiled":
            from ..jitcycle import ESTIMATOR_KINDS, CompiledEstimator

            if vf.kind in ESTIMATOR_KINDS:
                self._step = self._compute.step
                return CompiledEstimator(vf, n=4)
        self._step = None
        return VelocityEstimator(vf, n=4)

    # ------------------------------------------------------------------ loop thread
    def _run(self) -> None:
        cfg = self.cfg
        self.native_id = threading.get_native_id()
        if cfg.realtime and cfg.mode == "realtime":
            self.realtime = {"requested": True, **try_realtime(cfg.fifo_priority, cfg.cpu)}
        else:
            self.realtime = {"requested": False, "sched_fifo": False, "cpu_dma_latency": False,
                             "notes": ["not requested" if cfg.mode == "realtime"
                                       else "lockstep mode: no real-time scheduling"]}
        try:
            self._connect()
            full = 1.0 / cfg.rate_hz
            idle = 1.0 / cfg.idle_rate_hz if cfg.idle_rate_hz else full
            perf = time.perf_counter
            wake_evt = self._wake
            wait_full = self._waiter
            period = full if self._fast() else idle
            deadline = perf()
            self._t_start = deadline
            prev_wake = None
            while not self._quit.is_set():
                if cfg.mode == "lockstep" and self.state is S.RUNNING:
                    deadline = perf()  # free run: the emulator's CPU sets the pace
                elif period == full:
                    wait_full(deadline)
                else:  # idle: no spin; a request ends the wait and is served at once
                    wait = deadline - perf()
                    if wait > 0 and wake_evt.wait(wait):
                        deadline = perf()
                wake = perf()
                try:
                    self._cycle(wake, wake - deadline, prev_wake, period)
                except Exception as exc:  # noqa: BLE001 - never die with the brakes commanded
                    self._latch(f"internal error in the control cycle: "
                                f"{type(exc).__name__}: {exc}")
                if prev_wake is None:
                    # the first cycle warms up (the first transaction, first calls into the
                    # compiled cycle): the deadlines count from its end, not as a skip
                    deadline = perf()
                prev_wake = wake
                if self._fast():
                    period, self._cur_lim = full, self._cur_lim_full
                else:
                    period, self._cur_lim = idle, self._cur_lim_idle
                self.period_now_s = period
                deadline += period
                now = perf()
                if now > deadline and not (cfg.mode == "lockstep" and self.state is S.RUNNING):
                    # missed one or more deadlines: skip, never burst (a lockstep run has none:
                    # the plant waits for the loop)
                    skipped = int((now - deadline) // period) + 1
                    self.missed += skipped
                    self._skip(skipped, period)
                    deadline += skipped * period
        finally:
            self._shutdown()

    def _fast(self) -> bool:
        """The full rate is needed: the brakes may carry current, a reset is in progress, or a
        request waits."""
        return self.state in _FAST_STATES or self._reset_pending is not None or bool(
            self._requests)

    def _skip(self, skipped: int, period: float) -> None:
        """Record skipped deadlines: the j-th of k is (k - j) periods late (stored negative)."""
        W = self.cfg.stats_window
        k = min(skipped, W)
        vals = -period * 1e6 * np.arange(k, 0, -1, dtype=float)
        j = self._ndl % W
        first = min(k, W - j)
        self._dlat[j:j + first] = vals[:first]
        self._dlat[:k - first] = vals[first:]
        self._ndl += k

    def _connect(self) -> None:
        try:
            self.device.connect()
            self._link_ok = True
        except Exception as exc:  # noqa: BLE001 - any failure to connect is a latched fault
            self._link_ok = False
            self._latch(f"cannot connect to the rig: {exc}")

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
        fd = self.realtime.get("_fd")
        if fd is not None:
            os.close(fd)
        for r in list(self._requests) + self._pending:
            r.finish(error=LoopRefused("the control loop stopped"))

    # -- state changes
    def _link_lost(self, reason: str) -> None:
        """A failed transaction (an exception, a timeout, a value that does not decode, on any
        unit). Where the brakes may carry current, zero currents and ENABLE off go out at
        once through whatever of the link still works (:meth:`_release_now`), before anything
        is closed; then the link is closed (reconnect outside the hot path, arming needs
        fresh samples again) and the fault latched. While idle the brakes are already released
        and nothing is commanded, so the loss is only noted."""
        self.io_errors += 1
        self._fresh_cycles = 0
        self.link_error = reason
        why = self._release_now() if self.state in _FAST_STATES else None
        try:
            self.device.close()
        except (DeviceError, OSError):
            pass
        self._link_ok = False
        if self.state is S.IDLE:
            self.fault_log.append((time.time(), self.state.value,
                                   f"link lost while idle: {reason}"))
            return
        self._latch(reason)
        if why is not None:
            self.fault_log.append((time.time(), self.state.value,
                                   f"{why}; the rig's watchdog releases the brakes"))

    def _release_now(self) -> str | None:
        """Zero currents and ENABLE off, written now through whatever of the link still works
        (the device's ``release`` where it has one: every amplifier it can reach, a unit that
        refuses or a connection that failed not stopping the others). None: written; else
        why not."""
        self._hb = (self._hb + 1) & 0xFFFF
        cmd = BrakeCommand(RELEASE, self._hb, enable=False)
        release = getattr(self.device, "release", None)
        try:
            if release is not None:
                return release(cmd)
            self.device.write(cmd)
        except Exception as exc:  # noqa: BLE001 - the link may have just died; the fault stands
            return f"release not written: {type(exc).__name__}: {exc}"
        return None

    def _latch(self, reason: str) -> None:
        """Release the brakes and latch FAULTED (the only way into it)."""
        self._cmd = BrakeCommand(RELEASE, self._cmd.heartbeat, enable=False)
        if self._link_ok:  # release now, not next cycle (the watchdog covers a dead link)
            why = self._release_now()
            if why is not None:
                self.fault_log.append((time.time(), self.state.value, why))
        if self.state is not S.FAULTED:
            self.fault_log.append((time.time(), self.state.value, reason), "fault")
            self.fault = reason
            self.fault_count += 1
        self.state = S.FAULTED
        run = self.run
        if run is not None and run.stop_status != "faulted":
            if self._link_ok and getattr(self.sink, "error", None) is None:
                # the log goes on for the release cycles, so it shows the brakes let go
                run.stop_status, run.stop_reason = "faulted", reason
                self._release_left = self.cfg.release_cycles
            else:
                self._end_experiment("faulted", reason)
        if self._reset_pending is not None:
            self._reset_pending.finish(error=LoopRefused(f"reset: rig not healthy ({reason})"))
            self._reset_pending = None

    def _go(self, event: str) -> None:
        nxt = next_state(self.state, event)
        if nxt is None:
            raise LoopRefused(f"{event}: not allowed in state {self.state.value}"
                              + (f" (fault: {self.fault})" if self.fault else ""))
        self.state = nxt

    def _healthy(self, require_zero: bool = True) -> str | None:
        """Why the rig is not fit to arm, or None."""
        f = self._last_frame
        if not self._link_ok or f is None:
            return "no link to the rig"
        if self._fresh_cycles < 3:
            return "no fresh sensor data"
        if f.faults:
            return f"rig reports faults 0x{f.faults:x}"
        if self.last_result is not None and not self.last_result.ok:
            return self.last_result.reason
        if require_zero and any(c != 0.0 for c in self._cmd.current_a):
            return "brake commands are not zero"
        return None

    def _handle(self, r: _Request) -> None:
        if not r.claim("taken"):
            return  # its waiter gave up (LoopRefused "not applied"): drop it
        name = r.name
        try:
            if name == "estop":
                self._latch("e-stop requested")
                r.finish()
            elif name == "set_walls":
                self.check_limits(r.args[0])
                self.walls = tuple(r.args[0])
                r.finish()
            elif name == "set_scene":
                self.check_limits(r.args[0], r.args[1])
                self.walls, self.shapes = tuple(r.args[0]), tuple(r.args[1])
                r.finish()
            elif name == "set_shapes":
                self.check_limits((), r.args[0])
                self.shapes = tuple(r.args[0])
                r.finish()
            elif name == "reset":
                if self.state is not S.FAULTED:
                    raise LoopRefused(f"reset: nothing to reset in state {self.state.value}")
                if not self._link_ok:
                    raise LoopRefused(f"reset: {self.reset_blocker()}")
                if self.run is not None:
                    self._end_experiment("faulted", self.run.stop_reason)
                self._reset_pending = r
                self._reset_cycles = 0
                return  # finished a few cycles later, once the rig reads healthy
            elif name in ("arm", "start"):
                if self.state is S.IDLE or (name == "start" and self.state is S.ARMED):
                    why = self._healthy(require_zero=self.state is S.IDLE)
                    if why is not None:
                        raise LoopRefused(f"{name}: {why}")
                if name == "start":
                    exp_id, exp, *rest = r.args
                    self.check_limits(exp.walls, exp.shapes)
                    self._go("start")
                    self._begin_experiment(exp_id, exp, *rest)
                else:
                    self._go("arm")
                self._est.reset()
                r.finish()
            elif name == "disarm":
                self._go("disarm")
                if self.state is S.STOPPING:
                    self._stop_experiment("stopped", "disarmed")
                r.finish()
            elif name == "stop":
                if self.state is not S.RUNNING:
                    raise LoopRefused(f"stop: no experiment running (state {self.state.value})")
                self._go("stop")
                self._stop_experiment("stopped", "stopped by request")
                r.finish()
            elif name == "swap_device":
                if self.state not in (S.IDLE, S.FAULTED):
                    raise LoopRefused(f"swap_device: not allowed in state {self.state.value}")
                try:
                    self.device.close()
                except (DeviceError, OSError):
                    pass
                self.device = r.args[0]
                self._link_ok = False
                self._next_reconnect = 0.0
                self._last_counter = None
                self._fresh_cycles = 0
                self._stale_run = 0
                self._est.reset()
                r.finish()
            elif name == "controller":
                self.cycle_cfg = replace(self.cycle_cfg, controller=r.args[0])
                self._ctl_memory = None
                r.finish()
            else:
                raise LoopRefused(f"unknown request {name!r}")
        except (LoopRefused, ExperimentError) as exc:  # a state or a limit: said as it is
            r.finish(error=exc)
        except Exception as exc:  # a bug must not kill the loop: refuse and keep going
            r.finish(error=LoopRefused(f"{name}: {type(exc).__name__}: {exc}"))

    # -- experiments
    def _run_cycle_engine(self) -> str:
        """Which code computes the cycles of the experiment being started (its scene and
        controller at the start): the loop's engine, except that the compiled cycle hands a
        controller with a memory or a scene with a guide to the Python one
        (:class:`brakebench.control.jitcycle.CompiledCycle`)."""
        covers = getattr(self._compute, "covers", None)
        if self.cycle_engine == "compiled" and covers is not None \
                and not covers(self.cycle_cfg, self.walls, self.shapes):
            return "python"
        return self.cycle_engine

    def _begin_experiment(self, exp_id: str, exp: Experiment, numerics: dict | None = None,
                          exp_doc: dict | None = None) -> None:
        """``numerics``: what the bench resolved for this run (plant step, integrator, fidelity
        and their sources), recorded in the metadata and the summary. ``exp_doc``:
        ``exp.to_dict()`` made by the caller (a recording of 10**6 samples takes a while: not
        in the loop thread)."""
        self.walls = tuple(exp.walls)
        self.shapes = tuple(exp.shapes)
        self.cycle_cfg = replace(self.cycle_cfg, controller=exp.controller,
                                 params=apply_settings(self.cycle_cfg.params, exp))
        self._ctl_memory = None
        vf = self.cfg.velocity_filter
        if exp.velocity_filter is not None:
            vf = parse_velocity_filter(exp.velocity_filter)
        if vf != self._est.cfg:  # the start resets the estimator anyway: a new one is the same
            self._est = self._estimator(vf)
        # the loop says which code computes the cycles, whatever the caller claims
        numerics = {"velocity_filter_source": ("experiment" if exp.velocity_filter is not None
                                               else "bench"),
                    **(numerics or {}), "velocity_filter": vf.spec,
                    "control_rate_hz": self.cfg.rate_hz,
                    "cycle_engine": self._run_cycle_engine()}
        run = ExperimentRun(exp_id, exp, overruns0=self.overruns, cycles0=self.cycles)
        run.numerics = numerics
        if self.sink is not None:
            run.log_path = self.sink.begin(exp_id, {"experiment": (
                                                        exp_doc if exp_doc is not None
                                                        else exp.to_dict()),
                                                    "columns": list(LOG_COLUMNS),
                                                    "rate_hz": self.cfg.rate_hz,
                                                    "mode": self.cfg.mode,
                                                    "clock": clock_note(self.cfg.mode),
                                                    "numerics": numerics})
        self.run = run
        if self.on_experiment_start is not None:
            f = self._last_frame
            self.on_experiment_start(exp_id, exp, f.t_s if f else 0.0)

    def _stop_experiment(self, status: str, reason: str) -> None:
        if self.run is not None:
            self.run.stop_status, self.run.stop_reason = status, reason
        self._release_left = self.cfg.release_cycles
        self._cmd = BrakeCommand(RELEASE, self._cmd.heartbeat, enable=True)

    def _end_experiment(self, status: str, reason: str) -> None:
        run = self.run
        if run is None:
            return
        self.run = None
        cycles = run.cycles
        dur = run.t_s
        wall_s = time.time() - run.started_at
        summary = {
            "id": run.experiment_id,
            "status": status,
            "reason": reason,
            "started_at": run.started_at,
            "ended_at": time.time(),
            "duration_s": dur,
            "controller": run.experiment.controller,
            "max_gamma_deg": math.degrees(run.max_gamma_rad),
            "stuck_s": run.stuck_s,
            "stuck_moving_s": run.stuck_moving_s,
            "stop_hits": run.stop_hits,
            "jammed_s": run.jammed_s,
            "jammed_moving_s": run.jammed_moving_s,
            "max_penetration_m": run.max_penetration_m,
            "distance_along_wall_m": run.distance_along_wall_m,
            "achieved_rate_hz": cycles / dur if dur > 0 else 0.0,  # control cycles / plant s
            "wall_time_s": wall_s,
            "overruns": self.overruns - run.overruns0,
            "cycles": cycles,
            "reference_forces_used": [LABELS[j] for j in range(8) if run.seen_bits >> j & 1],
            "log_path": run.log_path,
            "mode": self.cfg.mode,
            "numerics": run.numerics,
        }
        self.last_summary = summary
        self.summaries[run.experiment_id] = summary
        if self.sink is not None:
            try:
                self.sink.end(summary)
            except Exception as exc:  # the log must not take the loop down
                summary["log_error"] = f"{type(exc).__name__}: {exc}"
        if self.on_experiment_end is not None:
            self.on_experiment_end(summary)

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
            if wake >= self._next_reconnect:
                self._next_reconnect = wake + self.cfg.reconnect_interval_s
                try:
                    self.device.connect()
                    self._link_ok = True
                except DeviceException as exc:
                    # the rig answered and refused (another master holds it, a wrong key): in
                    # every state a fault, with the brakes released as far as the bench can
                    self._latch(f"reconnect refused by the rig: {exc}")
                except Exception as exc:  # noqa: BLE001 - keep trying, slowly
                    self.fault_log.append((time.time(), self.state.value, f"reconnect: {exc}"))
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
        W = self.cfg.stats_window
        i = self.cycles % W
        self._dlmark[i] = self._ndl
        # the deadline ring holds each run cycle's lateness too (the log row takes it from here)
        self._lat_us = self._dlat[self._ndl % W] = lateness * 1e6
        self._ndl += 1
        self._per[i] = (wake - prev_wake) * 1e6 if prev_wake is not None else 1e6 / self.cfg.rate_hz
        if frame is not None:
            self._io[i] = (t_io1 - t_io0) * 1e6
            self._cmp[i] = (t_c1 - t_io1) * 1e6
        else:  # no transaction this cycle (link down): keep it out of the percentiles
            self._io[i] = self._cmp[i] = math.nan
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
        m, c, tol = frame.current_a, self._cmd.current_a, self._cur_tol
        if (abs(m[0] - c[0]) > tol or abs(m[1] - c[1]) > tol or abs(m[2] - c[2]) > tol
                or abs(m[3] - c[3]) > tol):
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
        if f0 * f0 + f1 * f1 > self._force_max2 and self.state in _FAST_STATES:  # brakes on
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
            c0, c1, c2, c3 = c = result.current_a
            m = self.cycle_cfg.current_max_a
            t0, t1, t2, t3 = tau = result.decision.tau_nm
            if not result.ok:
                self._latch(result.reason)
            elif (0.0 <= c0 <= m[0] and 0.0 <= c1 <= m[1] and 0.0 <= c2 <= m[2]
                    and 0.0 <= c3 <= m[3]  # NaN, ±inf and any current past the limit fail
                    and t0 * 0.0 + t1 * 0.0 + t2 * 0.0 + t3 * 0.0 == 0.0):  # finite torques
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
                    self.state = S.IDLE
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

    def _over_limit(self, m: tuple) -> str | None:
        """The latch reason when a measured current is above the profile's current limit (by
        more than the tolerance) on two cycles in a row, else None."""
        lim, tol = self.cycle_cfg.current_max_a, self._cur_tol
        for j in range(4):
            if m[j] > lim[j] + tol and self._cur_bad >= 2:
                return (f"current {m[j]:.2f} A on brake {j + 1} above the profile's limit "
                        f"{lim[j]:.3g} A while commanding {self._cmd.current_a[j]:.3g}")
        return None

    @staticmethod
    def _command_refused(c: tuple, m: tuple, tau: tuple) -> str:
        """The latch reason for a computed current command that is not finite or not within
        [0, the profile's limit], or whose torque is not finite (the first such brake)."""
        for j in range(4):
            if not math.isfinite(c[j]):
                return f"non-finite current command on brake {j + 1}: {c[j]!r} (refused)"
            if not 0.0 <= c[j] <= m[j]:
                return (f"current command {c[j]:.6g} A on brake {j + 1} outside [0, "
                        f"{m[j]:.6g}] A, the profile's limit (refused)")
            if not math.isfinite(tau[j]):
                return (f"non-finite torque command on brake {j + 1}: {tau[j]!r} "
                        "(refused, not clamped to the current limit)")
        return f"current command {c!r} refused"

    def _current_reason(self, m: tuple, c: tuple) -> str:
        """The latch reason for the brake whose measured current disagrees most."""
        j = max(range(4), key=lambda k: abs(m[k] - c[k]))
        return (f"current {m[j]:.2f} A on brake {j + 1} while commanding {c[j]:.3g}"
                f" (for {self._cur_bad} cycles, tolerance {self._cur_tol:g} A)")

    def _record(self, frame: SensorFrame, r: CycleResult, i: int, decim: int) -> None:
        if self.run is not None and self.sink is not None:
            self.sink.row(log_row(self.cycles, frame, STATE_CODES[self.state], self._est.velocity,
                                  r, self._cmd.current_a,
                                  (self._lat_us, self._cmp[i], self._io[i], self._per[i])))
        if self.cycles % decim == 0:
            self._seq += 1
            run = self.run
            self._telemetry.append(self._tcodec.pack(self._seq, frame, r, self._cmd.current_a,
                                                     self.state.value,
                                                     run.t_s if run is not None else None))
