"""Lockstep engines side by side: × real time per CPU-second of the §8 experiment.

    .venv/bin/python bench/bench_lockstep.py              # 3 rounds, each engine once a round
    .venv/bin/python bench/bench_lockstep.py --rounds 5 --no-modbus

Engines (each round runs every one once, in this order, so a busy spell of a shared machine
falls on all of them):

* ``modbus``: ``brakebench run``'s default path, the bench process and its emulator child over
  Modbus TCP (Python plant and cycle); CPU of the whole process tree over the experiment
  (psutil), start-up excluded; it writes its log (Arrow segments, then Parquet);
* ``inprocess python`` / ``inprocess compiled``: the loop and the rig in this process
  (:func:`brakebench.runtime.inprocess.run_experiment`), the plant and the cycle interpreted
  or compiled, no log and with a log;
* ``fused``: the whole cycle compiled, one call per block (:mod:`brakebench.runtime.fused`),
  no log and with a log.

× real time per CPU-second = plant seconds run / CPU seconds spent (the median round). Prints
a markdown table and the machine's load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = json.loads((ROOT / "examples" / "wall_following.json").read_text())


def _tree_cpu(proc) -> float:
    """CPU seconds of ``proc`` and its descendants (psutil)."""
    import psutil

    total = 0.0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def run_modbus(tmp: Path) -> tuple[float, float, dict]:
    import psutil
    from brakebench.runtime.client import BenchClient

    client = BenchClient.spawn(rig="emulator", design="after", emulator_mode="lockstep",
                               data_dir=tmp, rate_hz=1000.0, controller=DOC["controller"],
                               realtime=False, emulator_priority="normal",
                               scene=DOC, start_timeout_s=120.0)
    try:
        tree = psutil.Process(client._proc.pid)
        c0, w0 = _tree_cpu(tree), time.perf_counter()
        s = client.run_to_end("bench-modbus", DOC, 4.72)
        cpu, wall = _tree_cpu(tree) - c0, time.perf_counter() - w0
    finally:
        client.close()
    return cpu, wall, s


def run_inprocess(engine: str, tmp: Path | None, lockstep_engine: str = "loop"
                  ) -> tuple[float, float, dict]:
    from brakebench.runtime.inprocess import run_experiment

    c0, w0 = time.process_time(), time.perf_counter()
    r = run_experiment(DOC, data_dir=tmp, emulator_options={"plant_engine": engine},
                       cycle_engine=engine, lockstep_engine=lockstep_engine)
    return time.process_time() - c0, time.perf_counter() - w0, r.summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-modbus", action="store_true", help="leave out the Modbus path")
    args = ap.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    load0 = os.getloadavg()
    engines = [] if args.no_modbus else [("modbus (bench + emulator processes)", "log",
                                          lambda t: run_modbus(t))]
    engines += [
        ("inprocess python", "no log", lambda t: run_inprocess("python", None)),
        ("inprocess python", "log", lambda t: run_inprocess("python", t)),
        ("inprocess compiled", "no log", lambda t: run_inprocess("compiled", None)),
        ("inprocess compiled", "log", lambda t: run_inprocess("compiled", t)),
        ("fused", "no log", lambda t: run_inprocess("compiled", None, "fused")),
        ("fused", "log", lambda t: run_inprocess("compiled", t, "fused")),
    ]
    # warm: numba's cache, the imports, a first run of each in-process engine
    with tempfile.TemporaryDirectory() as t:
        for _, _, fn in engines[-6:]:
            fn(Path(t))
    cpu: dict[int, list[float]] = {i: [] for i in range(len(engines))}
    wall: dict[int, list[float]] = {i: [] for i in range(len(engines))}
    figures: dict[int, tuple] = {}
    for _ in range(args.rounds):
        for i, (_, _, fn) in enumerate(engines):
            with tempfile.TemporaryDirectory() as t:
                c, w, s = fn(Path(t))
            cpu[i].append(c)
            wall[i].append(w)
            figures[i] = (s.get("max_gamma_deg"), s.get("stuck_s"), s.get("cycles"),
                          (s.get("numerics") or {}).get("lockstep_engine"))
    load1 = os.getloadavg()
    dur = 4.72
    print(f"\n## §8 lockstep, × real time per CPU-second ({args.rounds} rounds, median; "
          f"{os.cpu_count()} CPUs; load average before {load0[0]:.2f} {load0[1]:.2f} "
          f"{load0[2]:.2f}, after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f})\n")
    print("| engine | log | CPU s per run | × real time per CPU-s | × real time (wall) | "
          "max γ [°] | stuck [s] | cycles |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for i, (name, log, _) in enumerate(engines):
        c, w = statistics.median(cpu[i]), statistics.median(wall[i])
        g, st, n, _eng = figures[i]
        print(f"| {name} | {log} | {c:.4f} | {dur / c:.1f} | {dur / w:.1f} | {g:.6f} | "
              f"{st:.3f} | {n} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
