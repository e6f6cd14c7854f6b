"""The cycle's FC23: pymodbus' sync client against the compiled link (device/fc23.py), the
compiled codec (device/framecodec.py) against the Python one, and the emulator's event loop
(uvloop against asyncio's own).

    .venv/bin/python bench/bench_device_fc23.py [-n 3000] [--no-rt]

One realtime emulator child per event loop (``--priority fifo --cpu C``, as the bench starts
it) and this process's thread on the same CPU at SCHED_FIFO 50 (``--no-rt``: neither), one
``ModbusDevice.exchange`` per millisecond, alternating the configurations (transport, event
loop, codec) in blocks of 500 so that a change in machine load hits all. Prints the client thread's
CPU per exchange (``time.thread_time``), the round trip p50/p99 and the emulator's CPU per
request (from /proc, in 10 ms ticks).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from brakebench.device.modbus import ModbusDevice
from brakebench.device.protocol import BrakeCommand

from brakebench.realtime.accounting import process_cpu_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=3000, help="exchanges per transport (default 3000)")
    ap.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO, no CPU pinning")
    args = ap.parse_args()
    cpu = max(os.sched_getaffinity(0))
    # two connections (one per transport) command it in turn
    emu_cmd = [sys.executable, "-m", "brakebench.emulator", "--port", "0", "--mode", "realtime",
               "--allow-multiple-masters"]
    if not args.no_rt:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        emu_cmd += ["--priority", "fifo", "--cpu", str(cpu)]
    emus, ports = {}, {}
    for loop in ("uvloop", "asyncio"):
        emus[loop] = subprocess.Popen(emu_cmd + ["--event-loop", loop], stdout=subprocess.PIPE,
                                      text=True)
        line = emus[loop].stdout.readline()
        ports[loop] = int(line.split("listening on", 1)[1].split()[0].rsplit(":", 1)[1])
    # (cycle transport, event loop, codec); pymodbus' path decodes its registers in Python
    configs = (("compiled", "uvloop", "compiled"), ("compiled", "uvloop", "python"),
               ("compiled", "asyncio", "compiled"), ("pymodbus", "uvloop", "python"),
               ("pymodbus", "asyncio", "python"))
    devs = {c: ModbusDevice("127.0.0.1", ports[c[1]], timeout_s=0.05, cycle_transport=c[0])
            for c in configs}
    for c, d in devs.items():
        d.connect()
        if c[2] == "python":
            d._jit = None
    stats = {c: {"cpu": 0.0, "emu": 0.0, "n": 0, "rt": []} for c in devs}
    hb = 0
    try:
        for _ in range(max(1, args.n // 500)):
            for t, d in devs.items():
                s = stats[t]
                emu = emus[t[1]]
                c0, e0 = time.thread_time(), process_cpu_s(emu.pid)
                nxt = time.perf_counter()
                for _ in range(500):
                    hb = (hb + 1) & 0xFFFF
                    t0 = time.perf_counter()
                    d.exchange(BrakeCommand((0.0, 0.0, 0.0, 0.0), hb))
                    s["rt"].append((time.perf_counter() - t0) * 1e6)
                    nxt += 1e-3  # sleep, not spin: a FIFO spin would spend the RT budget
                    wait = nxt - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                s["cpu"] += time.thread_time() - c0
                s["emu"] += process_cpu_s(emu.pid) - e0
                s["n"] += 500
    finally:
        for d in devs.values():
            d.close()
        for emu in emus.values():
            emu.terminate()
            emu.wait(10)
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}, {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.2f}, {'no real-time' if args.no_rt else f'FIFO on CPU {cpu}'}")
    print("\n| cycle transport | emulator event loop | codec | client CPU µs/exchange "
          "| round trip p50/p99 µs | emulator CPU µs/request (10 ms ticks) |")
    print("|---|---|---|---:|---|---:|")
    for t, s in stats.items():
        rt = sorted(s["rt"])
        n = s["n"]
        print(f"| {t[0]} | {t[1]} | {t[2]} | {s['cpu'] / n * 1e6:.0f} "
              f"| {rt[n // 2]:.0f}/{rt[int(n * 0.99)]:.0f} | {s['emu'] / n * 1e6:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
