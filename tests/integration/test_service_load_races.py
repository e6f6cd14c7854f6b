"""Service behaviour that must not depend on the host's load, tested without load:

* the test fake of the bench advances simulated time per step, so a run of d seconds makes
  d / FRAME_S log rows and frames however starved its thread is (a viewer waiting for 30 frames
  gets them; a log is never three rows long);
* the telemetry hub makes frames JSON-safe in the worker thread that fetched them, so the
  bench's first batch (its whole frame buffer) never holds the event loop and the requests
  behind it.

A busy host is simulated by a clock that jumps, never by timing asserts.
"""

from __future__ import annotations

import asyncio
import itertools
import threading

import pyarrow.parquet as pq
import support.fakebench as fb
from brakebench.service import telemetry as tele
from brakebench.service.bench import BenchGateway
from support.fakebench import FRAME_S, FakeBench


def test_the_fake_benchs_runs_do_not_depend_on_the_hosts_load(tmp_path, monkeypatch):
    # a starved thread: half a second of wall time passes between any two looks at the clock
    ticks = itertools.count()
    monkeypatch.setattr(fb.time, "monotonic", lambda: 0.5 * next(ticks))
    bench = FakeBench(tmp_path, speed=1000.0)
    bench.start_experiment("e1", {"duration_s": 0.4})
    bench._thread.join(30)  # noqa: SLF001 - the fake's own thread
    summary = bench.pending
    assert summary is not None and summary["status"] == "completed"
    rows = pq.read_table(tmp_path / "logs" / "e1" / "telemetry.parquet").num_rows
    assert rows == round(0.4 / FRAME_S) and len(bench.frames) == rows


class _BigBuffer:
    """A bench whose first telemetry answer is a large buffer (as the real bench's is)."""

    def __init__(self):
        self.frames = [{"seq": i, "t_s": i * 0.01, "p_m": [0.3, 0.0], "gamma_deg": float("nan")}
                       for i in range(2000)]

    def telemetry(self, since_seq):
        return [f for f in self.frames if f["seq"] > since_seq]

    def status(self):
        return {"state": "idle", "loop": {"achieved_hz": float("nan")}}


def test_the_hub_cleans_frames_off_the_event_loop(monkeypatch):
    where: list[str] = []
    clean = tele._clean

    def spy(x):
        where.append(threading.current_thread().name)
        return clean(x)
    monkeypatch.setattr(tele, "_clean", spy)

    async def main():
        hub = tele.TelemetryHub(BenchGateway(_BigBuffer()), poll_s=0.001)
        hub.start()
        while hub.status is None or hub.last_seq < 1999:
            await asyncio.sleep(0.005)
        await hub.stop()
        return hub, threading.current_thread().name

    hub, loop_thread = asyncio.run(main())
    assert len(hub.ring) == 2000 and hub.ring[0]["gamma_deg"] is None  # cleaned
    assert hub.status["loop"]["achieved_hz"] is None
    assert where and loop_thread not in where, set(where)
