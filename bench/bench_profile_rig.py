"""A profile's devices served by pymodbus: the client's cost per cycle, and the loop at 1 kHz.

Two parts, each against devices served by pymodbus' own TCP server in a process of its own
(``python -m tests.support.pymodbus_rig PROFILE``, ports chosen free):

1. ``exchange``: back-to-back :meth:`MultiDevice.exchange` calls (no loop) in this process, for
   each way of serving the connections (``select``: raw frames multiplexed in ``select(2)``,
   the default; ``threads``: a pymodbus client per connection in a worker thread each;
   ``serial``: the pymodbus clients one after another). Figures: wall time per exchange
   (p50/p99 µs), this process's CPU per exchange (µs) and the server process's.
2. ``loop``: ``brakebench timing`` (the loop armed at 1 kHz in its bench process, zero
   currents) against
   - the split six-device vendor rig (examples/profiles/vendor_split.json: FC3/FC4/FC16,
     18 requests a cycle) served by pymodbus,
   - the native map as one FC23 device (examples/profiles/native.json) served by pymodbus,
   - the native FC23 map through brakebench's own emulator (``--rig emulator``, the compiled
     FC23 link), for reference.
   Figures: achieved rate, overruns, round trip, and the CPU of the bench process (and of the
   server: the pymodbus process or the emulator).

Usage::

    .venv/bin/python bench/bench_profile_rig.py [--seconds 10] [--exchanges 3000]
        [--only exchange|loop]

Prints a table per part. Shared machines are noisy: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
VENDOR = ROOT / "examples" / "profiles" / "vendor_split.json"
NATIVE = ROOT / "examples" / "profiles" / "native.json"
TICK = os.sysconf("SC_CLK_TCK")
#: the devices' reply timeout in the loop cases (the profiles say 10 ms; a pymodbus server
#: that shares two CPUs with the bench misses that now and then, which would fault the run)
TIMEOUT_S = 0.1


def proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


class ServedRig:
    """``python -m tests.support.pymodbus_rig PROFILE`` in a process of its own."""

    def __init__(self, profile: Path, rest_pose: bool = True, timeout_s: float | None = None):
        if timeout_s is not None:  # a patient client: the pymodbus server shares 2 CPUs
            doc = json.loads(Path(profile).read_text())
            for d in doc["devices"]:
                d["timeout_s"] = timeout_s
            self._tmp = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
            json.dump(doc, self._tmp)
            self._tmp.close()
            profile = Path(self._tmp.name)
        code = ("import json, sys; sys.path.insert(0, 'tests'); "
                "from support.pymodbus_rig import "
                "PymodbusRig; rig = PymodbusRig(json.load(open(sys.argv[1]))).start(); "
                + ("rig.rest_at_start_pose(); " if rest_pose else "")
                + "print(json.dumps({'profile': str(rig.profile_path)}), flush=True); "
                "sys.stdin.read(); rig.stop()")
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(profile)], cwd=ROOT,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the pymodbus rig did not start")
        self.profile = json.loads(line)["profile"]

    def cpu_s(self) -> float:
        return proc_cpu_s(self.proc.pid)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(10)


def bench_exchange(n: int) -> list[dict]:
    from brakebench.device.multidevice import CONCURRENCY, MultiDevice
    from brakebench.device.profile import load_profile
    from brakebench.device.protocol import BrakeCommand

    rows = []
    for name, path in (("vendor split, 6 devices", VENDOR), ("native, 1 device FC23", NATIVE)):
        rig = ServedRig(path)
        try:
            prof = load_profile(rig.profile)
            for mode in CONCURRENCY:
                dev = MultiDevice(prof.layout(), prof, timeout_s=0.5, concurrency=mode)
                dev.connect()
                try:
                    for k in range(200):  # warm
                        dev.exchange(BrakeCommand((0.0,) * 4, k, enable=True))
                    wall = np.empty(n)
                    c0, s0 = time.process_time(), rig.cpu_s()
                    clock = time.perf_counter
                    for k in range(n):
                        t0 = clock()
                        dev.exchange(BrakeCommand((0.0,) * 4, k + 200, enable=True))
                        wall[k] = clock() - t0
                    c1, s1 = time.process_time(), rig.cpu_s()
                    reqs = dev.info()["transactions_per_cycle"]
                finally:
                    dev.close()
                rows.append({"rig": name, "concurrency": mode, "requests": reqs,
                             "p50_us": float(np.percentile(wall, 50)) * 1e6,
                             "p99_us": float(np.percentile(wall, 99)) * 1e6,
                             "client_cpu_us": (c1 - c0) / n * 1e6,
                             "server_cpu_us": (s1 - s0) / n * 1e6})
        finally:
            rig.close()
    return rows


def bench_loop(seconds: float) -> list[dict]:
    from brakebench.cli.cmd_timing import measure_timing

    rows = []
    cases = (("vendor split, 6 devices, FC3/FC4/FC16 (pymodbus)", VENDOR),
             ("native map, 1 device, FC23 (pymodbus)", NATIVE),
             ("native map, FC23, brakebench emulator", None))
    for name, path in cases:
        rig = ServedRig(path, timeout_s=TIMEOUT_S) if path is not None else None
        try:
            s0 = rig.cpu_s() if rig else None
            w0 = time.monotonic()
            r = measure_timing(1000.0, seconds, rig="profile" if rig else "emulator",
                               profile=rig.profile if rig else None,
                               emulator_priority="fifo" if rig is None else "normal")
            w1 = time.monotonic()
            server = ((rig.cpu_s() - s0) / (w1 - w0) * 100.0) if rig else (
                (r.get("cost") or {}).get("cpu_pct") or {}).get("emulator")
        finally:
            if rig is not None:
                rig.close()
        cpu = (r.get("cost") or {}).get("cpu_pct") or {}
        rows.append({"case": name, "achieved_hz": r["achieved_hz"],
                     "overrun_pct": r["overrun_pct"], "faults": r["faults"],
                     "roundtrip_p50_us": r["roundtrip_us"].get("p50"),
                     "roundtrip_p99_us": r["roundtrip_us"].get("p99"),
                     "bench_cpu_pct": cpu.get("bench"), "server_cpu_pct": server,
                     "sched_fifo": bool(r["realtime"].get("sched_fifo")),
                     "fault": r["fault_reasons"][0] if r["fault_reasons"] else ""})
    return rows


def _f(v, fmt=".0f") -> str:
    return "-" if v is None else format(v, fmt)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--exchanges", type=int, default=3000)
    ap.add_argument("--only", choices=("exchange", "loop"))
    args = ap.parse_args()
    print(f"# bench_profile_rig: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    if args.only in (None, "exchange"):
        rows = bench_exchange(args.exchanges)
        print(f"\n## exchange, {args.exchanges} back to back (no loop)\n")
        print("| rig | concurrency | requests/cycle | wall p50 µs | wall p99 µs "
              "| client CPU µs/cycle | server CPU µs/cycle |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['rig']} | {r['concurrency']} | {r['requests']} | {_f(r['p50_us'])} "
                  f"| {_f(r['p99_us'])} | {_f(r['client_cpu_us'])} | "
                  f"{_f(r['server_cpu_us'])} |")
    if args.only in (None, "loop"):
        rows = bench_loop(args.seconds)
        print(f"\n## the loop at 1 kHz, armed, {args.seconds:g} s (`brakebench timing`)\n")
        print(f"devices' timeout {TIMEOUT_S * 1e3:g} ms; CPU in % of one core (bench: its "
              "last 1 s window; server: the whole command, its start included)\n")
        print("| case | achieved Hz | overruns % | faults | round trip p50 / p99 µs "
              "| bench CPU % | server CPU % |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['case']} | {_f(r['achieved_hz'], '.1f')} | "
                  f"{_f(r['overrun_pct'], '.2f')} | {r['faults']} | "
                  f"{_f(r['roundtrip_p50_us'])} / {_f(r['roundtrip_p99_us'])} | "
                  f"{_f(r['bench_cpu_pct'], '.1f')} | {_f(r['server_cpu_pct'], '.1f')} |")
        for r in rows:
            if r["fault"]:
                print(f"\nfault ({r['case']}): {r['fault']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
