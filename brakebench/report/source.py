"""Reading a run for a report: a log directory (``logs/<id>/``) or one log file.

A log directory holds ``meta.json`` (the experiment document) and the telemetry as Parquet,
CSV or Arrow stream segments (:mod:`brakebench.runtime.logwriter`). A single file is a
``telemetry.parquet``/``.csv``/``.arrows`` inside such a directory, or a file downloaded from
the service, whose Parquet schema carries the document under the key ``brakebench``. A file
with no document is reported without its scene.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

LOG_SUFFIXES = (".parquet", ".csv", ".arrows", ".arrow")


def _read_arrow_stream(paths: list[Path]) -> pa.Table:
    from brakebench.runtime.logwriter import read_log

    if len(paths) == 1 and not paths[0].name.startswith("telemetry-"):
        with pa.OSFile(str(paths[0]), "rb") as f:
            return pa.ipc.open_stream(f).read_all()
    return read_log(paths[0].parent)


def table_files(log: Path) -> list[Path]:
    """The files a report of ``log`` is made from (its fingerprint: see :mod:`.cache`)."""
    if log.is_dir():
        pq_ = log / "telemetry.parquet"
        main = [pq_] if pq_.is_file() else sorted(log.glob("telemetry-*.arrows"))
        if not main and (log / "telemetry.csv").is_file():
            main = [log / "telemetry.csv"]
        if not main:
            raise FileNotFoundError(f"{log}: no log here (telemetry.parquet, .csv or "
                                    "telemetry-*.arrows)")
        meta = log / "meta.json"
        return main + ([meta] if meta.is_file() else [])
    if not log.is_file():
        raise FileNotFoundError(f"{log}: no such log file or directory")
    if log.suffix not in LOG_SUFFIXES:
        raise ValueError(f"{log}: not a log (want a log directory or a "
                         f"{', '.join(LOG_SUFFIXES)} file)")
    meta = log.parent / "meta.json"
    return [log] + ([meta] if meta.is_file() else [])


def read_table(log: Path) -> pa.Table:
    files = [p for p in table_files(log) if p.name != "meta.json"]
    p = files[0]
    if p.suffix == ".parquet":
        return pq.read_table(p)
    if p.suffix == ".csv":
        return pacsv.read_csv(p)
    return _read_arrow_stream(files)


def read_meta(log: Path) -> dict[str, Any]:
    """The run's metadata: ``meta.json`` beside the log (the bench's), else the Parquet
    schema's ``brakebench`` entry (the service's download), else ``{}``."""
    d = log if log.is_dir() else log.parent
    if (d / "meta.json").is_file():
        meta = json.loads((d / "meta.json").read_text())
        if (d / "summary.json").is_file():
            meta.setdefault("summary", json.loads((d / "summary.json").read_text()))
        return meta
    if log.is_file() and log.suffix == ".parquet":
        md = pq.read_schema(log).metadata or {}
        if b"brakebench" in md:
            m = json.loads(md[b"brakebench"])
            doc = m.get("run_document") or m.get("document")
            if doc:
                return {"experiment": doc, "summary": m.get("summary"),
                        "id": (m.get("experiment") or {}).get("id")}
    return {}


def run_label(log: Path, meta: dict[str, Any]) -> str:
    exp = meta.get("experiment") or {}
    design = exp.get("design")
    design = design if isinstance(design, str) else (design or {}).get("name", "custom")
    rid = meta.get("id") or (meta.get("summary") or {}).get("id") or (
        log.name if log.is_dir() else log.parent.name)
    rep = meta.get("replay")
    bits = [f"replay ({rep.get('mode')}) of {_short(str(rep.get('of')))}" if rep
            else _short(str(rid))]
    if exp:
        bits.append(f"{Path(str(design)).stem} / {exp.get('controller', '?')}")
    return "\n".join(bits)


def _short(s: str, n: int = 40) -> str:
    """At most ``n`` characters: the start and the end of a long id (its time stamp)."""
    return s if len(s) <= n else s[: n // 2 - 1] + "…" + s[-(n // 2):]


def load_run(log: str | Path, label: str | None = None):
    """A :class:`.figures.Run` from a log directory or file (see the module docstring)."""
    from .figures import Run

    log = Path(log)
    table = read_table(log)
    meta = read_meta(log)
    cols = {name: table.column(name).to_numpy(zero_copy_only=False).astype(float)
            for name in table.column_names}
    if "active" in cols:
        cols["active"] = np.nan_to_num(cols["active"]).astype(np.int64)
    return Run(cols, meta.get("experiment") or {}, label or run_label(log, meta))
