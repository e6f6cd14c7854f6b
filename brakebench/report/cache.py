"""Reports cached beside their logs: PNG files and an ``index.json``.

A log directory's report lives in ``<dir>/report/``, a single log file's in
``<file>.report/``. ``index.json`` names the figures and records the fingerprint (size and
modification time in ns) of every file the report was drawn from; a report whose fingerprint
no longer matches the log is drawn again. Reports of several runs side by side are not
cached (they are written where the caller asks).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .source import table_files

#: bumped when the figures change, so that old cached reports are drawn again
REPORT_VERSION = 3
INDEX = "index.json"


def report_dir(log: str | Path) -> Path:
    log = Path(log)
    return log / "report" if log.is_dir() else log.with_name(log.name + ".report")


def fingerprint(log: str | Path) -> dict[str, list[int]]:
    out = {}
    for p in table_files(Path(log)):
        st = p.stat()
        out[p.name] = [st.st_size, st.st_mtime_ns]
    return out


def cached_index(log: str | Path) -> dict[str, Any] | None:
    """The cached report's index if it is current for ``log``, else None."""
    idx = report_dir(log) / INDEX
    try:
        data = json.loads(idx.read_text())
    except (OSError, ValueError):
        return None
    if data.get("version") != REPORT_VERSION or data.get("source") != fingerprint(log):
        return None
    if not all((idx.parent / f["file"]).is_file() for f in data.get("figures", [])):
        return None
    return data


def write_figures(figures: dict, out_dir: Path, prefix: str = "") -> list[dict[str, str]]:
    from .figures import FIGURES

    out_dir.mkdir(parents=True, exist_ok=True)
    listed = []
    for name, fig in figures.items():
        path = out_dir / f"{prefix}{name}.png"
        tmp = path.with_name(path.name + ".tmp")
        fig.savefig(tmp, format="png", bbox_inches="tight", pad_inches=0.1)
        os.replace(tmp, path)  # a reader never sees half a PNG
        listed.append({"name": name, "title": FIGURES[name], "file": path.name})
    return listed


def ensure_report(log: str | Path) -> tuple[dict[str, Any], bool]:
    """The report of one run (drawn unless cached and current) and whether it was cached."""
    log = Path(log)
    idx = cached_index(log)
    if idx is not None:
        return idx, True
    from .figures import report_figures
    from .source import load_run

    source = fingerprint(log)
    run = load_run(log)
    d = report_dir(log)
    figures = write_figures(report_figures([run]), d)
    data = {"version": REPORT_VERSION, "source": source, "label": run.label,
            "figures": figures}
    tmp = d / (INDEX + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, d / INDEX)
    return data, False


def side_by_side(logs: list[str | Path], out_dir: str | Path) -> list[Path]:
    """One figure per kind with the runs of ``logs`` side by side; the PNG paths."""
    from .figures import report_figures
    from .source import load_run

    runs = [load_run(p) for p in logs]
    out = Path(out_dir)
    listed = write_figures(report_figures(runs), out, prefix="compare-")
    return [out / f["file"] for f in listed]


def report_index(log: str) -> dict[str, Any]:
    """:func:`ensure_report` as one JSON-able answer (the service's worker process calls it)."""
    idx, cached = ensure_report(log)
    return {**idx, "cached": cached}
