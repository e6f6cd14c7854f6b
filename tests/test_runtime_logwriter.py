"""Arrow IPC segment logs survive a kill: everything flushed stays readable."""

from __future__ import annotations

import json
import time

import pyarrow.parquet as pq
from brakebench.control.loop import LOG_COLUMNS
from brakebench.runtime.logwriter import LogWriter, finalize, read_log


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
