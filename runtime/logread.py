"""Reading experiment logs back, and their exports: the rows of a log (its Parquet, or the
Arrow stream segments of a run still going or killed), the batches of a download, the CSV.

The layout is :mod:`brakebench.runtime.logwriter`'s, which writes the logs (and re-exports
these names).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from brakebench.control.loopstate import LOG_CODES, LOG_DICTIONARY

#: Columns stored as integers (everything else is float64).
INT_COLUMNS = {"cycle", "state", "active", "pfc", "slip_bits", "mode"}
PARQUET = "telemetry.parquet"
CSV = "telemetry.csv"
#: rows per batch when a finished log is read back in pieces (a CSV or Arrow download)
READ_BATCH_ROWS = 65_536

def _schema(columns) -> pa.Schema:
    return pa.schema([(c, pa.int64() if c in INT_COLUMNS else pa.float64()) for c in columns])


def segments(log_dir: str | Path) -> list[Path]:
    """The Arrow stream segments of a log, in order (none once it is finalized)."""
    return sorted(Path(log_dir).glob("telemetry-*.arrows"))


def read_log(log_dir: str | Path) -> pa.Table:
    """The log's rows: telemetry.parquet when it is there (NaN where it has NULL:
    :func:`null_as_nan`), else every batch of the segments that reached the disk (tolerates
    a truncated last one). The same table either way, without schema metadata."""
    d = Path(log_dir)
    if (d / PARQUET).is_file():
        return null_as_nan(pq.read_table(d / PARQUET)).replace_schema_metadata(None)
    return _read_segments(d)


def stream_batches(paths) -> tuple[pa.Schema | None, list[pa.RecordBatch]]:
    """Every complete batch of the Arrow IPC stream files ``paths``, in file order, and the
    first file's schema (None if no file had one): a batch cut short by a kill, and what
    follows it in that file, are dropped; a file whose schema never reached the disk is
    skipped."""
    batches: list[pa.RecordBatch] = []
    schema = None
    for p in paths:
        try:
            with pa.OSFile(str(p), "rb") as f:
                reader = pa.ipc.open_stream(f)
                schema = schema or reader.schema
                while True:
                    try:
                        batches.append(reader.read_next_batch())
                    except StopIteration:
                        break
        except (pa.ArrowInvalid, OSError):
            continue  # torn at the end (killed mid-write): keep what was read before
    return schema, batches


def _read_segments(d: Path) -> pa.Table:
    schema, batches = stream_batches(segments(d))
    if schema is None:
        meta = d / "meta.json"
        cols = json.loads(meta.read_text())["columns"] if meta.exists() else []
        schema = _schema(cols)
    return pa.Table.from_batches(batches, schema=schema)


def dictionary_metadata() -> dict[str, Any]:
    """What a log file says about itself: each column's unit and meaning, and the integer
    columns' codes (``brakebench.control.loopstate.LOG_DICTIONARY``, ``LOG_CODES``)."""
    return {"columns": {name: {"unit": unit, "meaning": meaning}
                        for name, unit, meaning in LOG_DICTIONARY},
            "codes": LOG_CODES}


def without_negative_zero(table: pa.Table | pa.RecordBatch) -> pa.Table | pa.RecordBatch:
    """Float columns with -0.0 turned into 0.0 (x + 0.0; NaN stays NaN): a CSV reader sees a
    sign where there is none otherwise, as in ``-0``. Parquet and Arrow keep the exact bits."""
    cols = [pc.add(c, 0.0) if pa.types.is_floating(c.type) else c for c in table.columns]
    return type(table).from_arrays(cols, schema=table.schema)


#: columns that are NaN where they are undefined (``LOG_DICTIONARY``): NULL in
#: telemetry.parquet. SQL aggregates skip NULL (``avg`` over a NaN is NaN), and a float
#: column's Parquet statistics leave NaN out, so an engine that trusts them (DuckDB) finds no
#: NaN in it: ``isnan(gamma_rad)`` was false on every row.
UNDEFINED_AS_NULL = ("gamma_rad",)


def undefined_as_null(table: pa.Table) -> pa.Table:
    """``table`` with NULL for NaN in the :data:`UNDEFINED_AS_NULL` columns (a reader that
    turns NULL into NaN, pandas or ``to_numpy``, sees the same values)."""
    for name in UNDEFINED_AS_NULL:
        if name in table.column_names:
            i = table.column_names.index(name)
            c = table.column(i)
            table = table.set_column(i, table.field(i),
                                     pc.if_else(pc.is_nan(c), pa.scalar(None, c.type), c))
    return table


def null_as_nan(table: pa.Table | pa.RecordBatch) -> pa.Table | pa.RecordBatch:
    """The inverse of :func:`undefined_as_null`: NaN for NULL in float columns (what the
    stream segments held; a log's columns have no other NULL)."""
    if not any(c.null_count for c in table.columns):
        return table
    cols = [pc.fill_null(c, math.nan) if c.null_count and pa.types.is_floating(c.type) else c
            for c in table.columns]
    return type(table).from_arrays(cols, schema=table.schema)


def _replace_file(path: Path, write) -> None:
    """``write(tmp)`` then rename ``tmp`` over ``path`` after an fsync: the file is whole or
    not there (a kill or a full disk leaves neither it nor the temporary file)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def log_batches(log_dir: str | Path) -> tuple[pa.Schema, Any]:
    """The log's schema and an iterator over its record batches, read piece by piece:
    telemetry.parquet (NaN for NULL) when it is there, else the segments (up to a torn tail).
    What :func:`read_log` returns, without holding all of it in memory."""
    d = Path(log_dir)
    if (d / PARQUET).is_file():
        return parquet_batches(d / PARQUET)
    t = _read_segments(d)
    return t.schema, iter(t.to_batches())


def parquet_batches(path: str | Path) -> tuple[pa.Schema, Any]:
    """A log Parquet file's schema (without metadata) and an iterator over its record
    batches of :data:`READ_BATCH_ROWS` rows, NaN for NULL (:func:`null_as_nan`)."""
    f = pq.ParquetFile(path)
    schema = f.schema_arrow.remove_metadata()

    def batches():
        for b in f.iter_batches(batch_size=READ_BATCH_ROWS):
            yield null_as_nan(b).replace_schema_metadata(None)
    return schema, batches()


class _Chunks:
    """A file-like sink that keeps what is written until :meth:`take`."""

    closed = False

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def write(self, b) -> int:
        self.parts.append(bytes(b))
        return len(b)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True

    def take(self) -> bytes:
        out = b"".join(self.parts)
        self.parts.clear()
        return out


def arrow_chunks(schema: pa.Schema, batches) -> Any:
    """``batches`` as one Arrow IPC stream (``schema`` first, its metadata kept), an iterator
    of byte strings: a download streams it, nothing is written to disk."""
    sink = _Chunks()
    w = pa.ipc.new_stream(sink, schema)
    yield sink.take()
    for b in batches:
        w.write_batch(b.replace_schema_metadata(schema.metadata))
        yield sink.take()
    w.close()
    yield sink.take()


def csv_chunks(schema: pa.Schema, batches) -> Any:
    """The CSV text of ``batches`` (a header line, then the rows; no ``-0``:
    :func:`without_negative_zero`) as an iterator of byte strings, one per batch: a download
    streams it, nothing is written to disk. The same bytes as the CSV of the whole table."""
    sink = _Chunks()
    w = pacsv.CSVWriter(sink, schema)
    for b in batches:
        w.write_batch(without_negative_zero(b))
        if chunk := sink.take():
            yield chunk
    w.close()
    if chunk := sink.take():
        yield chunk


def write_csv(log_dir: str | Path) -> Path:
    """Write telemetry.csv beside the log's Parquet (or from its segments), piece by piece
    (``brakebench run --csv``); the path."""
    d = Path(log_dir)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            for chunk in csv_chunks(*log_batches(d)):
                f.write(chunk)
    _replace_file(d / CSV, write)
    return d / CSV


def log_files(log_dir: str | Path) -> dict[str, Any]:
    d = Path(log_dir)
    out: dict[str, Any] = {"dir": str(d), "arrow": [str(p) for p in segments(d)]}
    for key, name in (("parquet", PARQUET), ("csv", CSV),
                      ("meta", "meta.json"), ("summary", "summary.json")):
        p = d / name
        out[key] = str(p) if p.exists() else None
    return out


def wait_for_file(path: Path, timeout_s: float) -> bool:
    t = time.monotonic() + timeout_s
    while time.monotonic() < t:
        if path.exists():
            return True
        time.sleep(0.02)
    return path.exists()
