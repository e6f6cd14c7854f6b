"""Running a sweep: each point an in-process lockstep experiment, one table row per point.

Output directory (``brakebench sweep SPEC.json --out DIR``)::

    DIR/points.parquet   one row per finished point, in point order (the sweep's result)
    DIR/points.jsonl     the rows finished since points.parquet was last written (a journal:
                         a run that is killed keeps what it finished)
    DIR/points.other.jsonl  the finished rows of other sweeps run into DIR (another
                         document, or the same one with another plant or cycle engine): kept,
                         not in points.parquet, and picked up again by a run that wants them
    DIR/sweep.json       the sweep document as run

A row: ``point_id`` (hash of the point's experiment document), ``index`` (its place in the
sweep), one column per parameter (named by its path), the summary (:data:`SUMMARY_COLUMNS`,
with the plant step and the control cycle the run's numerics say ran), and ``host_*``
columns that time the host (CPU and wall seconds, worker process id): those and
``overruns`` (late cycles of the host) differ between runs, everything else is determined by
the sweep document.

A re-run reads the three files and runs only the points whose id is in none (points that ended
in ``error``, a failure of the run itself rather than a result, are run again). Deleting a row
from points.parquet makes its point run again.

Execution: in this process (``workers=1``), a ``concurrent.futures`` process pool
(``workers=N``, at most one per CPU this process may use that no real-time bench holds:
:meth:`Executor.pool_size`) or a Dask distributed cluster (``scheduler="tcp://HOST:8786"``;
Dask does the scheduling). The same points give the same table on each
(``tests/integration/test_sweep.py``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from brakebench.realtime.process import die_with_parent

from .sweepspec import SweepPoint, SweepSpec, expand

#: (column, type) of the summary part of a row
SUMMARY_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("status", pa.string()),
    ("reason", pa.string()),
    ("duration_s", pa.float64()),
    ("max_gamma_deg", pa.float64()),
    ("stuck_s", pa.float64()),
    ("stuck_moving_s", pa.float64()),
    ("max_penetration_m", pa.float64()),
    ("distance_along_wall_m", pa.float64()),
    ("achieved_rate_hz", pa.float64()),
    ("cycles", pa.int64()),
    ("overruns", pa.int64()),
    ("faults", pa.int64()),
    ("io_errors", pa.int64()),
    ("reference_forces_used", pa.string()),
    ("plant_engine", pa.string()),  #: numerics.plant_engine: the plant step that ran
    ("cycle_engine", pa.string()),  #: numerics.cycle_engine: the control cycle that ran
    ("lockstep_engine", pa.string()),  #: numerics.lockstep_engine: loop or fused
)
HOST_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("host_cpu_s", pa.float64()),
    ("host_wall_s", pa.float64()),
    ("host_pid", pa.int64()),
)
TABLE = "points.parquet"
JOURNAL = "points.jsonl"
OTHER = "points.other.jsonl"


def run_one(task: dict) -> dict:
    """One point (a picklable task: ``point_id``, ``index``, ``inputs``, ``doc``) → its row.
    Never raises: a run that fails gives a row with status ``error`` and the reason."""
    from .inprocess import run_experiment

    row: dict[str, Any] = {"point_id": task["point_id"], "index": task["index"],
                           **task["inputs"]}
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    try:
        engine = task.get("plant_engine", "python")
        r = run_experiment(task["doc"], experiment_id=f"point-{task['point_id']}",
                           emulator_options={"plant_engine": engine},
                           cycle_engine=task.get("cycle_engine", "python"),
                           lockstep_engine=task.get("lockstep_engine", "loop"))
        s = r.summary
        row.update({k: s.get(k) for k, _ in SUMMARY_COLUMNS if k in s})
        row["reference_forces_used"] = ",".join(s.get("reference_forces_used") or [])
        numerics = s.get("numerics") or {}
        row.update(plant_engine=numerics.get("plant_engine"),
                   cycle_engine=numerics.get("cycle_engine"),
                   lockstep_engine=numerics.get("lockstep_engine"))
        row.update(faults=r.loop["faults"], io_errors=r.loop["io_errors"])
    except Exception as exc:  # noqa: BLE001 - one bad point must not end the sweep
        row.update(status="error", reason=f"{type(exc).__name__}: {exc}".splitlines()[0])
    row.update(host_cpu_s=time.process_time() - t_cpu, host_wall_s=time.perf_counter() - t_wall,
               host_pid=os.getpid())
    return row


def run_batch(tasks: list[dict]) -> list[dict]:
    """Several points in one call (one task of the pool or of Dask): their rows, in their
    order (:func:`run_one` each)."""
    return [run_one(t) for t in tasks]


#: at most this many points in one task: a killed sweep loses at most that many finished,
#: not yet journalled points per worker, and the progress bar moves at least that often
MAX_CHUNK = 32
#: a task of several points lasts about this long: the dispatch of a task (about a millisecond
#: on the process pool, a few on Dask) is then under 1 % of it
TASK_TARGET_S = 0.25
#: tasks kept in flight per worker (one running, one waiting: no worker waits for the next)
IN_FLIGHT_PER_WORKER = 2


def chunk_size(point_s: float | None, remaining: int, workers: int) -> int:
    """Points for the next task, from the points still to hand out, the workers and the mean
    wall time of a finished point (``point_s``; None before the first one). One until a
    point has finished, and for points of :data:`TASK_TARGET_S` or longer (batching them
    gains nothing and would leave a worker with a long last task); else enough points for a
    task of about :data:`TASK_TARGET_S` (a point of milliseconds costs as much again in
    dispatch), at most :data:`MAX_CHUNK` and a quarter of a worker's share of the remaining
    points (the last tasks stay small, so the workers finish together)."""
    if point_s is None or remaining <= 0 or workers <= 0:
        return 1
    want = int(TASK_TARGET_S / max(point_s, 1e-6))
    return max(1, min(want, MAX_CHUNK, remaining // (4 * workers)))


def _task(p: SweepPoint, plant_engine: str = "python", cycle_engine: str = "python",
          lockstep_engine: str = "loop") -> dict:
    return {"point_id": p.point_id, "index": p.index, "inputs": p.inputs, "doc": p.doc,
            "plant_engine": plant_engine, "cycle_engine": cycle_engine,
            "lockstep_engine": lockstep_engine}


@dataclass
class SweepResult:
    table: pa.Table
    ran: int  #: points run by this call
    skipped: int  #: points found finished
    wall_s: float
    out_dir: Path
    workers: int | None = 1  #: the processes that ran points (the pool's size; None: Dask)


def _jsonl_rows(path: Path):
    """The rows of a JSON-lines file (none if it is missing; a line cut short by a kill is
    skipped)."""
    if not path.exists():
        return
    for line in path.read_text().splitlines():
        try:
            yield json.loads(line)
        except json.JSONDecodeError:
            continue


def read_finished(out_dir: Path) -> dict[str, dict]:
    """point_id -> row, from points.other.jsonl, points.parquet and the journal (later files
    win)."""
    rows: dict[str, dict] = {r["point_id"]: r for r in _jsonl_rows(out_dir / OTHER)}
    t = out_dir / TABLE
    if t.exists():
        for r in pq.read_table(t).to_pylist():
            rows[r["point_id"]] = r
    rows.update((r["point_id"], r) for r in _jsonl_rows(out_dir / JOURNAL))
    return rows


def _param_type(values: list) -> pa.DataType:
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if vals and all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    if all(isinstance(v, str) for v in vals):
        return pa.string()
    return pa.string()  # mixed or structured values: as JSON text


def _param_value(v: Any, typ: pa.DataType) -> Any:
    if v is None:
        return None
    if typ == pa.float64():
        return float(v)
    if typ == pa.string() and not isinstance(v, str):
        return json.dumps(v, sort_keys=True)
    return v


def build_table(rows: Iterable[dict], names: list[str]) -> pa.Table:
    """The sweep table from rows, in point order, with a stable schema."""
    rows = sorted(rows, key=lambda r: r["index"])
    cols: dict[str, pa.Array] = {
        "point_id": pa.array([r["point_id"] for r in rows], pa.string()),
        "index": pa.array([r["index"] for r in rows], pa.int64()),
    }
    for n in names:
        typ = _param_type([r.get(n) for r in rows])
        cols[n] = pa.array([_param_value(r.get(n), typ) for r in rows], typ)
    for n, typ in SUMMARY_COLUMNS + HOST_COLUMNS:
        vals = [r.get(n) for r in rows]
        if typ == pa.float64():
            vals = [None if v is None else float(v) for v in vals]
        cols[n] = pa.array(vals, typ)
    return pa.table(cols)


def _jsonable(row: dict) -> dict:
    """A row read back from Parquet, as the journal writes rows (NaN stays NaN)."""
    return {k: (v.item() if hasattr(v, "item") else v) for k, v in row.items()}


def _write_table(out_dir: Path, rows: dict[str, dict], names: list[str],
                 wanted: set[str]) -> pa.Table:
    table = build_table([r for pid, r in rows.items() if pid in wanted], names)
    others = [r for pid, r in rows.items() if pid not in wanted]
    if others or (out_dir / OTHER).exists():  # another sweep's rows: kept, never dropped
        tmp = out_dir / (OTHER + ".tmp")
        tmp.write_text("".join(json.dumps(_jsonable(r)) + "\n" for r in others))
        os.replace(tmp, out_dir / OTHER)
    tmp = out_dir / (TABLE + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, out_dir / TABLE)
    (out_dir / JOURNAL).write_text("")  # every journalled row is in the table now
    return table


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int = 1,
              scheduler: str | None = None, progress: bool = True,
              max_points: int | None = None, chunk: int | None = None,
              on_row: Callable[[dict], None] | None = None,
              on_note: Callable[[str], None] | None = None) -> SweepResult:
    """Run the sweep's unfinished points and write the table (see the module docstring).

    ``max_points`` stops after that many new points (what an interrupted run leaves);
    ``on_row`` sees each new row as it finishes; ``on_note`` (default: a line on stderr) is
    told when the pool runs fewer workers than asked for (:meth:`Executor.pool_size`);
    ``chunk``: points per task (default :func:`chunk_size`; the table is the same).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 256:
        raise ValueError(f"workers: must be an integer in [1, 256], got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    points = expand(spec)
    (out / "sweep.json").write_text(json.dumps(
        {"source": spec.source, "mode": spec.mode, "seed": spec.seed, "samples": spec.samples,
         "plant_engine": spec.plant_engine, "cycle_engine": spec.cycle_engine,
         "lockstep_engine": spec.lockstep_engine,
         "parameters": spec.names, "points": len(points), "experiment": spec.experiment},
        indent=1))
    finished = read_finished(out)
    wanted = {p.point_id for p in points}
    todo = [p for p in points
            if p.point_id not in finished or finished[p.point_id].get("status") == "error"]
    skipped = len(points) - len(todo)
    if max_points is not None:
        todo = todo[:max_points]
    t0 = time.perf_counter()
    ex = Executor(workers, scheduler, on_note, chunk=chunk)
    ran, bar = 0, None
    try:
        used = ex.start() if todo else workers  # before the bar: a smaller pool says so
        bar = _bar(len(todo), skipped, progress)
        with (out / JOURNAL).open("a") as journal:
            for row in ex.rows([_task(p, spec.plant_engine, spec.cycle_engine,
                                      spec.lockstep_engine)
                                for p in todo]):
                journal.write(json.dumps(row) + "\n")
                journal.flush()
                finished[row["point_id"]] = row
                ran += 1
                if on_row is not None:
                    on_row(row)
                if bar is not None:
                    bar.update(1)
                    if row.get("status") != "completed":
                        bar.set_postfix_str(f"last: {row.get('status')}", refresh=False)
    finally:
        if bar is not None:
            bar.close()
        ex.close()
        table = _write_table(out, finished, spec.names, wanted)
    return SweepResult(table, ran, skipped, time.perf_counter() - t0, out,
                       None if scheduler is not None else used)


def _bar(total: int, skipped: int, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="pt", desc="sweep", dynamic_ncols=True,
                postfix=f"{skipped} done before" if skipped else None)


class Executor:
    """:func:`run_one` over batches of tasks, on one executor kept open from batch to batch:
    this process (``workers=1``), a ``spawn`` process pool of up to ``workers`` (created at the
    first batch; it starts a worker only when no started one is idle, so a small batch starts
    few) or a Dask client of ``scheduler``. Callers that
    run many small batches (an optimiser's generations) keep the workers' imports and
    compiled code warm. On the pool and on Dask, several points go in one task
    (:func:`run_batch`) when points are short: ``chunk`` of them, or, when ``chunk`` is None,
    :func:`chunk_size` of the points left, the workers and the time the points so far took;
    :data:`IN_FLIGHT_PER_WORKER` tasks per worker are handed out at a time."""

    def __init__(self, workers: int = 1, scheduler: str | None = None,
                 on_note: Callable[[str], None] | None = None, chunk: int | None = None):
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 256:
            raise ValueError(f"workers: must be an integer in [1, 256], got {workers!r}")
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int)
                                  or not 1 <= chunk <= 100_000):
            raise ValueError(f"chunk: must be an integer in [1, 100000], got {chunk!r}")
        self.chunk = chunk
        self.workers = workers
        self.scheduler = scheduler
        self.on_note = on_note if on_note is not None else _note_to_stderr
        self.note: str | None = None  #: why the pool has fewer workers than asked for
        self._pool: ProcessPoolExecutor | None = None
        self._client = None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def pool_size(self) -> int:
        """The workers of the process pool: ``workers``, but at most one per CPU this
        process may use that no real-time bench holds (its workers run on those CPUs, the
        ones this process has: more would share them and take as long). Sets :attr:`note`
        when that is fewer than asked for."""
        from brakebench.realtime.cpus import free_cpus

        cpus, claimed = free_cpus()
        n = min(self.workers, len(cpus))
        if n < self.workers:
            held = (f"; {_cpu_list(claimed)} held by a real-time bench" if claimed else "")
            self.note = (f"--workers {self.workers}: running {n} worker{'s' * (n != 1)}, one "
                         f"per CPU this process may use ({_cpu_list(cpus)}{held})")
        return n

    def start(self) -> int:
        """Start the process pool now (else at the first batch) and say if it is smaller
        than asked for; the number of workers that run points."""
        if self.scheduler is not None or self.workers == 1:
            return self.workers
        if self._pool is None:
            import multiprocessing

            n = self.pool_size()
            if self.note:
                self.on_note(self.note)
            # spawn: a fresh interpreter per worker (forking a process with threads is unsafe)
            ctx = multiprocessing.get_context("spawn")
            # a worker ends with this process, however it ends (a SIGTERM or SIGKILL skips
            # the pool's shutdown, and the worker would run on, orphaned, at full speed)
            self._pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx,
                                             initializer=die_with_parent,
                                             initargs=(os.getpid(),))
        return self._pool._max_workers

    def rows(self, tasks: list[dict]):
        """The rows of ``tasks`` as they finish (a task of several points gives its rows in
        their order; the tasks in the order they finish)."""
        if not tasks:
            return
        if self.scheduler is not None:
            yield from self._on_dask(tasks)
        elif self.workers == 1:
            for t in tasks:
                yield run_one(t)
        else:
            n = self.start()
            pending: set = set()
            batches = _Batches(tasks, n, self.chunk)
            try:
                for batch in batches.take(IN_FLIGHT_PER_WORKER * n):
                    pending.add(self._pool.submit(run_batch, batch))
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        rows = f.result()
                        batches.finished(rows)
                        for batch in batches.take(IN_FLIGHT_PER_WORKER * n - len(pending)):
                            pending.add(self._pool.submit(run_batch, batch))
                        yield from rows
            except BaseException:
                for f in pending:
                    f.cancel()
                raise

    def _on_dask(self, tasks: list[dict]):
        try:
            from dask.distributed import Client
            from dask.distributed import as_completed as dask_completed
        except ImportError as exc:  # pragma: no cover - a main dependency
            raise ValueError(f"--scheduler: dask.distributed is not installed ({exc})"
                             ) from None
        if self._client is None:
            try:
                self._client = Client(self.scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise OSError(f"--scheduler: cannot reach the Dask scheduler at "
                              f"{self.scheduler} ({type(exc).__name__}: {exc})") from None
        # pure=False: each task is its own point (Dask would merge identical-looking calls).
        # Only as_completed holds the pending futures, and it lets go of each one it yields:
        # a future (a task of points) is released when the caller asks for the row after its
        # last one (it has journalled them), so the cluster forgets the result and a lost
        # worker does not recompute points that are done.
        n = max(1, sum(self._client.nthreads().values()))
        batches = _Batches(tasks, n, self.chunk)
        pending = dask_completed()
        in_flight = 0

        def submit(k: int) -> None:
            nonlocal in_flight
            for batch in batches.take(k):
                pending.add(self._client.submit(run_batch, batch, pure=False))
                in_flight += 1
        try:
            submit(IN_FLIGHT_PER_WORKER * n)
            for f in pending:
                rows = f.result()
                in_flight -= 1
                batches.finished(rows)
                submit(IN_FLIGHT_PER_WORKER * n - in_flight)
                yield from rows
                f.release()
                del f
        except BaseException:
            self._client.cancel(list(pending.futures))
            raise


class _Batches:
    """The tasks of one :meth:`Executor.rows` call handed out in order, a batch at a time, its
    size from :func:`chunk_size` (or ``chunk``) and the points finished so far."""

    def __init__(self, tasks: list[dict], workers: int, chunk: int | None):
        self.tasks, self.workers, self.chunk = tasks, workers, chunk
        self.next = 0
        self.wall_s, self.points = 0.0, 0

    def take(self, k: int):
        """Up to ``k`` more batches."""
        for _ in range(max(0, k)):
            left = len(self.tasks) - self.next
            if left <= 0:
                return
            size = self.chunk or chunk_size(self.wall_s / self.points if self.points else None,
                                            left, self.workers)
            yield self.tasks[self.next:self.next + size]
            self.next += size

    def finished(self, rows: list[dict]) -> None:
        for r in rows:
            w = r.get("host_wall_s")
            if isinstance(w, int | float) and math.isfinite(w):
                self.wall_s += w
                self.points += 1


def _note_to_stderr(note: str) -> None:
    import sys

    print(f"brakebench: {note}", file=sys.stderr, flush=True)


def _cpu_list(cpus: set[int]) -> str:
    c = sorted(cpus)
    return ("CPU " if len(c) == 1 else "CPUs ") + ", ".join(map(str, c))


#: loop figures that count the host's late cycles, not the plant's (paced cycles while stopping)
HOST_DEPENDENT = ("overruns",)


def comparable(table: pa.Table) -> pa.Table:
    """The table without its ``host_*`` columns and :data:`HOST_DEPENDENT` (what two runs of
    a sweep must agree on)."""
    return table.drop_columns([n for n, _ in HOST_COLUMNS] + list(HOST_DEPENDENT))


def rate_figures(result: SweepResult) -> dict[str, float]:
    """Points per second and plant seconds per CPU second over the points this call ran."""
    t = result.table
    cpu = [c for c in t.column("host_cpu_s").to_pylist() if c is not None]
    dur = [d for d in t.column("duration_s").to_pylist() if d is not None]
    return {"points_per_s": result.ran / result.wall_s if result.wall_s > 0 else math.nan,
            "plant_s_per_cpu_s": sum(dur) / sum(cpu) if cpu and sum(cpu) > 0 else math.nan}
