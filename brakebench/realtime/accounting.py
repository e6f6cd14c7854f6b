"""What the bench costs and whether the kernel lets it run: CPU time per process and run-queue
wait of the loop thread, from ``/proc``.

:class:`CpuMeter` turns cumulative counters into rates over the time between two samples (at
least ``min_window_s`` apart, so a status poll every 100 ms does not measure noise):

* CPU of each process, in % of one core (utime + stime of ``/proc/PID/stat``);
* the loop thread's run-queue wait (``/proc/self/task/TID/schedstat``: time runnable but not
  running, and the number of times it ran), in ms per s and µs per wake-up. Every wake-up waits
  a little (tens of µs on a VM); a SCHED_FIFO thread that waits long per wake-up waits behind
  higher real-time priorities or because the kernel's real-time budget
  (``sched_rt_runtime_us``) is spent: RT throttling, which stops real-time threads for the rest
  of each 1 s period (tens of ms at a time);
* the same run-queue wait of the emulator's serving thread (its main thread): a reply that
  came late while the emulator waited for a CPU, or while it was not runnable at all (blocked,
  or never woken), tell different stories;
* the host's steal time (``/proc/stat``), the share of time the hypervisor ran something else,
  over all CPUs and on the loop's CPU.
"""

from __future__ import annotations

import os
import time

_CLK_TCK = os.sysconf("SC_CLK_TCK")
#: a SCHED_FIFO loop thread that waited more than this per second, and more than
#: THROTTLE_WAIT_US_PER_WAKE per wake-up on average, is reported as throttled
THROTTLE_WAIT_MS_PER_S = 20.0
THROTTLE_WAIT_US_PER_WAKE = 500.0


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def thread_runqueue_wait_s(tid: int, pid: str | int = "self") -> tuple[float, int] | None:
    """(seconds thread ``tid`` of process ``pid`` has spent runnable but not running, the
    number of times it was put on a CPU)."""
    try:
        with open(f"/proc/{pid}/task/{tid}/schedstat", "rb") as f:
            fields = f.read().split()
        return int(fields[1]) * 1e-9, int(fields[2])
    except (OSError, IndexError, ValueError):
        return None


def host_steal_s() -> float | None:
    """Steal time of all CPUs, in seconds (``/proc/stat``)."""
    return cpu_steal_s(None)


def cpu_steal_s(cpu: int | None) -> float | None:
    """Steal time of one CPU (None: of all), in seconds (its ``cpuN`` line of ``/proc/stat``,
    or the ``cpu`` line): the time the hypervisor did not run the vCPU although it had work."""
    tag = b"cpu " if cpu is None else f"cpu{cpu} ".encode()
    try:
        with open("/proc/stat", "rb") as f:
            for line in f:
                if line.startswith(tag):
                    return int(line.split()[8]) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return None
    return None


def rt_budget() -> dict:
    """The kernel's real-time budget: ``sched_rt_runtime_us`` of ``sched_rt_period_us``."""
    out = {}
    for key in ("sched_rt_runtime_us", "sched_rt_period_us"):
        try:
            with open(f"/proc/sys/kernel/{key}") as f:
                out[key] = int(f.read())
        except (OSError, ValueError):
            out[key] = None
    return out


class CpuMeter:
    """Rates over the interval between samples (see the module docstring)."""

    def __init__(self, min_window_s: float = 1.0):
        self.min_window_s = min_window_s
        self._t: float | None = None
        self._prev: dict = {}
        self.last: dict = {"window_s": None, "cpu_pct": {}, "loop_wait_ms_per_s": None,
                           "loop_wait_us_per_wake": None, "emulator_wait_ms_per_s": None,
                           "emulator_wait_us_per_wake": None, "steal_pct": None,
                           "loop_cpu_steal_pct": None}

    def sample(self, pids: dict[str, int], loop_tid: int | None,
               loop_cpu: int | None = None) -> dict:
        """``pids``: {name: pid} (an ``emulator`` among them: its main thread's wait too);
        ``loop_cpu``: the CPU the loop is pinned to, whose steal is reported apart. Returns the
        latest rates (recomputed when the window is long enough, else the previous ones)."""
        now = time.monotonic()
        if self._t is not None and now - self._t < self.min_window_s:
            return self.last
        cur = {name: process_cpu_s(pid) for name, pid in pids.items()}
        w = thread_runqueue_wait_s(loop_tid) if loop_tid else None
        cur["_wait"], cur["_slices"] = (w if w is not None else (None, None))
        emu = pids.get("emulator")
        w = thread_runqueue_wait_s(emu, emu) if emu else None
        cur["_ewait"], cur["_eslices"] = (w if w is not None else (None, None))
        cur["_steal"] = host_steal_s()
        cur["_lsteal"] = cpu_steal_s(loop_cpu) if loop_cpu is not None else None
        if self._t is not None:
            dt = now - self._t
            prev = self._prev

            def rate(k: str) -> float | None:
                a, b = prev.get(k), cur.get(k)
                return None if a is None or b is None else max(0.0, (b - a) / dt)

            ncpu = os.cpu_count() or 1
            wait = rate("_wait")
            slices = rate("_slices")
            ewait = rate("_ewait")
            eslices = rate("_eslices")
            steal = rate("_steal")
            lsteal = rate("_lsteal")
            self.last = {
                "window_s": dt,
                "cpu_pct": {name: (None if rate(name) is None else 100.0 * rate(name))
                            for name in pids},
                "loop_wait_ms_per_s": None if wait is None else 1e3 * wait,
                "loop_wait_us_per_wake": (None if wait is None or not slices
                                          else 1e6 * wait / slices),
                "emulator_wait_ms_per_s": None if ewait is None else 1e3 * ewait,
                "emulator_wait_us_per_wake": (None if ewait is None or not eslices
                                              else 1e6 * ewait / eslices),
                "steal_pct": None if steal is None else 100.0 * steal / ncpu,
                "loop_cpu_steal_pct": None if lsteal is None else 100.0 * lsteal,
            }
        self._t, self._prev = now, cur
        return self.last


_POLICIES = {0: "SCHED_OTHER", 1: "SCHED_FIFO", 2: "SCHED_RR", 3: "SCHED_BATCH", 5: "SCHED_IDLE"}
_STATES = {"R": "running or runnable", "S": "sleeping", "D": "in uninterruptible sleep (I/O)",
           "T": "stopped", "t": "stopped (traced)", "Z": "a zombie", "X": "dead"}


class PeerWatch:
    """What another process (the emulator) was doing, for a fault message: its state, policy,
    CPU, kernel wait channel, and its run-queue wait and CPU since the previous :meth:`mark`.

    A reply that did not come can mean the peer waited for a CPU (run-queue wait), was blocked
    in the kernel (state D, or S with a wait channel other than its poll), or was never woken.
    """

    def __init__(self, pid: int):
        self.pid = pid
        self._mark: tuple[float, float, float] | None = None
        self.mark()

    def _read(self) -> tuple[float, float] | None:
        try:
            with open(f"/proc/{self.pid}/schedstat", "rb") as f:
                run_ns, wait_ns, _ = f.read().split()[:3]
            return int(run_ns) * 1e-9, int(wait_ns) * 1e-9
        except (OSError, ValueError):
            return None

    def _stat(self) -> list[bytes]:
        """The fields of /proc/<pid>/stat after the command name (fields[0]: the state)."""
        with open(f"/proc/{self.pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()

    def runnable(self) -> bool:
        """The peer is running or waits for a CPU (state R): it has work, it is not silent."""
        try:
            return self._stat()[0] == b"R"
        except (OSError, IndexError):
            return False

    def mark(self) -> None:
        r = self._read()
        self._mark = None if r is None else (time.monotonic(), *r)

    def describe(self) -> str:
        try:
            fields = self._stat()
            state = fields[0].decode()
            cpu = int(fields[36])
            policy = _POLICIES.get(int(fields[38]), fields[38].decode())
            prio = int(fields[37])
            with open(f"/proc/{self.pid}/wchan") as f:
                wchan = f.read().strip() or "-"
        except (OSError, IndexError, ValueError):
            return f"pid {self.pid}: gone"
        pol = f"{policy} {prio}" if policy in ("SCHED_FIFO", "SCHED_RR") else policy
        out = (f"pid {self.pid}: {_STATES.get(state, state)}, {pol} on CPU {cpu}, "
               f"wait channel {wchan}")
        now, m = self._read(), self._mark
        if now is not None and m is not None:
            dt = time.monotonic() - m[0]
            out += (f"; in the last {dt * 1e3:.0f} ms it ran {(now[0] - m[1]) * 1e3:.1f} ms and "
                    f"waited {(now[1] - m[2]) * 1e3:.1f} ms for a CPU")
        return out
