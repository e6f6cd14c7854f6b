"""``brakebench logs query "SQL"``: SQL over every log in a data directory (DuckDB).

* ``logs query SQL [--data-dir DIR] [--csv | --json] [--max-rows N]`` — views ``cycles``
  (every ``DIR/logs/*/telemetry.parquet`` with ``experiment_id``) and ``experiments`` (one row
  per summary); see :mod:`brakebench.runtime.logquery`. Prints an aligned table (at most
  ``--max-rows`` rows, default 50, and says how many it left out), CSV or a JSON array of
  objects. SQL DuckDB refuses: one line, exit 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys


def _fmt(v) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def print_table(cols: list[str], rows: list[tuple], max_rows: int) -> None:
    shown = rows[:max_rows]
    cells = [[_fmt(v) for v in r] for r in shown]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)))
    if len(rows) > len(shown):
        print(f"({len(rows) - len(shown)} more rows; --max-rows, --csv or --json for all)")
    print(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")


def cmd_logs_query(args: argparse.Namespace) -> int:
    from brakebench.runtime.logquery import jsonable, query

    if args.max_rows < 1:
        raise ValueError(f"--max-rows: must be >= 1, got {args.max_rows}")
    cols, rows = query(args.data_dir, args.sql)
    if args.json:
        print(json.dumps([{c: jsonable(v) for c, v in zip(cols, r, strict=True)} for r in rows]))
    elif args.csv:
        w = csv.writer(sys.stdout, lineterminator="\n")
        w.writerow(cols)
        w.writerows([["" if v is None else v for v in r] for r in rows])
    else:
        print_table(cols, rows, args.max_rows)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("logs", help="the experiment logs of a data directory")
    s = p.add_subparsers(dest="logs_command", metavar="COMMAND", required=True,
                         parser_class=type(p))
    q = s.add_parser("query", help="SQL over every log (DuckDB): views cycles, experiments")
    q.add_argument("sql", help='e.g. "SELECT experiment_id, max(x_m) FROM cycles GROUP BY 1"')
    q.add_argument("--data-dir", default="data", help="the data directory (default ./data)")
    fmt = q.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="CSV on stdout")
    fmt.add_argument("--json", action="store_true", help="a JSON array of row objects")
    q.add_argument("--max-rows", type=int, default=50, help="rows in the table (default 50)")
    q.set_defaults(func=cmd_logs_query)
