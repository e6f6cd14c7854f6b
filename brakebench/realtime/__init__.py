"""The bench's real-time policy, in one place: what each brakebench process asks of the OS, and
what it measures of what it got.

* :mod:`.loopthread` — the loop thread's own claim as it starts (SCHED_FIFO 50, its CPU,
  ``mlockall``, ``/dev/cpu_dma_latency``, timer slack) and its release: the loop
  (:mod:`brakebench.control.loop`) calls :func:`~.loopthread.claim` and
  :func:`~.loopthread.release`, its one use of this package;
* :mod:`.cpus` — the loop's CPU: which bench claims which CPU (a lock file per CPU), every other
  brakebench thread kept off the claimed CPUs, the kernel's preemption model;
* :mod:`.process` — the bench process's helper threads at SCHED_FIFO 30, the interpreter's
  switch interval and ``gc.freeze``, children started as ordinary processes, the service's
  niceness, the ``BRAKEBENCH_NO_REALTIME`` off switch;
* :mod:`.scheduling` — the emulator's priority (``normal``, ``high``, ``fifo`` within a CPU
  budget);
* :mod:`.keepawake` — one SCHED_IDLE spinner per CPU so that idle vCPUs do not halt (opt-in);
* :mod:`.accounting` — CPU per process, run-queue wait of the loop and the emulator, steal,
  RT throttling.

The loop's spin before each deadline is the loop's pacing (:class:`LoopConfig` ``spin_s``,
``spin_min_s``, ``spin_quantile``); a bench on a stand-in rig sets it to 0.

This package imports nothing of brakebench's layers: the loop (``control/``), the emulator and
the bench process (``runtime/``) all use it.
"""

from __future__ import annotations
