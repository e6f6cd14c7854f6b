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

    .venv/bin/python bench/bench_sweep.py --only sweep1000 [--points N]

``sweep1000`` (only when named): ``examples/sweep_wall_following_1000.json`` (1 000 §8
variants, the fused engine) on a 2-worker process pool and on a Dask cluster this script
starts by hand as subprocesses (``dask scheduler`` and two ``dask worker --nthreads 1``
processes on 127.0.0.1, free ports) and stops afterwards: wall time, points/s, the CPU of
every process, the load average, and whether the two tables are identical. ``--points N``
runs the first N points of the grid instead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "wall_following.json"
SWEEP_1000 = ROOT / "examples" / "sweep_wall_following_1000.json"
TARGETS = {"inprocess_rtf_per_core": 50.0, "scaling_1_to_2": 1.8, "sweep_1000_points_s": 900.0,
           "sweep_1000_fused_s": 120.0}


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds of a process and its live descendants (a Dask nanny and its worker)."""
    import psutil

    total = 0.0
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return math.nan
    for q in procs:
        try:
            t = q.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


class HandStartedCluster:
    """``dask scheduler`` and ``workers`` × ``dask worker ADDR --nthreads 1`` as this script's
    subprocesses on 127.0.0.1 (free ports, no dashboards), stopped (SIGTERM, then SIGKILL
    after 20 s) on exit."""

    def __init__(self, workers: int = 2):
        self.workers = workers
        self.procs: dict[str, subprocess.Popen] = {}
        self.address = f"tcp://127.0.0.1:{_free_port()}"
        self.start_wall_s = math.nan

    def __enter__(self) -> HandStartedCluster:
        from dask.distributed import Client

        dask = str(Path(sys.executable).with_name("dask"))
        port = self.address.rsplit(":", 1)[1]
        t0 = time.perf_counter()
        try:
            self.procs["dask scheduler"] = subprocess.Popen(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for i in range(self.workers):
                self.procs[f"dask worker {i + 1}"] = subprocess.Popen(
                    [dask, "worker", self.address, "--nthreads", "1", "--host", "127.0.0.1",
                     "--no-dashboard", "--name", f"bench-worker-{i + 1}"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            with Client(self.address, timeout="60s") as c:
                c.wait_for_workers(self.workers, timeout=120)
        except BaseException:
            self.__exit__()
            raise
        self.start_wall_s = time.perf_counter() - t0
        return self

    def cpu_s(self) -> dict[str, float]:
        return {name: _tree_cpu_s(p.pid) for name, p in self.procs.items()}

    def __exit__(self, *exc: object) -> None:
        for p in reversed(self.procs.values()):
            if p.poll() is None:
                p.terminate()
        for p in reversed(self.procs.values()):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def sweep1000(points: int | None) -> bool:
    """The 1 000-point §8 sweep (fused) on a 2-worker pool and on a hand-started Dask
    cluster of 2 workers; the two tables compared."""
    import psutil
    from brakebench.runtime.inprocess import run_experiment
    from brakebench.runtime.sweep import comparable
    from brakebench.runtime.sweepspec import expand, load_sweep

    spec = load_sweep(SWEEP_1000)
    n_all = len(expand(spec))
    n = n_all if points is None else min(points, n_all)
    print(f"\n## {SWEEP_1000.relative_to(ROOT)}: {n} of its {n_all} points, lockstep engine "
          f"{spec.lockstep_engine}, 2 workers")
    # numba's cache filled before anything is timed (a compile here says so on stderr)
    t0 = time.perf_counter()
    run_experiment(json.loads(EXAMPLE.read_text()), lockstep_engine="fused")
    print(f"\nwarm-up in this process (one fused §8 run, imports and numba's cache): "
          f"{time.perf_counter() - t0:.1f} s")
    print("\n| executor | wall s | points/s | CPU s per process | CPU s, all processes | "
          "CPU s in the points | status | load before → after |")
    print("|---|---:|---:|---|---:|---:|---|---|")
    tables = {}
    last_cpu: dict[int, float] = {}

    def seen(row: dict) -> None:  # a pool worker's CPU at its latest row (its whole life)
        pid = row.get("host_pid")
        try:
            t = psutil.Process(pid).cpu_times()
            last_cpu[pid] = t.user + t.system
        except (psutil.NoSuchProcess, TypeError, ValueError):
            pass

    for name in ("process pool, --workers 2", "dask, hand-started: scheduler + 2 workers"):
        load0 = load()
        if name.startswith("dask"):
            with HandStartedCluster(2) as cluster:
                cpu0 = cluster.cpu_s()
                me0 = time.process_time()
                r, wall = _run_n(spec, n, 1, cluster.address)
                me = time.process_time() - me0
                cpu = {k: v - cpu0[k] for k, v in cluster.cpu_s().items()}
            per = {"this process (client, table)": me, **cpu}
            note = f"cluster started in {cluster.start_wall_s:.1f} s before the sweep"
        else:
            ch0, me0 = _children_cpu_s(), time.process_time()
            r, wall = _run_n(spec, n, 2, None, on_row=seen)
            me = time.process_time() - me0
            children = _children_cpu_s() - ch0
            per = {"this process (collects, writes the table)": me,
                   **{f"worker pid {pid}": c for pid, c in last_cpu.items()},
                   "all pool processes (rusage)": children}
            note = "the pool spawned inside the wall time"
        t = r.table
        st = t.column("status").to_pylist()
        total = sum(v for k, v in per.items() if not k.startswith("worker pid"))
        in_points = sum(c for c in t.column("host_cpu_s").to_pylist() if c is not None)
        tables[name] = t
        print(f"| {name} ({note}) | {wall:.1f} | {n / wall:.1f} | "
              + ", ".join(f"{k} {v:.1f}" for k, v in per.items())
              + f" | {total:.1f} | {in_points:.1f} | "
              f"{', '.join(f'{s} {st.count(s)}' for s in sorted(set(st)))} | "
              f"{load0} → {load()} |")
    a, b = tables.values()
    same = comparable(a).equals(comparable(b))
    engines = sorted(set(a.column("lockstep_engine").to_pylist()))
    print(f"\ntables identical (all but host_* and overruns): {same}; {a.num_rows} rows each; "
          f"lockstep engine of the points: {', '.join(map(str, engines))}; "
          f"target {n_all} points <= {TARGETS['sweep_1000_fused_s']:g} s on 2 cores")
    return same


def _run_n(spec, n: int, workers: int, scheduler: str | None, on_row=None):
    """The first ``n`` points of the sweep into a fresh directory: (SweepResult, wall s)."""
    from brakebench.runtime.sweep import run_sweep

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = run_sweep(spec, tmp, workers=workers, scheduler=scheduler, progress=False,
                      max_points=n, on_row=on_row)
        wall = time.perf_counter() - t0
    return r, wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("single", "scaling", "sweep", "compare", "sweep1000"))
    p.add_argument("--plant-engine", choices=("python", "compiled"), default="python",
                   help="the plant step of the sweep points (scaling, sweep, compare)")
    p.add_argument("--cycle-engine", choices=("python", "compiled"), default="python",
                   help="the control cycle of the sweep points (scaling, sweep, compare)")
    p.add_argument("--no-modbus", action="store_true", help="single: skip the Modbus rows")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scaling-points", type=int, default=8)
    p.add_argument("--points", type=int, default=None,
                   help="points of the sweep and compare sections (default 100); sweep1000: "
                        "the first N of its 1 000")
    a = p.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"bench_sweep: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{os.cpu_count()} CPUs, load {Path('/proc/loadavg').read_text().strip()}")
    ok = True
    if a.only == "sweep1000":
        ok = sweep1000(a.points)
        sys.stdout.flush()
        return 0 if ok else 1
    a.points = 100 if a.points is None else a.points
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
