"""Keep idle CPUs from halting: one SCHED_IDLE busy loop per CPU (opt-in, ``keep_awake``).

On a VM whose idle vCPU executes HLT (``cpuidle`` driver ``none``: measured on the development
machine), the host gives the physical core away while the loop sleeps or waits for a reply, and
getting it back costs time: FC23 round trips and wake-ups stretch, and the code that runs after
them finds cold caches (docs/control.md, "Compute per cycle"). The kernel's cure is the boot
option ``idle=poll``; without a reboot, a process per CPU at ``SCHED_IDLE`` that spins does the
same: it runs only when nothing else wants that CPU, and any other task - ordinary or real
time - preempts it at once, so it takes no time from anything; it keeps the vCPU running.

The price is 100 % of every CPU as seen by the host (power, and the neighbours on a shared
host), which is why it is off by default: use it on a dedicated rig computer, or to measure
what the machine could do (``brakebench timing --keep-awake``).
"""

from __future__ import annotations

import os
import subprocess
import sys

from .process import ordinary_child

_SPIN = ("import os\n"
         "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\n"
         "os.sched_setaffinity(0, {{{cpu}}})\n"
         "while True:\n"
         "    pass\n")


class KeepAwake:
    """One spinning SCHED_IDLE child per CPU this process may run on; :meth:`stop` ends them
    (they also die with their parent)."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self.cpus = sorted(os.sched_getaffinity(0))
        for cpu in self.cpus:
            self.procs.append(subprocess.Popen(
                [sys.executable, "-c", _SPIN.format(cpu=cpu)], stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                preexec_fn=ordinary_child))

    def info(self) -> dict:
        return {"cpus": self.cpus, "pids": [p.pid for p in self.procs],
                "alive": sum(p.poll() is None for p in self.procs)}

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        self.procs = []
