"""Sweep speed: §8 in process and over Modbus TCP, scaling with workers, a 100-point sweep.

    BRAKEBENCH_NO_REALTIME=1 nice -n 0 .venv/bin/python bench/bench_sweep.py
    .venv/bin/python bench/bench_sweep.py --only single|scaling|sweep --points 100

Prints tables: real-time factor (plant seconds per CPU second of every process involved, and
per wall second), the CPU of each process, the wall time of the same 8 §8 points on 1 and 2
workers, and a random sweep of §8 variants (points/s, the 1 000-point figure extrapolated
from it). Lockstep results do not depend on the host; these times do: the load average is
printed at the start and the end of each table.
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
EXAMPLE = ROOT / "examples" / "wall_following.json"
TARGETS = {"inprocess_rtf_per_core": 50.0, "scaling_1_to_2": 1.8, "sweep_1000_points_s": 900.0}


def load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def _cpu_s(pid: int) -> float:
    import psutil

    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def single(repeats: int) -> None:
    from brakebench.runtime.client import BenchClient
    from brakebench.runtime.inprocess import run_experiment

    doc = json.loads(EXAMPLE.read_text())
    print(f"\n§8 (after, coercive, 1 kHz, lockstep), {repeats} runs each, load {load()}")
    print("| transport | plant s | wall s | real time / wall | CPU s per process | "
          "real time / CPU (per core) |")
    print("|---|---:|---:|---:|---|---:|")
    rows = []
    for _ in range(repeats):
        r = run_experiment(doc)
        d = r.summary["duration_s"]
        rows.append((d, r.wall_s, {"this process": r.cpu_s}))
    _print_rows("inprocess", rows)
    rows = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            c = BenchClient.spawn(rig="emulator", design="after", emulator_mode="lockstep",
                                  data_dir=tmp, realtime=False, scene=doc)
            try:
                st = c.status()
                pids = {"bench": c.pid, "emulator": st["rig"]["emulator_pid"]}
                cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
                t0 = time.perf_counter()
                c.start_experiment("b", doc)
                s = c.wait_experiment(600)
                wall = time.perf_counter() - t0
                cpu = {k: _cpu_s(p) - cpu0[k] for k, p in pids.items()}
            finally:
                c.close()
        rows.append((s["duration_s"], wall, cpu))
    _print_rows("modbus (bench + emulator processes)", rows)
    print(f"load at the end {load()}; target in process >= {TARGETS['inprocess_rtf_per_core']:g}x "
          "per core")


def _print_rows(name: str, rows) -> None:
    d = statistics.median(r[0] for r in rows)
    wall = statistics.median(r[1] for r in rows)
    cpus = {k: statistics.median(r[2][k] for r in rows) for k in rows[0][2]}
    total = sum(cpus.values())
    print(f"| {name} | {d:.2f} | {wall:.2f} | {d / wall:.2f}x | "
          + ", ".join(f"{k} {v:.2f}" for k, v in cpus.items())
          + f" | {d / total:.2f}x |")


def _spec_points(n_points: int, seed: int) -> dict:
    return {"experiment": str(EXAMPLE), "mode": "random", "samples": n_points, "seed": seed,
            "parameters": {"design": ["before", "after"],
                           "controller": ["approximation", "coercive"],
                           "walls.0.stiffness_n_per_m": {"loguniform": [1e6, 1e7]},
                           "hand.segments.2.speed_m_per_s": {"uniform": [0.03, 0.06]}}}


def _run(spec_doc: dict, workers: int):
    from brakebench.runtime.sweep import run_sweep
    from brakebench.runtime.sweepspec import parse_sweep

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = run_sweep(parse_sweep(spec_doc), tmp, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    return r, wall


def _cpu_by_pid(table) -> dict[int, float]:
    out: dict[int, float] = {}
    for pid, c in zip(table.column("host_pid").to_pylist(), table.column("host_cpu_s").to_pylist(),
                      strict=True):
        out[pid] = out.get(pid, 0.0) + c
    return out


def scaling(points: int) -> None:
    spec = _spec_points(points, seed=1)
    print(f"\nScaling: the same {points} §8 points (random variants), load {load()}")
    print("| workers | wall s | points/s | plant s | CPU s per worker process | speed-up |")
    print("|---:|---:|---:|---:|---|---:|")
    base = None
    for w in (1, 2):
        r, wall = _run(spec, w)
        plant = sum(r.table.column("duration_s").to_pylist())
        cpu = _cpu_by_pid(r.table)
        base = base or wall
        print(f"| {w} | {wall:.1f} | {points / wall:.2f} | {plant:.1f} | "
              + ", ".join(f"{v:.1f}" for v in cpu.values()) + f" | {base / wall:.2f}x |")
    print(f"load at the end {load()}; target 1 -> 2 workers >= {TARGETS['scaling_1_to_2']:g}x "
          "(1 worker runs in this process; 2 start two spawned processes, included)")


def sweep(points: int) -> None:
    spec = _spec_points(points, seed=2)
    print(f"\nA {points}-point random sweep of §8 on 2 workers, load {load()}")
    r, wall = _run(spec, 2)
    statuses = r.table.column("status").to_pylist()
    plant = sum(r.table.column("duration_s").to_pylist())
    cpu = _cpu_by_pid(r.table)
    per_1000 = wall * 1000 / points
    print("| points | wall s | points/s | plant s | CPU s per worker process | status | "
          "1 000 points (extrapolated) |")
    print("|---:|---:|---:|---:|---|---|---:|")
    print(f"| {points} | {wall:.1f} | {points / wall:.2f} | {plant:.0f} | "
          + ", ".join(f"{v:.0f}" for v in cpu.values())
          + f" | {', '.join(f'{s} {statuses.count(s)}' for s in sorted(set(statuses)))} | "
          f"{per_1000:.0f} s ({per_1000 / 60:.1f} min) |")
    print(f"load at the end {load()}; target 1 000 points < {TARGETS['sweep_1000_points_s']:g} s")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("single", "scaling", "sweep"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scaling-points", type=int, default=8)
    p.add_argument("--points", type=int, default=100)
    a = p.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"bench_sweep: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{os.cpu_count()} CPUs, load {Path('/proc/loadavg').read_text().strip()}")
    if a.only in (None, "single"):
        single(a.repeats)
    if a.only in (None, "scaling"):
        scaling(a.scaling_points)
    if a.only in (None, "sweep"):
        sweep(a.points)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
