"""The loop's pacing: absolute deadlines, the adaptive spin before each, skips, the idle rate.

Realtime mode: deadlines t_k = t_0 + k T; sleep until shortly before the deadline, then spin
(:class:`DeadlineWait`: the spin adapts to the measured wake-up overshoot of the sleep: its
``spin_quantile``, between ``spin_min_s`` and ``spin_s``); a cycle that finds itself past its
next deadline skips the missed ones (never bursts to catch up), and a skipped deadline counts
in the lateness figures as a cycle at least one period late. The full rate while the brakes
may be on (or a reset or a request is in progress), ``idle_rate_hz`` otherwise; an idle wait
is an event wait that a request ends at once. Lockstep mode: while an experiment runs the loop
does not wait at all (the emulator's CPU sets the pace); otherwise it is paced as realtime.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from ..loopstate import FAST_STATES, State
from .config import LoopConfig

if TYPE_CHECKING:
    import threading
    from collections import deque

    from .timingstats import TimingRings

#: sleep overshoots kept for the adaptive spin (a power of two)
_OVERSHOOT_N = 256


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


class Pacing:
    """The control loop's pacing (a part of :class:`brakebench.control.loop.ControlLoop`):
    :meth:`_pace` runs the cycles at their deadlines until the loop is asked to quit."""

    cfg: LoopConfig
    state: State
    missed: int
    period_now_s: float
    _quit: threading.Event
    _wake: threading.Event
    _waiter: DeadlineWait
    _stats: TimingRings
    _requests: deque
    _reset_pending: object

    def _pace(self) -> None:
        cfg = self.cfg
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
            if cfg.mode == "lockstep" and self.state is State.RUNNING:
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
            if now > deadline and not (cfg.mode == "lockstep" and self.state is State.RUNNING):
                # missed one or more deadlines: skip, never burst (a lockstep run has none:
                # the plant waits for the loop)
                skipped = int((now - deadline) // period) + 1
                self.missed += skipped
                self._stats.skip(skipped, period)
                deadline += skipped * period

    def _fast(self) -> bool:
        """The full rate is needed: the brakes may carry current, a reset is in progress, or a
        request waits."""
        return self.state in FAST_STATES or self._reset_pending is not None or bool(
            self._requests)
