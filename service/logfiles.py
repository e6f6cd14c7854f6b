"""Finding and (when needed) converting an experiment's full-rate log for download.

The bench process writes the log as Arrow IPC stream files under ``logs/<id>/`` while the run
goes and telemetry.parquet at the end, which replaces them (``BenchClient.log_files``). A
``.csv`` (and a ``.arrow`` from the Parquet or from several segments) is converted on the fly
and streamed: :func:`source_batches`, nothing is written into the log directory. For a run that
did not complete (interrupted by a ``kill -9``, faulted) the service converts whatever was
flushed, marks the result ``complete: false`` and never serves it as complete.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from brakebench.runtime.logread import parquet_batches, stream_batches, without_negative_zero

KINDS = ("csv", "parquet", "arrow", "meta")
_EXT = {"csv": (".csv",), "parquet": (".parquet",), "arrow": (".arrows", ".arrow", ".ipc"),
        "meta": (".json",)}


def locate(log_dir: Path, reported: dict[str, Any] | None) -> dict[str, list[Path]]:
    """Files of each kind: what the bench reported first, then what lies in ``log_dir``."""
    out: dict[str, list[Path]] = {k: [] for k in KINDS}
    for key, val in (reported or {}).items():
        vals = val if isinstance(val, list | tuple) else [val]
        for v in vals:
            if not isinstance(v, str | os.PathLike):
                continue
            p = Path(v)
            for kind in KINDS:
                if kind in key.lower() or p.suffix in _EXT[kind]:
                    if p.is_file() and p not in out[kind]:
                        out[kind].append(p)
                    break
    if log_dir.is_dir():
        for p in sorted(log_dir.rglob("*")):
            if not p.is_file() or p.name.startswith("."):
                continue
            if p.relative_to(log_dir).parts[0] == "report":  # the cached report's figures
                continue
            for kind in KINDS:
                ours = p.name.startswith("download")  # the service's own conversions
                if p.suffix in _EXT[kind] and p not in out[kind] and not ours:
                    out[kind].append(p)
    return out


def read_stream_tables(paths: list[Path]) -> pa.Table | None:
    """Every complete batch of the Arrow IPC stream files, in file order; a torn tail is dropped."""
    schema, batches = stream_batches(paths)
    if schema is None:
        return None
    try:
        return pa.Table.from_batches(batches, schema=schema)
    except pa.ArrowInvalid:
        return pa.Table.from_batches([b for b in batches if b.schema.equals(schema)], schema=schema)


def source_batches(files: dict[str, list[Path]]) -> tuple[pa.Schema, Any] | None:
    """The rows of a log, read piece by piece: its Parquet when there is one (whole: it is
    written to a temporary file and renamed), else its stream segments; None if neither."""
    if files["parquet"]:
        return parquet_batches(files["parquet"][0])
    table = read_stream_tables(files["arrow"])
    if table is None:
        return None
    return table.schema, iter(table.to_batches())


def with_meta(schema: pa.Schema, meta: dict[str, Any]) -> pa.Schema:
    """``schema`` carrying ``meta`` under the key ``brakebench`` (as :func:`convert` does)."""
    md = dict(schema.metadata or {})
    md[b"brakebench"] = json.dumps(meta, default=str).encode()
    return schema.with_metadata(md)


def convert_bytes(table: pa.Table, kind: str, meta: dict[str, Any]) -> bytes:
    """The same as :func:`convert`, in memory (when the disk has no room for a copy)."""
    md = dict(table.schema.metadata or {})
    md[b"brakebench"] = json.dumps(meta, default=str).encode()
    sink = pa.BufferOutputStream()
    if kind == "parquet":
        pq.write_table(table.replace_schema_metadata(md), sink)
    elif kind == "arrow":
        t = table.replace_schema_metadata(md)
        with pa.ipc.new_stream(sink, t.schema) as w:
            w.write_table(t)
    else:
        pacsv.write_csv(table, sink)
    return sink.getvalue().to_pybytes()


def convert(table: pa.Table, kind: str, dest: Path, meta: dict[str, Any]) -> Path:
    """Write ``table`` as ``kind`` (csv|parquet|arrow) to ``dest`` atomically (temp + rename)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".download-", dir=dest.parent)
    os.close(fd)
    try:
        md = dict(table.schema.metadata or {})
        md[b"brakebench"] = json.dumps(meta, default=str).encode()
        if kind == "parquet":
            pq.write_table(table.replace_schema_metadata(md), tmp)
        elif kind == "arrow":  # one IPC stream from all segments
            t = table.replace_schema_metadata(md)
            with pa.OSFile(tmp, "wb") as f, pa.ipc.new_stream(f, t.schema) as w:
                w.write_table(t)
        else:
            pacsv.write_csv(without_negative_zero(table), tmp)
        os.replace(tmp, dest)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dest
