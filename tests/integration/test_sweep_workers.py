"""A sweep's process pool sizes itself to the CPUs it may use (its affinity, without the CPUs
real-time benches claimed) and says so, and a Dask future is released once its row is
journalled."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"

CLAIM = r"""
import sys
from brakebench.realtime.cpus import claim_rt_cpu
print(claim_rt_cpu(), flush=True)
sys.stdin.readline()  # hold the claim until told
"""

#: a sweep of two short points, --workers 2, in a process given one CPU (CPU env) or none
SWEEP = r"""
import os, sys
if os.environ.get("CPU"):
    os.sched_setaffinity(0, {int(os.environ["CPU"])})
from brakebench.cli import main
sys.exit(main(["sweep", sys.argv[1], "--out", sys.argv[2], "--workers", "2",
               "--no-progress", "--json"]))
"""

#: the pool of an Executor(workers=2) started in a process that keeps off the claimed CPUs
POOL = r"""
import json, os
from brakebench.realtime.cpus import keep_off_rt_cpus
from brakebench.runtime.sweep import Executor
keep_off_rt_cpus(all_threads=True)
notes = []
with Executor(workers=2, on_note=notes.append) as ex:
    n = ex.start()
print(json.dumps({"pool": n, "notes": notes, "cpus": sorted(os.sched_getaffinity(0))}))
"""


def _spec_file(tmp_path: Path) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"experiment": doc, "parameters": {"design": ["before", "after"]}}))
    return p


def test_pool_follows_the_affinity_and_says_so_in_one_line(tmp_path):
    """Given one CPU, ``--workers 2`` runs one worker (two on one CPU take as long as one)
    and says so in one stderr line; the table is the same as in this process."""
    cpu = min(os.sched_getaffinity(0))
    spec = _spec_file(tmp_path)
    env = {**os.environ, "CPU": str(cpu)}
    out = subprocess.run([sys.executable, "-c", SWEEP, str(spec), str(tmp_path / "o")],
                         capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["workers"] == 1 and report["ran"] == 2
    err = out.stderr.strip().splitlines()
    assert len(err) == 1, out.stderr
    assert err[0] == (f"brakebench: --workers 2: running 1 worker, one per CPU this process "
                      f"may use (CPU {cpu})"), err[0]


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_pool_leaves_out_the_cpu_a_realtime_bench_claimed(tmp_path):
    """A bench's claim (the lock rtcpu takes) keeps the pool's workers off that CPU: the pool
    is one worker per CPU left, and the note names the claimed CPU."""
    holder = subprocess.Popen([sys.executable, "-c", CLAIM], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        claimed = int(holder.stdout.readline())
        out = subprocess.run([sys.executable, "-c", POOL], capture_output=True, text=True,
                             timeout=120)
    finally:
        holder.communicate("\n", timeout=30)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert claimed not in got["cpus"]
    assert got["pool"] == min(2, len(got["cpus"]))
    if got["pool"] < 2:
        assert len(got["notes"]) == 1 and f"CPU {claimed} held by a real-time bench" in \
            got["notes"][0], got["notes"]
    with_claim_gone = subprocess.run([sys.executable, "-c", POOL], capture_output=True,
                                     text=True, timeout=120)
    gone = json.loads(with_claim_gone.stdout)  # the claim released: its CPU is usable again
    assert gone["pool"] == min(2, len(gone["cpus"])) and len(gone["cpus"]) > len(got["cpus"]) \
        or claimed not in gone["cpus"], gone  # (unless another bench took it meanwhile)


def test_a_dask_future_is_released_once_its_row_is_taken():
    """The client held every future of a batch to its end, so the cluster kept every result
    and a lost worker recomputed journalled points: each future is let go when the caller
    asks for the next row. Checked on the client's own count of the futures it holds."""
    import time

    from brakebench.runtime.sweep import Executor
    from dask.distributed import LocalCluster

    def task(i):  # no experiment: an error row at once
        return {"point_id": f"p{i}", "index": i, "inputs": {}, "doc": {}}

    def held(client) -> int:
        return len(client.futures)

    n = 4
    # processes=False: the scheduler and the worker in this process, on inproc:// (no port)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, \
            Executor(scheduler=cluster.scheduler_address) as ex:
        rows = ex.rows([task(i) for i in range(n)])
        seen = []
        for i, row in enumerate(rows):
            seen.append(row["index"])
            # the rows taken before this one are released (the release reaches the client's
            # table on its event loop: wait for it, generously)
            deadline = time.monotonic() + 30
            while held(ex._client) > n - i and time.monotonic() < deadline:
                time.sleep(0.05)
            assert held(ex._client) <= n - i, (i, held(ex._client))
        assert sorted(seen) == list(range(n))
        deadline = time.monotonic() + 30
        while held(ex._client) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert held(ex._client) == 0


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        out |= {int(c) for c in (task / "children").read_text().split()}
    return out


def _alive(pid: int) -> bool:
    try:  # a zombie (reparented, never reaped here) has ended
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _pool_workers(pid: int) -> set[int]:
    workers = set()
    for c in _children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except FileNotFoundError:
            continue
        if b"multiprocessing" in cmd and b"resource_tracker" not in cmd:
            workers.add(c)
    return workers


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_the_pool_workers_end_with_a_terminated_optimizer():
    """SIGTERM (or SIGKILL) ends the optimiser without its pool's shutdown: its workers must
    not run on, orphaned, at full speed."""
    import signal
    import time

    brakebench = Path(sys.executable).with_name("brakebench")
    proc = subprocess.Popen([str(brakebench), "optimize", "--objective", "simulated",
                             "--workers", "2", "--popsize", "8", "--maxiter", "700"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        workers: set[int] = set()
        while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            workers = _pool_workers(proc.pid)
        if len(os.sched_getaffinity(0)) < 2 and len(workers) < 2:
            pytest.skip("one CPU: the pool runs one worker")
        assert workers, "the optimiser started no pool workers"
        time.sleep(1.0)  # the workers are running points
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [w for w in workers if _alive(w)], "pool workers outlived the optimiser"
    finally:
        proc.kill()
        proc.wait()
