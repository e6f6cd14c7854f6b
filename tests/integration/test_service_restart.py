"""Restart cases: the queue and history survive a restart; a ``kill -9`` of the service during
a run marks the experiment ``interrupted`` on restart and its flushed log is served as partial.

The service runs in a child process (so it can really be killed) with the test fake of the
bench client; the real bench process is covered by test_service_real.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import pyarrow as pa
from support.service import TOKEN, wait_for

HERE = Path(__file__).resolve().parents[1]  # tests/: the support package

CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {here!r})
    from pathlib import Path
    from support.fakebench import FakeBench
    from support.service import running_service
    with running_service(Path({data!r}), lambda cfg: FakeBench(cfg.data_dir)) as (base, app):
        print(base, flush=True)
        while True:
            time.sleep(1)
""")


def _start(data: Path) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([sys.executable, "-c", CHILD.format(here=str(HERE), data=str(data))],
                         stdout=subprocess.PIPE, text=True, start_new_session=True)
    base = p.stdout.readline().strip()
    assert base.startswith("http://127.0.0.1:"), base
    return p, base


class _client(httpx.Client):
    def __init__(self, base: str):
        super().__init__(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=20)

    def __enter__(self):
        super().__enter__()
        lease = self.post("/api/control", json={"client": "t"}).json()["lease"]
        self.headers["X-Bench-Lease"] = lease
        return self


def test_kill_9_during_a_run_then_restart(tmp_path):
    p, base = _start(tmp_path)
    try:
        with _client(base) as c:
            w = c.post("/api/walls", json={"point_m": [0.3, 0.0], "normal": [-1, 0],
                                          "stiffness_n_per_m": 1e4}).json()
            run = c.post("/api/experiments", json={"name": "long", "duration_s": 60}).json()["id"]
            later = [c.post("/api/experiments",
                            json={"name": f"q{i}", "duration_s": 1}).json()["id"]
                     for i in range(2)]
            c.post(f"/api/experiments/{later[1]}/move", json={"to": 0})
            c.post(f"/api/experiments/{run}/run")
            wait_for(lambda: (c.get(f"/api/experiments/{run}").json().get("progress")
                              or 0)
                     > 0.01)
            time.sleep(0.3)  # some batches flushed to the Arrow stream
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        p.stdout.close()
    p, base = _start(tmp_path)
    try:
        with _client(base) as c:
            rec = c.get(f"/api/experiments/{run}").json()
            assert rec["status"] == "interrupted" and "service stopped" in rec["reason"]
            q = c.get("/api/queue").json()
            assert [e["id"] for e in q["items"]] == [later[1], later[0]]  # order survived
            assert q["running"] is False  # a batch never resumes by itself
            assert [x["id"] for x in c.get("/api/walls").json()] == [w["id"]]
            r = c.get(f"/api/experiments/{run}/log.parquet")
            assert r.status_code == 200 and r.headers["x-brakebench-complete"] == "false"
            assert "partial" in r.headers["content-disposition"]
            f = tmp_path / "partial.parquet"
            f.write_bytes(r.content)
            import pyarrow.parquet as pq
            assert pq.read_table(f).num_rows > 0
            meta = c.get(f"/api/experiments/{run}/log.meta.json").json()
            assert meta["complete"] is False and meta["experiment"]["status"] == "interrupted"
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        p.stdout.close()


def test_torn_arrow_stream_is_read_up_to_the_last_whole_batch(tmp_path):
    from brakebench.service.logfiles import read_stream_tables
    schema = pa.schema([("t_s", pa.float64())])
    path = tmp_path / "x.arrows"
    with pa.OSFile(str(path), "wb") as f, pa.ipc.new_stream(f, schema) as w:
        for i in range(5):
            w.write_batch(pa.record_batch([[float(i)] * 10], schema=schema))
    data = path.read_bytes()
    path.write_bytes(data[:-40])  # the writer was killed inside the last batch
    t = read_stream_tables([path])
    assert t is not None and 30 <= t.num_rows < 50
    assert t.column("t_s").to_pylist()[:10] == [0.0] * 10
    # segments are read in order and joined; the result round-trips as one stream
    from brakebench.service.logfiles import convert
    whole = tmp_path / "y.arrows"
    with pa.OSFile(str(whole), "wb") as f, pa.ipc.new_stream(f, schema) as w:
        w.write_batch(pa.record_batch([[9.0] * 3], schema=schema))
    both = read_stream_tables([path, whole])
    assert both.num_rows == t.num_rows + 3
    out = convert(both, "arrow", tmp_path / "out" / "all.arrows", {"k": 1})
    with pa.OSFile(str(out), "rb") as f:
        back = pa.ipc.open_stream(f).read_all()
    assert back.num_rows == both.num_rows and b"brakebench" in back.schema.metadata
