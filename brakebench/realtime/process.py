"""What a brakebench process asks of the OS besides its loop thread: its other threads'
priority, the interpreter's switch interval and collector, and its children's start.

* *Helper threads.* The bench process's request and log-writer threads share the GIL with the
  loop thread: at SCHED_FIFO :data:`HELPER_FIFO_PRIORITY` (:func:`helper_threads_realtime`)
  they run whenever they are runnable, so the GIL comes back within the switch interval.
* *The interpreter.* :func:`short_switch_interval` lowers ``sys.setswitchinterval`` so the loop
  thread gets the GIL back within :data:`SWITCH_INTERVAL_S` when another thread is busy;
  :func:`freeze_heap` moves everything allocated so far out of the collector's view.
* *Children.* :func:`ordinary_child` (a ``preexec_fn``) makes a child die with its parent and
  start as an ordinary process whatever its parent's threads run at; :func:`make_ordinary`
  does that to a running child (an emulator being stopped).
* *The service* (:func:`service_nice`) runs at nice :data:`SERVICE_NICE` once its bench is up.
* *Off switch.* :data:`NO_REALTIME_ENV` set (to anything but ``""`` or ``"0"``): no bench of
  this process tree takes real-time priority (the test suite sets it, so it can run beside a
  bench that does): :func:`realtime_refused`.
"""

from __future__ import annotations

import ctypes
import gc
import os
import signal
import sys

#: SCHED_FIFO priority of the bench process's other threads (request, log writer): below the
#: emulator (:data:`brakebench.realtime.scheduling.FIFO_PRIORITY`, 40) and the loop (50), above
#: every ordinary process
HELPER_FIFO_PRIORITY = 30
#: the interpreter's switch interval in a bench process (the GIL back to the loop within it)
SWITCH_INTERVAL_S = 0.0005
#: the environment variable that turns real-time priority off for a process tree
NO_REALTIME_ENV = "BRAKEBENCH_NO_REALTIME"

#: niceness of the service process once it has spawned its bench (env
#: ``BRAKEBENCH_SERVICE_NICE``): the web service is not time-critical, the bench is
SERVICE_NICE = 10
SERVICE_NICE_ENV = "BRAKEBENCH_SERVICE_NICE"

PR_SET_PDEATHSIG = 1


def realtime_refused() -> bool:
    """True when :data:`NO_REALTIME_ENV` says no bench of this process tree takes real-time
    priority."""
    return os.environ.get(NO_REALTIME_ENV, "") not in ("", "0")


def helper_threads_realtime() -> dict:
    """Put this thread (and the threads it starts from now on) at SCHED_FIFO 30.

    The loop thread shares the GIL with the request and log-writer threads. If one of those
    holds the GIL and is preempted by an ordinary process on a busy CPU, the loop thread waits
    for the GIL until that thread runs again - an unbounded priority inversion (seen as 50 ms+
    stalls and comms-watchdog faults while the service was under load). At SCHED_FIFO they run
    whenever they are runnable, so the GIL comes back within the switch interval.
    Children started later are reset to SCHED_OTHER (:func:`ordinary_child`).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HELPER_FIFO_PRIORITY))
    except (OSError, AttributeError) as exc:
        return {"sched_fifo": False, "note": f"helper threads at SCHED_OTHER: {exc}"}
    return {"sched_fifo": True, "fifo_priority": HELPER_FIFO_PRIORITY}


def short_switch_interval() -> None:
    """The loop thread gets the GIL back within :data:`SWITCH_INTERVAL_S`."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def freeze_heap() -> None:
    """Everything allocated so far (modules, numpy, pyarrow, pymodbus) lives as long as the
    process: move it out of the collector's view, so a full collection scans only what was
    allocated since, and does not pause the loop thread for milliseconds."""
    gc.collect()
    gc.freeze()


def service_nice() -> None:
    """The calling process at :data:`SERVICE_NICE` (or ``BRAKEBENCH_SERVICE_NICE``) from now
    on; its children started earlier keep their own priority."""
    try:
        os.nice(int(os.environ.get(SERVICE_NICE_ENV, SERVICE_NICE)))
    except (OSError, ValueError):
        pass


def ordinary_child() -> None:
    """A ``preexec_fn`` (runs in the child between fork and exec): the child dies with its
    parent (``PR_SET_PDEATHSIG``), and starts as an ordinary process, whatever the thread that
    started it ran at (the bench's threads may run at SCHED_FIFO)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


def die_with_parent(parent_pid: int) -> None:
    """A process pool's ``initializer`` (runs in each worker): the worker ends with the
    process that started it, ``parent_pid``, however that one ends — SIGTERM or SIGKILL
    included, where the pool's own shutdown never runs (``PR_SET_PDEATHSIG``; a parent already
    gone before the call is caught by its pid)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def make_ordinary(pid: int) -> None:
    """Process ``pid`` at SCHED_OTHER, on any CPU this process may use, from now on (an
    emulator whose shutdown must not run at real-time priority on the loop's CPU)."""
    try:
        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(pid, os.sched_getaffinity(0))
    except OSError:
        pass
