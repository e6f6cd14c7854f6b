"""Arrow IPC segment logs survive a kill: everything flushed stays readable."""

from __future__ import annotations

import json
import math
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


def test_rows_reach_the_log_as_given_in_order_and_a_bad_row_fails_the_run_not_the_caller(
        tmp_path):
    """Rows are kept as given (the writer thread makes the arrays): the log holds exactly the
    loop's ``log_row`` rows in order, across partial flushes and whole chunks, and a list
    changed after ``row`` does not change the row. A row of the wrong length is the writer's
    error (the loop faults the run on ``error``), never an exception in the calling loop."""
    import numpy as np
    from brakebench.control.cycle import CycleConfig, compute_cycle
    from brakebench.control.design import load_design
    from brakebench.control.kinematics import brake_angles, inverse_kinematics
    from brakebench.control.loopstate import log_row
    from brakebench.device.protocol import SensorFrame
    from brakebench.runtime.logwriter import CHUNK_ROWS

    design = load_design("after")
    cfg = CycleConfig(design)
    n = 2 * CHUNK_ROWS + 500
    rows = []
    for k in range(n):
        p = np.array([[0.38 + 1e-5 * k, 0.05]])
        theta_b = tuple(brake_angles(inverse_kinematics(design, p).theta, design.k)[0].tolist())
        force = (0.5 * math.sin(k), -2.0 + 1e-3 * k)
        r = compute_cycle(cfg, (), theta_b, (0.01 * k, 0.0, -0.2, 0.1), force)
        frame = SensorFrame(theta_b, force, 1, 0, k, 1e-3 * k)
        rows.append(log_row(k, frame, 3, [0.01 * k, 0.0, -0.2, 0.1], r, (0.1, 0.2, 0.0, 0.3),
                            (1.5, np.float64(40.0 + k), 200.0)))
    expect = np.array(rows, dtype=float)

    w = LogWriter(tmp_path, flush_interval_s=0.01)
    d = w.begin("e1", {"columns": list(LOG_COLUMNS)})
    for k, row in enumerate(rows):
        if k == 10:
            given = list(row)
            w.row(given)
            given[1] = -1.0  # changed after the call: the log keeps what was given
        else:
            w.row(row)
        if k % 700 == 0:
            time.sleep(0.05)  # the writer flushes a partial chunk here
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    got = read_log(d)
    assert got.column("cycle").to_pylist() == list(range(n))
    table = np.column_stack([got.column(c).to_numpy().astype(float) for c in LOG_COLUMNS])
    assert np.array_equal(table, expect, equal_nan=True)

    d2 = w.begin("e2", {"columns": list(LOG_COLUMNS)})
    w.row(rows[0])
    w.row(rows[1][:-1])  # one value short: no exception here
    t_end = time.monotonic() + 30
    while w.error is None and time.monotonic() < t_end:
        time.sleep(0.01)
    assert w.error is not None and f"a row of {len(LOG_COLUMNS) - 1} values" in w.error, w.error
    w.end({"status": "faulted"})
    assert w.wait_idle(30)
    w.close()
    assert read_log(d2).num_rows == 0
