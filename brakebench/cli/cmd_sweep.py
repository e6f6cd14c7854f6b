"""``brakebench sweep SPEC.json``: many lockstep experiments, one table row per point.

* ``sweep SPEC.json [--out DIR] [--workers N | --scheduler tcp://HOST:8786]
  [--plot SUMMARY:INPUT[,INPUT2]]... [--no-progress] [--json]`` — runs the points of the
  sweep document (:mod:`brakebench.runtime.sweepspec`) that ``DIR`` does not hold yet, each an
  in-process lockstep experiment, and writes ``DIR/points.parquet``
  (:mod:`brakebench.runtime.sweep`); default ``DIR`` is the sweep file's name with ``.sweep``
  for ``.json``. ``--plot`` draws a summary column against one or two inputs into
  ``DIR/plot-….png`` (:func:`brakebench.cli.plots.sweep_figure`: one line per combination of
  the other parameters, the mean over repeats, a log axis for a logspace parameter). Exit 0
  when every point ran (completed or faulted: both are results), 1 when a point ended in
  ``error``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from brakebench.control.model.enums import LOCKSTEP_ENGINES

if TYPE_CHECKING:  # pyarrow is imported where a table is read (brakebench --help does not)
    import pyarrow as pa


def parse_plot(spec: str, table: pa.Table) -> tuple[str, list[str]]:
    """``SUMMARY:INPUT[,INPUT2]`` → (column, [inputs]); one-line ValueError naming --plot."""
    y, sep, xs = spec.partition(":")
    inputs = [x for x in xs.split(",") if x]
    if not sep or not y or not 1 <= len(inputs) <= 2:
        raise ValueError(f"--plot: need SUMMARY:INPUT or SUMMARY:INPUT,INPUT2, got {spec!r}")
    for c in (y, *inputs):
        if c not in table.column_names:
            raise ValueError(f"--plot: no column {c!r} in the sweep table; columns: "
                             f"{', '.join(table.column_names)}")
    return y, inputs


def plot_file_name(y: str, inputs: list[str]) -> str:
    safe = lambda s: re.sub(r"[^A-Za-z0-9_.+-]", "_", s)  # noqa: E731
    return f"plot-{safe(y)}-vs-{'-'.join(safe(x) for x in inputs)}.png"


def default_out(spec_path: str) -> Path:
    p = Path(spec_path)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + ".sweep")


def check_executor_flags(workers: int | None, scheduler: str | None) -> None:
    """``--workers`` / ``--scheduler`` (sweeps and the simulated optimisation): one
    ``ValueError`` naming the flag."""
    if scheduler is not None:
        if workers not in (None, 1):
            raise ValueError("--scheduler: the Dask cluster sets the parallelism; leave out "
                             "--workers")
        if not re.match(r"^(tcp|tls|inproc)://[^\s]+$", scheduler):
            raise ValueError(f"--scheduler: need tcp://HOST:PORT, got {scheduler!r}")


def cmd_sweep(args: argparse.Namespace) -> int:
    from brakebench.runtime.sweep import rate_figures, run_sweep
    from brakebench.runtime.sweepspec import load_sweep

    check_executor_flags(args.workers, args.scheduler)
    spec = load_sweep(args.spec)
    if args.lockstep_engine is not None:  # the command line wins over the sweep file
        from dataclasses import replace

        spec = replace(spec, lockstep_engine=args.lockstep_engine)
    out = Path(args.out) if args.out else default_out(args.spec)
    progress = not args.no_progress and not args.json
    result = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler,
                       progress=progress)
    plots = []
    for p in args.plot or []:
        y, inputs = parse_plot(p, result.table)
        from brakebench.cli.plots import plot_sweep

        log = {q.path for q in spec.parameters if q.kind in ("logspace", "loguniform")}
        plots.append(str(plot_sweep(result.table, y, inputs, out / plot_file_name(y, inputs),
                                    parameters=spec.names, log=log)))
    statuses = result.table.column("status").to_pylist()
    counts = {s: statuses.count(s) for s in sorted({str(s) for s in statuses})}
    figs = rate_figures(result)
    report = {"table": str(out / "points.parquet"), "points": result.table.num_rows,
              "ran": result.ran, "skipped": result.skipped, "wall_s": result.wall_s,
              "workers": result.workers,
              "points_per_s": figs["points_per_s"] if result.ran else None,
              "status": counts, "plots": plots}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"sweep: {result.table.num_rows} points in {report['table']} ({result.ran} run "
              f"in {result.wall_s:.1f} s, {result.skipped} done before); status "
              + ", ".join(f"{k} {v}" for k, v in counts.items()))
        for p in plots:
            print(f"plot: {p}")
    if counts.get("error"):
        first = next(r for r in result.table.to_pylist() if r["status"] == "error")
        print(f"brakebench: {counts['error']} point(s) failed; first: point {first['index']}: "
              f"{first['reason']}", file=sys.stderr)
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a grid or random sample of lockstep experiments "
                                     "into a Parquet table")
    p.add_argument("spec", help="sweep document (JSON; see docs/guide/sweeps.md)")
    p.add_argument("--out", help="output directory (default: SPEC without .json, plus .sweep)")
    p.add_argument("--workers", type=int, default=1,
                   help="local worker processes (default 1: in this process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the points on this Dask distributed scheduler instead")
    p.add_argument("--plot", action="append", metavar="SUMMARY:INPUT[,INPUT2]",
                   help="plot a summary column against one or two inputs (repeatable)")
    p.add_argument("--lockstep-engine", choices=LOCKSTEP_ENGINES, default=None,
                   help="loop or fused (the whole cycle compiled, one call per block of "
                        "cycles; default: the sweep file's lockstep_engine, else loop)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_sweep)
