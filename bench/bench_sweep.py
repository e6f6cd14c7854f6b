"""Sweep speed: §8 in process and over Modbus TCP, scaling with workers, a 100-point sweep.

    BRAKEBENCH_NO_REALTIME=1 nice -n 10 .venv/bin/python bench/bench_sweep.py
    .venv/bin/python bench/bench_sweep.py --only single|scaling|sweep|compare --points 100 \
        [--plant-engine python|compiled] [--cycle-engine python|compiled] [--no-modbus]

Prints tables: real-time factor (plant seconds per CPU second of every process involved, and
per wall second), the CPU of each process and per simulated control cycle, for the in-process
coupling as FC23 frames and as values, with the Python and the compiled plant and control
cycle, and over Modbus TCP; the wall time of the same 8 §8 points on 1 and 2 workers; a
random sweep of §8 variants (points/s, the 1 000-point figure extrapolated from it);
``compare``: the same 100-point sweep on a 2-worker process pool and on a 2-worker
``dask.distributed.LocalCluster`` on loopback, and whether the two tables are identical
(summary columns). Lockstep results do not depend on the host; these times do (the CPU
figures less than the wall ones): the load average is printed at the start and the end of
each table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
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


def single(repeats: int, modbus: bool = True) -> None:
    from brakebench.runtime.client import BenchClient
    from brakebench.runtime.inprocess import InProcessDevice, build_point, run_point

    doc = json.loads(EXAMPLE.read_text())
    print(f"\n§8 (after, coercive, 1 kHz, lockstep), {repeats} runs each, load {load()}")
    print("| transport | plant | cycle | plant s | wall s | real time / wall | "
          "CPU s per process | CPU µs per cycle | real time / CPU (per core) |")
    print("|---|---|---|---:|---:|---:|---|---:|---:|")
    for name, frames, engine, cycle in (("inprocess, FC23 frames", True, "python", "python"),
                                        ("inprocess, values", False, "python", "python"),
                                        ("inprocess, values", False, "compiled", "python"),
                                        ("inprocess, values", False, "compiled", "compiled")):
        rows = []
        for _ in range(repeats):
            point = build_point(doc, emulator_options={"plant_engine": engine},
                                cycle_engine=cycle)
            r = run_point(point, InProcessDevice(point.rig, point.profile, frames=frames))
            if r.summary["numerics"]["cycle_engine"] != cycle:
                raise RuntimeError(f"the run says cycle {r.summary['numerics']['cycle_engine']}")
            rows.append((r.summary["duration_s"], r.wall_s, {"this process": r.cpu_s},
                         r.summary["cycles"]))
        _print_rows(name, engine, cycle, rows)
    rows = []
    for _ in range(repeats):
        r = _replayed_compute(doc)
        rows.append((r.summary["duration_s"], r.wall_s, {"this process": r.cpu_s},
                     r.summary["cycles"]))
    _print_rows("inprocess, values, control math replayed (the rest's floor)", "compiled",
                "replayed", rows)
    for engine, cycle in ((("python", "python"), ("compiled", "python"),
                           ("compiled", "compiled")) if modbus else ()):
        rows = []
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as tmp:
                c = BenchClient.spawn(rig="emulator", design="after", emulator_mode="lockstep",
                                      data_dir=tmp, realtime=False, scene=doc,
                                      emulator_options={"plant_engine": engine},
                                      cycle_engine=cycle)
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
            rows.append((s["duration_s"], wall, cpu, s["cycles"]))
        _print_rows("modbus (bench + emulator processes)", engine, cycle, rows)
    print(f"load at the end {load()}; target in process >= {TARGETS['inprocess_rtf_per_core']:g}x "
          "per core")


def _replayed_compute(doc: dict):
    """The run with its control math answered from a record of the same run: the same run
    (lockstep is deterministic; checked on the summary), at the cost of everything but the
    control math."""
    from brakebench.control.cycle import compute_cycle
    from brakebench.runtime.inprocess import run_experiment, summary_figures

    engine = {"plant_engine": "compiled"}
    record: dict = {}  # keyed by the cycle's inputs: idle cycles before and after vary in number

    def recording(cfg, walls, theta, omega, force, shapes, t_s, memory):
        r = compute_cycle(cfg, walls, theta, omega, force, shapes, t_s, memory)
        record[(t_s, theta, tuple(omega), force)] = r
        return r

    def replay(cfg, walls, theta, omega, force, shapes, t_s, memory):
        r = record.get((t_s, theta, tuple(omega), force))
        return r if r is not None else compute_cycle(cfg, walls, theta, omega, force, shapes,
                                                     t_s, memory)

    first = run_experiment(doc, emulator_options=engine, compute=recording)
    second = run_experiment(doc, emulator_options=engine, compute=replay)
    if summary_figures(first.summary) != summary_figures(second.summary):
        raise RuntimeError("the replayed run's summary differs from the recorded one")
    return second


def _print_rows(name: str, engine: str, cycle: str, rows) -> None:
    d = statistics.median(r[0] for r in rows)
    wall = statistics.median(r[1] for r in rows)
    cpus = {k: statistics.median(r[2][k] for r in rows) for k in rows[0][2]}
    cycles = statistics.median(r[3] for r in rows)
    total = sum(cpus.values())
    print(f"| {name} | {engine} | {cycle} | {d:.2f} | {wall:.2f} | {d / wall:.2f}x | "
          + ", ".join(f"{k} {v:.2f}" for k, v in cpus.items())
          + f" | {total / cycles * 1e6:.0f} | {d / total:.2f}x |")


def _spec_points(n_points: int, seed: int, plant_engine: str = "python",
                 cycle_engine: str = "python") -> dict:
    return {"experiment": str(EXAMPLE), "mode": "random", "samples": n_points, "seed": seed,
            "plant_engine": plant_engine, "cycle_engine": cycle_engine,
            "parameters": {"design": ["before", "after"],
                           "controller": ["approximation", "coercive"],
                           "walls.0.stiffness_n_per_m": {"loguniform": [1e6, 1e7]},
                           "hand.segments.2.speed_m_per_s": {"uniform": [0.03, 0.06]}}}


def _run(spec_doc: dict, workers: int, scheduler: str | None = None):
    from brakebench.runtime.sweep import run_sweep
    from brakebench.runtime.sweepspec import parse_sweep

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = run_sweep(parse_sweep(spec_doc), tmp, workers=workers, scheduler=scheduler,
                      progress=False)
        wall = time.perf_counter() - t0
    return r, wall


def _run_fresh(spec_doc: dict):
    """The sweep with ``brakebench sweep --workers 1`` in a new process: (table, wall s)."""
    import pyarrow.parquet as pq

    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.json"
        spec.write_text(json.dumps(spec_doc))
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "brakebench", "sweep", str(spec), "--out",
                        str(out), "--workers", "1", "--no-progress"], check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        return pq.read_table(out / "points.parquet"), wall


def _cpu_by_pid(table) -> dict[int, float]:
    out: dict[int, float] = {}
    for pid, c in zip(table.column("host_pid").to_pylist(), table.column("host_cpu_s").to_pylist(),
                      strict=True):
        out[pid] = out.get(pid, 0.0) + c
    return out


def scaling(points: int, engine: str, cycle: str = "python") -> None:
    spec = _spec_points(points, seed=1, plant_engine=engine, cycle_engine=cycle)
    print(f"\nScaling: the same {points} §8 points (random variants, {engine} plant, "
          f"{cycle} cycle), load {load()}")
    print("| workers | wall s | points/s | plant s | CPU s per worker process | speed-up |")
    print("|---:|---:|---:|---:|---|---:|")
    fresh = None
    for w in ("1 (fresh process)", 1, 2):
        if w == 1:
            _run(_spec_points(1, seed=9, plant_engine=engine, cycle_engine=cycle), 1)  # warm
        if isinstance(w, str):
            table, wall = _run_fresh(spec)
        else:
            r, wall = _run(spec, w)
            table = r.table
        plant = sum(table.column("duration_s").to_pylist())
        cpu = _cpu_by_pid(table)
        fresh = fresh or wall
        print(f"| {w} | {wall:.1f} | {points / wall:.2f} | {plant:.1f} | "
              + ", ".join(f"{v:.1f}" for v in cpu.values()) + f" | {fresh / wall:.2f}x |")
    print(f"load at the end {load()}; target 1 -> 2 workers >= {TARGETS['scaling_1_to_2']:g}x. "
          "Speed-up against one fresh process (`brakebench sweep --workers 1` started for it: "
          "interpreter, imports and numba's cache included, as each of the two spawned "
          "workers pays); 1: this process, warmed up first")


def sweep(points: int, engine: str, cycle: str = "python") -> None:
    spec = _spec_points(points, seed=2, plant_engine=engine, cycle_engine=cycle)
    print(f"\nA {points}-point random sweep of §8 on 2 workers ({engine} plant, {cycle} "
          f"cycle), load {load()}")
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


def compare(points: int, engine: str, cycle: str = "python") -> bool:
    """The same sweep on a 2-worker process pool and a 2-worker Dask LocalCluster."""
    from brakebench.runtime.sweep import comparable
    from dask.distributed import LocalCluster

    spec = _spec_points(points, seed=3, plant_engine=engine, cycle_engine=cycle)
    print(f"\nThe same {points}-point random sweep of §8 ({engine} plant, {cycle} cycle) on "
          f"a process pool and on a Dask LocalCluster (loopback), load {load()}")
    print("| executor | wall s | points/s | CPU s (all points) | CPU s per point | "
          "plant s per CPU s | status |")
    print("|---|---:|---:|---:|---:|---:|---|")
    tables = {}
    for name in ("process pool, --workers 2", "dask LocalCluster, 2 workers"):
        if name.startswith("dask"):
            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                              host="127.0.0.1", dashboard_address=None) as cluster:
                r, wall = _run(spec, 1, cluster.scheduler_address)
        else:
            r, wall = _run(spec, 2)
        t = r.table
        cpu = sum(t.column("host_cpu_s").to_pylist())
        plant = sum(t.column("duration_s").to_pylist())
        st = t.column("status").to_pylist()
        tables[name] = t
        print(f"| {name} | {wall:.1f} | {points / wall:.2f} | {cpu:.1f} | {cpu / points:.2f} "
              f"| {plant / cpu:.2f}x | "
              f"{', '.join(f'{s} {st.count(s)}' for s in sorted(set(st)))} |")
    a, b = tables.values()
    same = comparable(a).equals(comparable(b))
    print(f"tables identical (all but host_* and overruns): {same}; {a.num_rows} rows each; "
          f"load at the end {load()}")
    return same


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("single", "scaling", "sweep", "compare"))
    p.add_argument("--plant-engine", choices=("python", "compiled"), default="python",
                   help="the plant step of the sweep points (scaling, sweep, compare)")
    p.add_argument("--cycle-engine", choices=("python", "compiled"), default="python",
                   help="the control cycle of the sweep points (scaling, sweep, compare)")
    p.add_argument("--no-modbus", action="store_true", help="single: skip the Modbus rows")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scaling-points", type=int, default=8)
    p.add_argument("--points", type=int, default=100)
    a = p.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"bench_sweep: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{os.cpu_count()} CPUs, load {Path('/proc/loadavg').read_text().strip()}")
    ok = True
    if a.only in (None, "single"):
        single(a.repeats, modbus=not a.no_modbus)
    if a.only in (None, "scaling"):
        scaling(a.scaling_points, a.plant_engine, a.cycle_engine)
    if a.only in (None, "sweep"):
        sweep(a.points, a.plant_engine, a.cycle_engine)
    if a.only in (None, "compare"):
        ok = compare(a.points, a.plant_engine, a.cycle_engine)
    sys.stdout.flush()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
