"""Full-rate experiment logs: Arrow IPC stream segments while the run goes, Parquet at the end.

Layout of one experiment (``data_dir/logs/<experiment_id>/``)::

    meta.json                 experiment document, columns, rate, mode (written at start)
    telemetry-0000.arrows     while the run goes: Arrow IPC *stream* segments, one record batch
    telemetry-0001.arrows     per flush (~0.25 s), a new segment every ``segment_rows`` rows
    summary.json              the experiment summary (written at the end)
    telemetry.parquet         written at the end (:func:`finalize`); the segments are then removed
    telemetry.csv             only on request (:func:`write_csv`: ``--csv``); the service
                              converts a ``.csv`` download on the fly (:func:`csv_chunks`)

The loop thread only copies a row into a preallocated numpy chunk (:meth:`LogWriter.row`, or
a block of rows at once: :meth:`LogWriter.rows`); a writer thread turns chunks into record
batches and flushes them to the OS. If the process is killed, every batch flushed so far stays
readable: :func:`read_log` reads each segment batch by batch and stops at a truncated tail.
That is why the segments exist (a Parquet file is unreadable until its footer is written at
the end); once telemetry.parquet is whole on disk (written to a temporary file, synced,
renamed) it holds every row and the segments go, so a finished log is stored once.
"""

from __future__ import annotations

import errno
import json
import math
import os
import struct
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from brakebench.control.loopstate import LOG_CODES, LOG_DICTIONARY

#: Columns stored as integers (everything else is float64).
INT_COLUMNS = {"cycle", "state", "active", "pfc", "slip_bits", "mode"}
CHUNK_ROWS = 2048
PARQUET = "telemetry.parquet"
CSV = "telemetry.csv"
#: rows per batch when a finished log is read back in pieces (a CSV or Arrow download)
READ_BATCH_ROWS = 65_536
#: errnos that mean "no room": the disk or the quota is full, or the file size limit is hit
_NO_ROOM = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def describe_write_error(exc: BaseException) -> str:
    """``disk full (…)`` when the error means no room (pyarrow keeps the errno only in its
    message), else ``log write failed (…)``."""
    msg = f"{type(exc).__name__}: {exc}"
    no = getattr(exc, "errno", None)
    text = str(exc).lower()
    if no in _NO_ROOM or "no space left" in text or "[errno 28]" in text or \
            "file too large" in text or "disk quota" in text:
        return f"disk full ({msg})"
    return f"log write failed ({msg})"


def _schema(columns) -> pa.Schema:
    return pa.schema([(c, pa.int64() if c in INT_COLUMNS else pa.float64()) for c in columns])


class LogWriter:
    """A :class:`brakebench.control.loop.LogSink` writing under ``data_dir/logs``."""

    def __init__(self, data_dir: str | Path, flush_interval_s: float = 0.25,
                 segment_rows: int = 60_000):
        self.root = Path(data_dir) / "logs"
        self.root.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = flush_interval_s
        self.segment_rows = segment_rows
        self._lock = threading.Lock()
        self._jobs: deque = deque()  # ("begin", dir, cols) | ("chunk", array) | ("end", summary)
        self._chunk: np.ndarray | None = None
        self._n = 0
        self._ncols = 0
        self._wake = threading.Event()
        self._quit = False
        self._idle = threading.Event()
        self._idle.set()
        #: why the running experiment's log cannot be written (the loop faults the run on it)
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="brakebench-log", daemon=True)
        self._thread.start()

    @staticmethod
    def _warm_up() -> None:
        """The first IPC write loads pyarrow machinery (~0.5 s): do it before any experiment."""
        sch = _schema(["cycle", "t_s"])
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, sch) as wr:
            wr.write_batch(pa.record_batch([pa.array([0]), pa.array([0.0])], schema=sch))

    # -- LogSink (called from the loop thread: cheap)
    def begin(self, experiment_id: str, meta: dict) -> str:
        d = self.root / experiment_id
        cols = list(meta["columns"])
        self._ncols = len(cols)
        # one C call stores a row's floats in the chunk (numpy's item-by-item assignment cost
        # 4.4-5.4 µs a row warm, this 2.5-3.6); the same float64 bits
        self._pack_row = struct.Struct(f"={self._ncols}d").pack_into
        self._row_bytes = 8 * self._ncols
        with self._lock:
            self._chunk = np.empty((CHUNK_ROWS, self._ncols))
            self._n = 0
            self.error = None
            self._idle.clear()
            self._jobs.append(("begin", d, cols, meta))
        self._wake.set()
        return str(d)

    def row(self, values: tuple) -> None:
        with self._lock:
            c = self._chunk
            if c is None:
                return
            try:
                self._pack_row(c, self._n * self._row_bytes, *values)
            except (struct.error, TypeError, OverflowError):  # numpy says what is wrong
                c[self._n] = values
            self._n += 1
            if self._n == CHUNK_ROWS:
                self._jobs.append(("chunk", c))
                self._chunk = np.empty((CHUNK_ROWS, self._ncols))
                self._n = 0

    def rows(self, block) -> None:
        """Append a block of rows at once: an ``(n, columns)`` array of float64 in the
        columns' order of :meth:`begin` (integer columns as whole floats, as :meth:`row`
        stores them), e.g. a compiled engine's preallocated log arrays. Copied: the caller
        may reuse ``block``. It follows the rows given before it, and is one record batch."""
        arr = np.array(block, dtype=np.float64, copy=True, order="C")
        if arr.ndim != 2 or arr.shape[1] != self._ncols:
            raise ValueError(f"rows: want an (n, {self._ncols}) array, got shape {arr.shape}")
        with self._lock:
            if self._chunk is None or not arr.shape[0]:
                return
            if self._n:
                self._jobs.append(("chunk", self._chunk[: self._n].copy()))
                self._n = 0
            self._jobs.append(("chunk", arr))

    def end(self, summary: dict) -> None:
        with self._lock:
            if self._chunk is not None and self._n:
                self._jobs.append(("chunk", self._chunk[: self._n].copy()))
            self._chunk = None
            self._n = 0
            self._jobs.append(("end", summary))
        self._wake.set()

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Block until every finished experiment's files are written (tests, shutdown)."""
        return self._idle.wait(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        self.wait_idle(timeout_s)
        self._quit = True
        self._wake.set()
        self._thread.join(timeout_s)

    # -- writer thread
    def _run(self) -> None:
        state: dict[str, Any] = {}
        self._warm_up()
        while True:
            self._wake.wait(self.flush_interval_s)
            self._wake.clear()
            with self._lock:
                jobs = list(self._jobs)
                self._jobs.clear()
                partial = None
                if self._chunk is not None and self._n:
                    # flush what the running experiment has so far
                    partial = self._chunk[: self._n].copy()
                    self._chunk = np.empty((CHUNK_ROWS, self._ncols))
                    self._n = 0
            if partial is not None:
                jobs.append(("chunk", partial))
            for job in jobs:
                try:
                    self._do(job, state)
                except Exception as exc:  # keep logging other experiments; report in summary
                    why = describe_write_error(exc)
                    if job[0] == "end":  # the run is over whatever happened to its files
                        state.clear()
                        self._idle.set()
                    else:
                        state["error"] = why
                        if state.get("dir"):
                            self.error = why  # read by the loop: faults the run at once
            if not jobs and not state.get("dir"):
                self._idle.set()
            if self._quit and not self._jobs:
                if state.get("writer") is not None:
                    try:
                        _close_segment(state)
                    except Exception:  # noqa: BLE001 - no room: the stream ends at its last batch
                        _cut_torn_tail(state)
                return

    def _do(self, job, state: dict) -> None:
        kind = job[0]
        if kind == "begin":
            _, d, cols, meta = job
            state.clear()
            state.update(dir=d, cols=cols, schema=_schema(cols), seg=0, seg_rows=0, writer=None,
                         sink=None, error=None)
            d.mkdir(parents=True, exist_ok=True)
            _write_json(d / "meta.json", meta)
        elif kind == "chunk":
            if not state.get("dir") or state.get("error"):
                return  # no room: later rows are dropped, what reached the disk stays readable
            arr = job[1]
            if state["writer"] is None or state["seg_rows"] >= self.segment_rows:
                self._open_segment(state)
            schema = state["schema"]
            cols = [pa.array(arr[:, j].astype(np.int64) if f.type == pa.int64() else arr[:, j])
                    for j, f in enumerate(schema)]
            try:
                state["writer"].write_batch(pa.record_batch(cols, schema=schema))
                state["sink"].flush()
            except BaseException:
                _cut_torn_tail(state)
                raise
            state["good"] = state["sink"].tell()  # the stream is whole up to here
            state["seg_rows"] += arr.shape[0]
        elif kind == "end":
            summary = job[1]
            d = state.get("dir")
            if d is None:
                return
            try:
                if state.get("writer") is not None:
                    try:
                        _close_segment(state)
                    except Exception as exc:  # no room for the end-of-stream marker
                        _cut_torn_tail(state)
                        state["error"] = state.get("error") or describe_write_error(exc)
                if state.get("error"):
                    summary = {**summary, "log_error": state["error"]}
                _write_json(d / "summary.json", summary)
                if not state.get("error"):
                    finalize(d)  # a full disk has no room for the conversions either: the
                    # service converts the flushed segments on download (a partial log)
            finally:
                state.clear()
                self._idle.set()

    def _open_segment(self, state: dict) -> None:
        try:
            if state.get("writer") is not None:
                _close_segment(state)
                state["seg"] += 1
            path = state["dir"] / f"telemetry-{state['seg']:04d}.arrows"
            state["path"], state["good"] = path, 0
            state["sink"] = pa.OSFile(str(path), "wb")
            state["writer"] = pa.ipc.new_stream(state["sink"], state["schema"])
            state["good"] = state["sink"].tell()  # the schema: an empty stream
        except BaseException:
            _cut_torn_tail(state)
            raise
        state["seg_rows"] = 0


#: an Arrow IPC stream's end-of-stream marker (continuation token, zero length)
_EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"


def _close_segment(state: dict) -> None:
    """End the segment's stream (its end-of-stream marker) and close the file."""
    writer, sink = state["writer"], state["sink"]
    try:
        writer.close()
    finally:
        sink.close()
    state["writer"] = state["sink"] = None


def _cut_torn_tail(state: dict) -> None:
    """After a failed write (a full disk): the segment ends at its last whole batch, so that
    pyarrow's plain stream reader reads it to the end; with an end-of-stream marker when
    there is room for one (a stream without it reads the same). A segment that has not even
    its schema is removed. The writer is dropped: the run's later rows are not written."""
    sink = state.get("sink")
    state["writer"] = state["sink"] = None
    if sink is not None:
        try:
            sink.close()
        except Exception:  # noqa: BLE001 - the file is cut below whatever it says
            pass
    path, good = state.get("path"), state.get("good", 0)
    if path is None:
        return
    try:
        if good <= 0:
            path.unlink(missing_ok=True)
            return
        os.truncate(path, good)
        try:
            with open(path, "ab") as f:
                f.write(_EOS)
        except OSError:
            os.truncate(path, good)
    except OSError:
        pass  # read_log still stops at a torn tail


def _write_json(path: Path, obj: Any) -> None:
    """Write a small JSON file whole or not at all (a temporary file renamed over it), so a
    reader on another thread or process never sees half of it; a write that fails (a full
    disk) leaves neither."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=1, default=str))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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


def _read_segments(d: Path) -> pa.Table:
    batches = []
    schema = None
    for seg in segments(d):
        try:
            with pa.OSFile(str(seg), "rb") as f:
                reader = pa.ipc.open_stream(f)
                schema = reader.schema
                while True:
                    try:
                        batches.append(reader.read_next_batch())
                    except StopIteration:
                        break
                    except (pa.ArrowInvalid, OSError):
                        break  # a batch cut short by a kill: keep what came before
        except (pa.ArrowInvalid, OSError):
            continue  # the process died before the segment's schema was flushed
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


def finalize(log_dir: str | Path, *, csv: bool = False) -> dict[str, Any]:
    """Write telemetry.parquet from the stream segments (with :func:`dictionary_metadata`
    under the schema key ``brakebench``; NULL where :data:`UNDEFINED_AS_NULL` columns are
    NaN), then remove the segments; with ``csv`` also telemetry.csv (:func:`write_csv`).
    A log already finalized keeps its Parquet. Returns :func:`log_files`."""
    d = Path(log_dir)
    segs = segments(d)
    if segs or not (d / PARQUET).is_file():
        table = _read_segments(d)
        md = {**(table.schema.metadata or {}),
              b"brakebench": json.dumps(dictionary_metadata()).encode()}
        _replace_file(d / PARQUET, lambda tmp: pq.write_table(
            undefined_as_null(table).replace_schema_metadata(md), tmp))
        for s in segs:  # every row they held is in the Parquet now
            s.unlink(missing_ok=True)
    if csv:
        write_csv(d)
    return log_files(d)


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
