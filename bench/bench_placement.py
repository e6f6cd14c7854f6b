"""Why brakebench keeps its other processes off the loop's CPU: the wake-up lateness of a
SCHED_FIFO thread beside an ordinary process that works in the kernel, on the same CPU and on
the other one.

    .venv/bin/python bench/bench_placement.py [--seconds 8] [--rounds 3]

A sleeper (one process, SCHED_FIFO 50, pinned to the highest CPU, timer slack 1 ns) sleeps to
absolute 1 ms deadlines with ``clock_nanosleep(TIMER_ABSTIME)`` and records how late each wake
is. Beside it runs, at normal priority, one of:

* ``none`` — nothing;
* ``user`` — a busy loop in user space;
* ``kernel`` — a process that spends its time in the kernel: it maps 200 MB with
  ``MAP_POPULATE`` (the kernel zeroes every page in the call) and unmaps it, over and over;

pinned to the sleeper's CPU (``same``) or to another one (``other``); and, with keep-awake
on, a SCHED_IDLE busy loop on the sleeper's CPU, as ``brakebench timing --keep-awake`` runs one
(``brakebench/realtime/keepawake.py``), so that the vCPU never halts. The cases alternate,
``--rounds`` times. Prints one table: lateness percentiles, the wakes more than 0.5 ms late,
and the hypervisor's steal on the sleeper's CPU over the case (``/proc/stat``), which a
deadline inside it cannot escape. Needs SCHED_FIFO (root or CAP_SYS_NICE) and two CPUs (without
them it says so and measures nothing); run it alone, nothing else measuring.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

SLEEPER = r"""
import ctypes, json, os, sys, time
cpu, secs = int(sys.argv[1]), float(sys.argv[2])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
libc = ctypes.CDLL("libc.so.6", use_errno=True)
libc.prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK: 1 ns
class Ts(ctypes.Structure):
    _fields_ = [("s", ctypes.c_long), ("ns", ctypes.c_long)]
CLOCK_MONOTONIC, TIMER_ABSTIME, P = 1, 1, 1_000_000
now = time.monotonic_ns
t = now() + P
late = []
end = time.monotonic() + secs
while time.monotonic() < end:
    ts = Ts(t // 10**9, t % 10**9)
    libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(ts), None)
    n = now()
    late.append((n - t) / 1e3)
    t += P
    if n > t:  # skipped deadlines: the next one ahead
        t += (n - t) // P * P + P
print(json.dumps(late))
"""

USER = "while True:\n    pass\n"
KERNEL = ("import mmap\n"
          "F = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | mmap.MAP_POPULATE\n"
          "while True:\n"
          "    mmap.mmap(-1, 200 * 2**20, flags=F).close()\n")


SPIN = ("import os\n"
        "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\n"
        "os.sched_setaffinity(0, {{{cpu}}})\n"
        "while True:\n"
        "    pass\n")


def cpu_steal_ticks(cpu: int) -> int | None:
    tag = f"cpu{cpu} "
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(tag):
                return int(line.split()[8])
    return None


def run_case(sleeper_cpu: int, load: str, where: int | None, seconds: float,
             awake: bool = False) -> dict:
    sides = []
    if load != "none":
        sides.append(subprocess.Popen([sys.executable, "-c",
                                       USER if load == "user" else KERNEL]))
        os.sched_setaffinity(sides[-1].pid, {where})
    if awake:  # brakebench's keep-awake: a SCHED_IDLE spinner on the sleeper's CPU
        sides.append(subprocess.Popen([sys.executable, "-c", SPIN.format(cpu=sleeper_cpu)]))
    if sides:
        time.sleep(0.3)
    s0, t0 = cpu_steal_ticks(sleeper_cpu), time.monotonic()
    try:
        out = subprocess.run([sys.executable, "-c", SLEEPER, str(sleeper_cpu), str(seconds)],
                             capture_output=True, text=True, check=True).stdout
    finally:
        for side in sides:
            side.kill()
            side.wait()
    s1, t1 = cpu_steal_ticks(sleeper_cpu), time.monotonic()
    late = sorted(json.loads(out))
    n = len(late)
    q = lambda p: late[min(n - 1, int(p * n))]  # noqa: E731
    tck = os.sysconf("SC_CLK_TCK")
    return {"n": n, "p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": late[-1],
            "over_500us": sum(x > 500 for x in late),
            "steal_pct": None if s0 is None else 100.0 * (s1 - s0) / tck / (t1 - t0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="per case (default 8)")
    ap.add_argument("--rounds", type=int, default=3, help="alternations (default 3)")
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:  # nothing to measure here: said, and not a failure of `make bench`
        print("bench_placement: skipped: it needs two CPUs")
        return 0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        print(f"bench_placement: skipped: SCHED_FIFO refused ({exc})")
        return 0
    cpu, other = cpus[-1], cpus[0]
    os.sched_setaffinity(0, {other})  # this process too keeps off the sleeper's CPU
    cases = [("none", None, False), ("none", None, True), ("user", cpu, False),
             ("kernel", cpu, False), ("kernel", other, False), ("kernel", other, True)]
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, {len(cpus)} CPUs, load "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}, sleeper on CPU {cpu}, "
          f"{args.seconds:g} s per case, {args.rounds} rounds\n")
    print("| beside | where | keep-awake | round | wakes | late p50/p99/p99.9/max µs "
          "| > 0.5 ms late | steal on the sleeper's CPU % |")
    print("|---|---|---|---:|---:|---|---:|---:|")
    for rnd in range(1, args.rounds + 1):
        for load, where, awake in cases:
            r = run_case(cpu, load, where, args.seconds, awake)
            place = "-" if where is None else ("same CPU" if where == cpu else "other CPU")
            steal = "-" if r["steal_pct"] is None else f"{r['steal_pct']:.2f}"
            print(f"| {load} | {place} | {'on' if awake else 'off'} | {rnd} | {r['n']} | "
                  f"{r['p50']:.0f}/{r['p99']:.0f}/"
                  f"{r['p999']:.0f}/{r['max']:.0f} | {r['over_500us']} | "
                  f"{steal} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
