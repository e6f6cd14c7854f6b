"""``brakebench report`` — the figures of finished experiments (paper Figs. 13–16).

* ``report ID|LOG [ID|LOG ...] --out DIR [--data-dir DIR]`` — one source: its report (drawn,
  or taken from the cache beside the log when the log has not changed) copied to ``DIR``;
  two to four: one figure per kind with the runs side by side on the same axes
  (``DIR/compare-*.png``). A source is a log directory, a log file (.parquet, .csv, .arrows)
  or the id of an experiment of the service whose data directory is ``--data-dir`` (default:
  ``$BRAKEBENCH_DATA_DIR``, else ``./data``, as ``brakebench serve``). Prints the PNG paths.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sqlite3
from pathlib import Path

DATA_DIR_ENV = "BRAKEBENCH_DATA_DIR"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}$")


def data_dir(arg: str | None) -> Path:
    return Path(arg or os.environ.get(DATA_DIR_ENV) or "data")


def resolve_source(src: str, data: Path) -> Path:
    """A log path for ``src``: the path itself, else the experiment ``src`` of the service's
    data directory ``data`` (its status checked in the store when there is one)."""
    p = Path(src)
    if p.exists():
        return p
    if not _ID.match(src):
        raise FileNotFoundError(f"{src}: no such log file, directory or experiment id")
    db = data / "brakebench.sqlite3"
    if db.is_file():
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            row = con.execute("SELECT status FROM experiments WHERE id=?", (src,)).fetchone()
        finally:
            con.close()
        if row is not None and row[0] in ("queued", "running"):
            raise ValueError(f"{src}: experiment is {row[0]}; a report needs a finished run")
    log = data / "logs" / src
    if log.is_dir():
        return log
    raise FileNotFoundError(f"{src}: no such log file, directory or experiment id "
                            f"(looked in {log})")


def cmd_report(args: argparse.Namespace) -> int:
    from brakebench.report.cache import ensure_report, report_dir, side_by_side
    from brakebench.report.figures import MAX_RUNS  # matplotlib: only when figures are drawn

    if not 1 <= len(args.sources) <= MAX_RUNS:
        raise ValueError(f"report: give 1 to {MAX_RUNS} logs or ids (side by side), got "
                         f"{len(args.sources)}")
    data = data_dir(args.data_dir)
    logs = [resolve_source(s, data) for s in args.sources]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if len(logs) == 1:
        idx, cached = ensure_report(logs[0])
        src = report_dir(logs[0])
        paths = []
        for f in idx["figures"]:
            dest = out / f["file"]
            if (src / f["file"]).resolve() != dest.resolve():
                shutil.copyfile(src / f["file"], dest)
            paths.append(dest)
        note = "cached" if cached else "drawn"
    else:
        paths = side_by_side(logs, out)
        note = f"{len(logs)} runs side by side"
    for p in paths:
        print(p)
    print(f"brakebench: report {note}: {len(paths)} figures in {out}", file=__import__(
        "sys").stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="figures of finished experiments (paper Figs. 13-16)")
    p.add_argument("sources", nargs="+", metavar="ID|LOG",
                   help="experiment id, log directory or log file; 2-4 side by side")
    p.add_argument("--out", required=True, help="directory for the PNG files")
    p.add_argument("--data-dir", help=f"the service's data directory for ids (default "
                                      f"${DATA_DIR_ENV}, else ./data)")
    p.set_defaults(func=cmd_report)
