"""Arrow IPC segment logs survive a kill: everything flushed stays readable."""

from __future__ import annotations

import json
import time

import pyarrow.parquet as pq
from brakebench.control.loop import LOG_COLUMNS
from brakebench.runtime.logwriter import INT_COLUMNS, LogWriter, finalize, read_log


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
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    segs = sorted((tmp_path / "logs" / "e1").glob("telemetry-*.arrows"))
    assert len(segs) >= 2  # a new segment every 500 rows
    full = read_log(d)
    assert full.num_rows == 1200 and full.column("cycle").to_pylist() == list(range(1200))
    assert pq.read_table(f"{d}/telemetry.parquet").num_rows == 1200
    summary = json.loads((tmp_path / "logs" / "e1" / "summary.json").read_text())
    assert summary["status"] == "completed"
    # a kill in the middle of writing the last batch: cut the last segment short
    last = segs[-1]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) - 100])
    cut = read_log(d)
    assert 0 < cut.num_rows < 1200
    assert cut.column("cycle").to_pylist() == list(range(cut.num_rows))  # a clean prefix
    files = finalize(d)
    assert pq.read_table(files["parquet"]).num_rows == cut.num_rows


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
    t = read_log(d)
    assert t.num_rows == len(rows)
    for j, c in enumerate(LOG_COLUMNS):
        got = t.column(c).to_numpy()
        if c in INT_COLUMNS:
            assert got.tolist() == ref[:, j].astype(np.int64).tolist(), c
        else:
            assert got.view(np.uint64).tolist() == ref[:, j].view(np.uint64).tolist(), c
