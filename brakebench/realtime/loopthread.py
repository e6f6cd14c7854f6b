"""The control loop's real-time policy: what its thread asks of the OS, and gives back.

The loop-side half of the bench's real-time policy (the process side, the helper threads'
priority, ``gc.freeze``, the switch interval, the CPU claims and keep-awake, is in the rest of
:mod:`brakebench.realtime`). The loop (:mod:`brakebench.control.loop.core`) calls :func:`claim`
as its thread starts and :func:`release` as it ends. In realtime mode with
:attr:`LoopConfig.realtime`, the loop thread, as it starts, pins itself to
:attr:`LoopConfig.cpu`, locks the process's memory, takes a 1 ns timer slack, SCHED_FIFO at
:attr:`LoopConfig.fifo_priority` and holds ``/dev/cpu_dma_latency`` at 0 (:func:`claim`); as it
ends it lets the latency request go (:func:`release`). Its spin before each deadline is
:class:`brakebench.control.loop.pacing.DeadlineWait`'s.
"""

from __future__ import annotations

import os
import struct
from typing import Any, Protocol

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


class LoopSettings(Protocol):
    """What :func:`claim` reads of the loop's :class:`brakebench.control.loop.LoopConfig`."""

    realtime: bool
    mode: str
    fifo_priority: int
    cpu: int | None


def claim(cfg: LoopSettings) -> dict[str, Any]:
    """The policy for a loop of ``cfg``, applied to the calling thread (the loop's): what was
    asked and what it got (:attr:`ControlLoop.realtime`; keys starting ``_`` are internal)."""
    if cfg.realtime and cfg.mode == "realtime":
        return {"requested": True, **try_realtime(cfg.fifo_priority, cfg.cpu)}
    return {"requested": False, "sched_fifo": False, "cpu_dma_latency": False,
            "notes": ["not requested" if cfg.mode == "realtime"
                      else "lockstep mode: no real-time scheduling"]}


def release(info: dict[str, Any]) -> None:
    """Give back what :func:`claim` holds open (the ``/dev/cpu_dma_latency`` request)."""
    fd = info.get("_fd")
    if fd is not None:
        os.close(fd)
