"""The control loop's configuration (:class:`LoopConfig`) and where a run's rows go
(:class:`LogSink`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from ..cycle import resolve_cycle_engine
from ..estimator import VelocityFilter
from ..model.enums import EMULATOR_MODES
from ..model.limits import IDLE_RATE_MIN_HZ, LOOP_RATE_RANGE_HZ

#: the window of the loop figures in :meth:`ControlLoop.status` (polled by the service)
STATUS_WINDOW_S = 2.0
#: how long a status read waits for the loop to latch an e-stop queued just before it
ESTOP_LATCH_WAIT_S = 0.5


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
    #: the cycle's code: python, compiled (numba, :class:`brakebench.control.cycle.CompiledCycle`)
    #: or auto (compiled in realtime mode, python in lockstep mode, whose logs stay
    #: bit-identical)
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
        lo, hi = LOOP_RATE_RANGE_HZ
        if not (math.isfinite(self.rate_hz) and lo <= self.rate_hz <= hi):
            raise ValueError(f"rate_hz: must be in [{lo:g}, {hi:g}] Hz, got {self.rate_hz!r}")
        if self.mode not in EMULATOR_MODES:
            raise ValueError(f"mode: must be realtime or lockstep, got {self.mode!r}")
        if self.idle_rate_hz is not None and not (
                math.isfinite(self.idle_rate_hz)
                and IDLE_RATE_MIN_HZ <= self.idle_rate_hz <= self.rate_hz):
            raise ValueError(f"idle_rate_hz: must be in [{IDLE_RATE_MIN_HZ:g}, rate_hz] Hz, got "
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
