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
import os
import struct
import threading
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# the readers and exports live in logread; their names are importable from here as well
from .logread import (
    CSV,
    INT_COLUMNS,
    PARQUET,
    READ_BATCH_ROWS,
    UNDEFINED_AS_NULL,
    _read_segments,
    _replace_file,
    _schema,
    arrow_chunks,
    csv_chunks,
    dictionary_metadata,
    log_batches,
    log_files,
    null_as_nan,
    parquet_batches,
    read_log,
    segments,
    undefined_as_null,
    wait_for_file,
    without_negative_zero,
    write_csv,
)

__all__ = ["CHUNK_ROWS", "CSV", "INT_COLUMNS", "PARQUET", "READ_BATCH_ROWS", "UNDEFINED_AS_NULL",
           "LogWriter", "arrow_chunks", "csv_chunks", "describe_write_error",
           "dictionary_metadata", "finalize", "log_batches", "log_files", "null_as_nan",
           "parquet_batches", "read_log", "segments", "undefined_as_null", "wait_for_file",
           "without_negative_zero", "write_csv"]

CHUNK_ROWS = 2048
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
