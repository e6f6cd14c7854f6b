"""What a full disk leaves behind: no ``*.tmp`` file, and log segments
that pyarrow's plain stream reader reads to the end, everything written before the failure.

A real tmpfs that really fills (root only; skipped otherwise), the real bench process and a
lockstep emulator. Before the fix a 0-byte ``summary.json.tmp`` stayed beside the log and
``pyarrow.ipc.open_stream(...).read_all()`` failed on the torn last batch of the segment.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pyarrow as pa
import pytest
from brakebench.runtime.client import BenchClient
from brakebench.runtime.logwriter import LogWriter, _write_json, read_log

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


@pytest.fixture
def small_disk(tmp_path):
    d = tmp_path / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def _fill(path: Path) -> None:
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass


def _plain_read(seg: Path) -> pa.Table:
    with pa.OSFile(str(seg), "rb") as f:
        return pa.ipc.open_stream(f).read_all()


def _check_debris(log_dir: Path, root: Path) -> int:
    assert not list(root.rglob("*.tmp")), sorted(map(str, root.rglob("*.tmp")))
    segs = sorted(log_dir.glob("telemetry-*.arrows"))
    assert segs, "no segment"
    rows = sum(_plain_read(s).num_rows for s in segs)  # the plain reader, to the end
    assert rows == read_log(log_dir).num_rows and rows > 0
    return rows


def test_a_run_whose_disk_fills_leaves_readable_segments_and_no_tmp(small_disk):
    data = small_disk / "data"
    doc = json.loads(EXAMPLE.read_text())
    doc["duration_s"] = 60.0
    with BenchClient.spawn(rig="emulator", emulator_mode="lockstep", realtime=False,
                           data_dir=data, start_timeout_s=120) as c:
        c.start_experiment("fills", doc)
        log_dir = data / "logs" / "fills"
        t_end = time.monotonic() + 60
        while not any(s.stat().st_size > 0 for s in log_dir.glob("telemetry-*.arrows")):
            assert time.monotonic() < t_end, "no segment written"
            time.sleep(0.05)
        _fill(small_disk / "filler")
        summary = c.wait_experiment(timeout_s=120)
        assert summary is not None and summary["status"] == "faulted", summary
        assert "disk full" in summary["reason"], summary
        _check_debris(log_dir, small_disk)


def test_log_writer_on_a_full_disk_cuts_the_torn_batch(small_disk):
    """The writer alone, batch after batch onto a disk that fills: each segment ends at its
    last whole batch, and summary.json, which has no room either, leaves no .tmp."""
    w = LogWriter(small_disk / "data", flush_interval_s=0.01, segment_rows=50_000)
    try:
        cols = ["cycle", "t_s"] + [f"c{i}" for i in range(30)]
        w.begin("full", {"columns": cols})
        seg = small_disk / "data" / "logs" / "full" / "telemetry-0000.arrows"
        for i in range(5000):
            w.row((i, i * 1e-3) + (0.5,) * 30)
        t_end = time.monotonic() + 30
        while not (seg.exists() and seg.stat().st_size > 0):
            assert time.monotonic() < t_end, "no batch written"
            time.sleep(0.01)
        _fill(small_disk / "filler")  # what is left: the last pages of the files already there
        for i in range(5000, 400_000):
            w.row((i, i * 1e-3) + (0.5,) * 30)
            if w.error is not None:
                break
            if i % 2048 == 0:
                time.sleep(0.001)  # let the writer thread flush batch by batch
        assert w.error is not None and w.error.startswith("disk full"), w.error
        # a summary bigger than any room the cut tail gave back: its write fails too
        w.end({"id": "full", "status": "faulted", "note": "x" * 2**21})
        assert w.wait_idle(30)
    finally:
        w.close()
    log_dir = small_disk / "data" / "logs" / "full"
    with pytest.raises(OSError):  # and once more, directly
        _write_json(log_dir / "summary.json", {"note": "x" * 2**21})
    assert not (log_dir / "summary.json").exists()
    _check_debris(log_dir, small_disk)
