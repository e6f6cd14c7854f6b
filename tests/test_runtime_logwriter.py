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


def test_rows_given_as_pieces_are_the_rows_log_row_makes_in_order(tmp_path):
    """``row_of`` (the loop's way: the pieces, flattened on the writer thread) stores what
    ``row(log_row(...))`` stores, in the order given, also when a run mixes the two and when
    the writer flushes part of a chunk in between."""
    import numpy as np
    from brakebench.control.cycle import CycleConfig, compute_cycle
    from brakebench.control.design import load_design
    from brakebench.control.kinematics import brake_angles, inverse_kinematics
    from brakebench.control.loopstate import log_row
    from brakebench.device.protocol import SensorFrame

    design = load_design("after")
    cfg = CycleConfig(design)
    pieces = []
    for k in range(3000):
        p = np.array([[0.38 + 1e-5 * k, 0.05]])
        theta_b = tuple(brake_angles(inverse_kinematics(design, p).theta, design.k)[0].tolist())
        force = (0.5 * math.sin(k), -2.0 + 1e-3 * k)
        r = compute_cycle(cfg, (), theta_b, (0.01 * k, 0.0, -0.2, 0.1), force)
        frame = SensorFrame(theta_b, force, 1, 0, k, 1e-3 * k)
        pieces.append((k, frame, 3, [0.01 * k, 0.0, -0.2, 0.1], r, (0.1, 0.2, 0.0, 0.3),
                       (1.5, 40.0 + k, 200.0)))
    expect = np.array([log_row(*pc) for pc in pieces], dtype=float)

    w = LogWriter(tmp_path, flush_interval_s=0.01)
    d = w.begin("e1", {"columns": list(LOG_COLUMNS)})
    for k, pc in enumerate(pieces):
        if 1000 <= k < 1100:
            w.row(log_row(*pc))  # the flat way in the middle of the run
        else:
            w.row_of(*pc)
        if k % 700 == 0:
            time.sleep(0.05)  # the writer flushes a partial chunk here
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    got = read_log(d)
    assert got.column("cycle").to_pylist() == list(range(3000))
    table = np.column_stack([got.column(c).to_numpy().astype(float) for c in LOG_COLUMNS])
    assert np.array_equal(table, expect, equal_nan=True)
