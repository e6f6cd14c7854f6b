"""The emulator's scheduling: it stands in for hardware, which does not queue behind the host's
other programs, and as a test double it must never starve them.

Priorities (``--priority``):

* ``normal`` — an ordinary process;
* ``high`` — an ordinary process at nice -10: the scheduler favours it about 9:1 over a nice-0
  process when both want a CPU, and cannot be made to give it a CPU for good;
* ``fifo`` — SCHED_FIFO 40 (just below the bench's loop thread at 50) *with a CPU budget*: the
  emulator counts the CPU time it spends serving requests and, once it has used
  ``budget`` of a window of ``window_s`` (default 80 ms of every 100 ms), drops to ``high`` for
  the rest of that window. Served at the rate a control loop asks (one request a period) it
  never comes near the budget, so it answers without queueing behind other programs; a client
  that floods it gets at most 80 % of one CPU at real-time priority (the kernel keeps 5 % of
  every CPU for ordinary work in any case, and the other CPUs are untouched).

The budget costs two ``clock_gettime`` calls per request and a ``sched_setscheduler`` only at
a demotion or promotion.
"""

from __future__ import annotations

import os
import time

#: the priorities (the names of :class:`brakebench.control.model.enums.Priority`, which this
#: package, below every layer that uses it, does not import)
PRIORITIES = ("normal", "high", "fifo")
FIFO_PRIORITY = 40  #: SCHED_FIFO priority of an emulator at ``fifo``: below the loop's 50
HIGH_NICE = -10  #: the nice value of an emulator at ``high`` (and of one at ``fifo`` demoted)


def _set_nice(nice: int) -> str | None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        return str(exc)
    return None


class Scheduling:
    """Applies a priority to this process and, for ``fifo``, keeps it within its budget."""

    def __init__(self, priority: str = "normal", budget: float = 0.8, window_s: float = 0.1,
                 cpu: int | None = None):
        if priority not in PRIORITIES:
            raise ValueError(f"priority: must be one of {list(PRIORITIES)}, got {priority!r}")
        if not 0.0 < budget <= 1.0:
            raise ValueError(f"budget: must be in (0, 1], got {budget!r}")
        if not 0.001 <= window_s <= 10.0:
            raise ValueError(f"window_s: must be in [0.001, 10] s, got {window_s!r}")
        self.priority = priority
        self.cpu = cpu  #: pinned here while at SCHED_FIFO (anywhere once demoted)
        self.budget_s = budget * window_s
        self.window_s = window_s
        self.refused: str | None = None
        self.fifo = False  #: at SCHED_FIFO right now
        self.demotions = 0  #: windows in which the budget ran out
        self._window_end = 0.0
        self._used_s = 0.0
        self._all_cpus = os.sched_getaffinity(0)
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})  # ValueError/OSError: a CPU this process may not use
        if priority in ("high", "fifo"):
            self.refused = _set_nice(HIGH_NICE)
        if priority == "fifo":
            self._promote()

    def _pin(self, pinned: bool) -> None:
        if self.cpu is None:
            return
        try:
            os.sched_setaffinity(0, {self.cpu} if pinned else self._all_cpus)
        except OSError:
            pass

    def _promote(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            self.fifo = True
        except OSError as exc:
            self.refused = f"SCHED_FIFO: {exc}"
            self.priority = "high"
            return
        self._pin(True)

    def _demote(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            return
        self.fifo = False
        self.demotions += 1
        self._pin(False)  # an ordinary process may take whichever CPU is free

    def charge(self, cpu_s: float, now_s: float) -> None:
        """Account ``cpu_s`` of CPU spent on a request at monotonic time ``now_s``."""
        if self.priority != "fifo":
            return
        if now_s >= self._window_end:
            self._window_end = now_s + self.window_s
            self._used_s = 0.0
            if not self.fifo:
                self._promote()
        self._used_s += cpu_s
        if self.fifo and self._used_s > self.budget_s:
            self._demote()

    def release(self) -> None:
        """Give up real-time priority and the CPU pin for good (the emulator is shutting
        down); later charges change nothing."""
        if self.fifo:
            self._demote()
            self.demotions -= 1  # not a budget overrun
        self.priority = "normal"

    def info(self) -> dict:
        return {"priority": self.priority, "fifo_now": self.fifo, "demotions": self.demotions,
                "budget_s_per_window": self.budget_s, "window_s": self.window_s,
                "refused": self.refused}


thread_cpu_s = time.thread_time
