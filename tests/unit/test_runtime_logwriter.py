"""Arrow IPC segment logs survive a kill: everything flushed stays readable; a finished log is
its Parquet alone, CSV on request."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from brakebench.control.loop import LOG_COLUMNS
from brakebench.runtime.logwriter import (
    INT_COLUMNS,
    UNDEFINED_AS_NULL,
    LogWriter,
    csv_chunks,
    finalize,
    log_batches,
    read_log,
    without_negative_zero,
    write_csv,
)


def _row(k: int) -> tuple:
    return tuple(float(k) if c != "cycle" else k for c in LOG_COLUMNS)


def test_truncated_segment_keeps_flushed_batches(tmp_path):
    w = LogWriter(tmp_path, flush_interval_s=0.02, segment_rows=500)
    d = w.begin("e1", {"columns": list(LOG_COLUMNS)})
    for block in range(4):
        for k in range(300 * block, 300 * (block + 1)):
            w.row(_row(k))
        t_end = time.monotonic() + 20  # let the writer flush this block as its own batch
        while read_log(d).num_rows < 300 * (block + 1) and time.monotonic() < t_end:
            time.sleep(0.01)
    segs = sorted((tmp_path / "logs" / "e1").glob("telemetry-*.arrows"))
    assert len(segs) >= 2  # a new segment every 500 rows
    killed = tmp_path / "killed"  # what a kill -9 here would leave: the segments
    killed.mkdir()
    for f in segs + [tmp_path / "logs" / "e1" / "meta.json"]:
        shutil.copyfile(f, killed / f.name)
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    # finished: the Parquet holds every row, the segments are gone (the log is stored once)
    assert not list((tmp_path / "logs" / "e1").glob("telemetry-*.arrows"))
    assert not (tmp_path / "logs" / "e1" / "telemetry.csv").exists()  # only on request
    full = read_log(d)
    assert full.num_rows == 1200 and full.column("cycle").to_pylist() == list(range(1200))
    assert pq.read_table(f"{d}/telemetry.parquet").num_rows == 1200
    summary = json.loads((tmp_path / "logs" / "e1" / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert read_log(killed).num_rows == 1200
    # a kill in the middle of writing the last batch: cut the last segment short
    d = killed
    segs = sorted(killed.glob("telemetry-*.arrows"))
    last = segs[-1]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) - 100])
    cut = read_log(d)
    assert 0 < cut.num_rows < 1200
    assert cut.column("cycle").to_pylist() == list(range(cut.num_rows))  # a clean prefix
    files = finalize(d)
    assert pq.read_table(files["parquet"]).num_rows == cut.num_rows
    assert files["arrow"] == [] and files["csv"] is None
    assert finalize(d)["parquet"] == files["parquet"]  # again: the Parquet stays as it is
    assert read_log(d).column("cycle").to_pylist() == list(range(cut.num_rows))


def test_rows_keep_every_value_bit_for_bit(tmp_path):
    """The row store (one struct call a row, numpy's assignment for what it does not take)
    keeps the float64 bits numpy's own assignment gives: ints, bools, numpy scalars, NaN
    payloads, -0.0 and infinities, and None as NaN."""
    import math
    import struct

    import numpy as np

    n = len(LOG_COLUMNS)
    nan_payload = struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000123))[0]
    special = [0, 1, -7, 2**52 + 1, True, False, 0.5, -0.0, math.inf, -math.inf, math.nan,
               nan_payload, np.float64(1.25), np.int64(-3), np.float32(0.1), 1e-310, None]
    ints = [0, 1, -7, 2**40 + 1, True, False, np.int64(-3)]
    rows = []
    for k in range(60):
        row = [(ints[(k + j) % len(ints)] if c in INT_COLUMNS
                else special[(k + j) % len(special)]) for j, c in enumerate(LOG_COLUMNS)]
        rows.append(tuple(row))
    w = LogWriter(tmp_path, flush_interval_s=0.02)
    d = w.begin("bits", {"columns": list(LOG_COLUMNS)})
    for r in rows:
        w.row(r)
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    ref = np.empty((len(rows), n))
    for i, r in enumerate(rows):
        ref[i] = r
    _same_bits(read_log(d), ref)


def _same_bits(t, ref) -> None:
    """``t`` (a finished log read back: its Parquet) holds ``ref``'s float64 bits; an
    :data:`UNDEFINED_AS_NULL` column is NULL (read back as NaN) where ``ref`` is any NaN."""
    import numpy as np

    assert t.num_rows == ref.shape[0]
    for j, c in enumerate(LOG_COLUMNS):
        got = t.column(c).to_numpy()
        if c in INT_COLUMNS:
            assert got.tolist() == ref[:, j].astype(np.int64).tolist(), c
        elif c in UNDEFINED_AS_NULL:
            want = ref[:, j].copy()
            assert np.isnan(got).tolist() == np.isnan(want).tolist(), c
            want[np.isnan(want)] = np.nan
            assert got.view(np.uint64).tolist() == want.view(np.uint64).tolist(), c
        else:
            assert got.view(np.uint64).tolist() == ref[:, j].view(np.uint64).tolist(), c


def test_a_block_of_rows_is_stored_as_rows_one_by_one(tmp_path):
    """:meth:`LogWriter.rows` (a compiled engine's log arrays) between single rows: the same
    rows in the same order, the integer columns as integers; the caller's array is copied."""
    import numpy as np

    n = len(LOG_COLUMNS)
    rng = np.random.default_rng(7)
    ref = rng.normal(size=(5000, n))
    for j, c in enumerate(LOG_COLUMNS):
        if c in INT_COLUMNS:
            ref[:, j] = np.arange(5000) if c == "cycle" else rng.integers(0, 5, 5000)
    ref[3, LOG_COLUMNS.index("t_s")] = -0.0
    ref[4, LOG_COLUMNS.index("theta_b1_rad")] = np.inf
    w = LogWriter(tmp_path, flush_interval_s=0.02)
    d = w.begin("block", {"columns": list(LOG_COLUMNS)})
    for i in range(10):
        w.row(tuple(ref[i]))
    block = ref[10:4990].copy()
    w.rows(block)
    block[:] = 0.0  # reused by the caller at once
    w.rows(ref[4990:4990])  # an empty block is nothing
    for i in range(4990, 5000):
        w.row(tuple(ref[i]))
    with pytest.raises(ValueError, match="rows: want an"):
        w.rows(np.zeros((2, n - 1)))
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    _same_bits(read_log(d), ref)
    assert pq.read_table(f"{d}/telemetry.parquet").column("cycle").type == pa.int64()


def test_csv_on_request_is_the_csv_of_the_stream(tmp_path):
    """telemetry.csv is written only on request (write_csv, finalize(csv=True)): from the
    Parquet, piece by piece, the bytes the CSV of the stream's rows gave (no ``-0``; NaN
    where a column is undefined); :func:`csv_chunks` streams the same bytes."""
    import io
    import math

    import pyarrow.csv as pacsv

    w = LogWriter(tmp_path, flush_interval_s=0.02)
    d = w.begin("c", {"columns": list(LOG_COLUMNS)})
    for k in range(3000):
        w.row(tuple(k if c == "cycle" else (math.nan if c == "gamma_rad" and k % 3 else
                                             (-0.0 if k % 7 == 0 else k * 0.001))
                    for c in LOG_COLUMNS))
        if k == 1500:  # let the writer flush part of it as a batch of its own
            time.sleep(0.1)
    time.sleep(0.2)
    stream = pa.concat_tables(pa.ipc.open_stream(str(s)).read_all()
                              for s in sorted(Path(d).glob("telemetry-*.arrows")))
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    assert not (Path(d) / "telemetry.csv").exists()
    ref = io.BytesIO()
    pacsv.write_csv(without_negative_zero(stream), ref)
    assert b"".join(csv_chunks(*log_batches(d))) == ref.getvalue()
    assert write_csv(d).read_bytes() == ref.getvalue()
    assert finalize(d, csv=True)["csv"] == str(Path(d) / "telemetry.csv")
    assert not list(Path(d).glob("*.tmp"))
    empty = tmp_path / "empty"  # no rows: the header line
    empty.mkdir()
    (empty / "meta.json").write_text(json.dumps({"columns": ["cycle", "t_s"]}))
    assert write_csv(empty).read_text() == '"cycle","t_s"\n'
