"""The loop's CPU: which bench claims which CPU, keeping everything else off it, and the kernel's
preemption model that decides how long a woken real-time thread can wait.

*The claim.* Each realtime bench takes one CPU for its loop thread and its emulator: an
``flock`` on ``brakebench-rt-cpu<N>.lock`` in the temp directory, held while the process lives
(released however it ends).

*Keeping off.* On a kernel without full preemption (``Dynamic Preempt: none`` or ``voluntary``,
the default of many server and VM kernels), a SCHED_FIFO thread that wakes while an ordinary
process is inside a system call or a page fault on the same CPU waits until that process leaves
the kernel: priority does not shorten it. So every brakebench process that is not a loop (the
bench process's other threads, the service, the CLI, the test suite, and what they start) calls
:func:`keep_off_rt_cpus` and runs on the CPUs no bench has claimed (docs/control.md, "The
real-time core"). Other programs on the machine are left alone: to keep them off too, boot with
``isolcpus=`` or use a cpuset.
"""

from __future__ import annotations

import fcntl
import gzip
import os
import re
import tempfile
from pathlib import Path

_claimed: list = []  # lock files held for the process's lifetime
#: the CPUs this process may use: those it started with (before :func:`keep_off_rt_cpus`
#: moved it), or those its starter had (:func:`set_home_cpus`)
_home: set[int] = set(os.sched_getaffinity(0))


def home_cpus() -> set[int]:
    return set(_home)


def set_home_cpus(cpus) -> None:
    """Use ``cpus`` (those of the process that started this one, before it kept off) from now
    on, this thread at once: a bench started by a process that keeps off a CPU another bench
    held can claim that CPU once it is free."""
    cpus = set(cpus)
    os.sched_setaffinity(0, cpus)  # ValueError/OSError: not CPUs this process may use
    _home.clear()
    _home.update(cpus)


def _lock_path(cpu: int) -> Path:
    return Path(tempfile.gettempdir()) / f"brakebench-rt-cpu{cpu}.lock"


def claim_rt_cpu() -> int:
    """The CPU for this bench's loop thread and emulator: the highest one no other bench on
    this machine has claimed, else the highest. Two benches on a 2-CPU machine thus take one
    CPU each instead of stacking their real-time work on one."""
    cpus = sorted(os.sched_getaffinity(0), reverse=True)
    for cpu in cpus:
        try:
            f = open(_lock_path(cpu), "a")  # noqa: SIM115 - held open while the process lives
        except OSError:
            continue
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        _claimed.append((cpu, f))
        return cpu
    return cpus[0]


def claimed_cpus(cpus: set[int] | None = None) -> set[int]:
    """The CPUs (of ``cpus``, default: this process's) that a bench on this machine holds,
    this process's own claims included. A probe takes a shared lock for an instant; a bench
    claiming at that instant moves to its next CPU."""
    own = {c for c, _ in _claimed}
    out = set()
    if cpus is None:
        cpus = home_cpus()
    for cpu in sorted(cpus):
        if cpu in own:
            out.add(cpu)
            continue
        path = _lock_path(cpu)
        try:
            f = open(path)  # noqa: SIM115
        except OSError:
            continue  # no such file: never claimed
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            out.add(cpu)
        finally:
            f.close()
    return out


def cpus_besides(allowed: set[int], claimed: set[int], own: int | None = None,
                 include_own: bool = False) -> set[int]:
    """Where a process that is not a loop runs: the allowed CPUs no bench claimed
    (``include_own``: no other bench); if every one is claimed, its own bench's CPU (``own``)
    rather than another bench's; else all of them."""
    rest = allowed - (claimed - {own} if include_own else claimed)
    if not rest and own is not None:
        rest = allowed & {own}
    return rest or set(allowed)


def free_cpus() -> tuple[set[int], set[int]]:
    """(the CPUs this process may run on that no bench claimed, the claimed ones): where the
    processes it starts to share its work (a sweep's pool) run. This process's CPUs are its
    affinity (already without the claimed CPUs after :func:`keep_off_rt_cpus`); the claimed
    ones are looked up among those and :func:`home_cpus`."""
    allowed = set(os.sched_getaffinity(0))
    claimed = claimed_cpus(allowed | home_cpus())
    return cpus_besides(allowed, claimed), claimed


def keep_off_rt_cpus(own: int | None = None, *, all_threads: bool = False,
                     include_own: bool = False) -> dict:
    """Move this thread (``all_threads``: every thread of the process) and the threads and
    children it starts from now on to the CPUs of :func:`home_cpus` that no bench claimed
    (called again, it follows the claims as they are then). ``own``: the CPU of the caller's
    own bench, which it may fall back to, or (``include_own``) use besides the unclaimed ones.
    Returns what it did, for the status."""
    allowed = home_cpus()
    claimed = claimed_cpus(allowed)
    cpus = cpus_besides(allowed, claimed, own, include_own)
    info = {"cpus": sorted(cpus), "claimed": sorted(claimed)}
    if not all_threads and cpus == os.sched_getaffinity(0):
        return info
    tids = [0]
    if all_threads:
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            pass
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError as exc:  # a thread that ended meanwhile, or a refused mask
            info.setdefault("notes", []).append(f"thread {tid}: {exc}")
    return info


# -- the kernel's preemption model

_MODELS = ("none", "voluntary", "full", "lazy", "rt")


def preemption_model(debugfs: str | None = None, realtime_flag: str | None = None,
                     cmdline: str | None = None, config: str | None = None,
                     uname_version: str | None = None) -> dict:
    """The kernel's preemption model from what the machine shows, most direct source first:
    ``/sys/kernel/debug/sched/preempt`` (``none voluntary (full) lazy``), ``/sys/kernel/realtime``
    (PREEMPT_RT), a ``preempt=`` boot option, else the build's default (its config, or its
    version string). Returns ``{"model": one of none/voluntary/full/lazy/rt/unknown,
    "source": where it was read}``."""
    if realtime_flag is not None and realtime_flag.strip() == "1":
        return {"model": "rt", "source": "/sys/kernel/realtime"}
    if debugfs:
        m = re.search(r"\((\w+)\)", debugfs)
        if m and m.group(1) in _MODELS:
            return {"model": m.group(1), "source": "/sys/kernel/debug/sched/preempt"}
    dynamic = "PREEMPT_DYNAMIC" in (uname_version or "")
    if cmdline:
        m = re.search(r"(?:^|\s)preempt=(\w+)", cmdline)
        if m and m.group(1) in _MODELS and (dynamic or config and "CONFIG_PREEMPT_DYNAMIC=y"
                                             in config):
            return {"model": m.group(1), "source": "boot option preempt="}
    if config:
        for key, model in (("CONFIG_PREEMPT_RT=y", "rt"), ("CONFIG_PREEMPT_NONE=y", "none"),
                           ("CONFIG_PREEMPT_VOLUNTARY=y", "voluntary"),
                           ("CONFIG_PREEMPT_LAZY=y", "lazy"), ("CONFIG_PREEMPT=y", "full")):
            if re.search(rf"^{re.escape(key)}$", config, re.M):
                return {"model": model, "source": "the kernel config's default"}
    v = uname_version or ""
    if "PREEMPT_RT" in v:
        return {"model": "rt", "source": "uname -v"}
    if re.search(r"\bPREEMPT\b", v):
        return {"model": "full", "source": "uname -v"}
    return {"model": "unknown", "source": None}


def _read(path: str, opener=open) -> str | None:
    try:
        with opener(path, "rt") as f:
            return f.read()
    except (OSError, EOFError, ValueError):
        return None


def kernel_preemption() -> dict:
    """:func:`preemption_model` of this machine, with what it means for the loop."""
    u = os.uname()
    config = _read("/proc/config.gz", gzip.open) or _read(f"/boot/config-{u.release}")
    info = preemption_model(_read("/sys/kernel/debug/sched/preempt"),
                            _read("/sys/kernel/realtime"), _read("/proc/cmdline"), config,
                            u.version)
    if info["model"] in ("none", "voluntary"):
        info["note"] = ("a woken real-time thread waits for any other process on its CPU to"
                        " leave the kernel; boot with preempt=full (or a PREEMPT_RT kernel) to"
                        " hold 1 kHz beside other work")
    return info
