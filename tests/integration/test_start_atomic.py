"""A start is reported as started, or it does not run.

A 10**6-sample ``recorded_force`` hand (the validator's maximum) took the loop thread seconds
to copy at the start; the bench process stopped waiting for it after 5 s and answered "did not
answer within 5 s", and the loop then ran the experiment to its end with the brakes on while
its owner had recorded it as failed. Real stack: BenchClient, the bench process and a lockstep
emulator over Modbus on loopback. The test hook shortens the bench's wait for the loop (what a
loaded host does to the 5 s), so the race is decided the same way on every machine.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import LoopRefused, State
from brakebench.emulator.server import run_emulator_in_thread
from brakebench.runtime.bench.config import TestHooks
from brakebench.runtime.client import BenchClient, BenchError
from support.loop import modbus_loop, wait_until

DESIGN = load_design("after")
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _recorded_force(n: int) -> dict:
    return {"name": "big", "controller": "coercive", "duration_s": 0.3, "fidelity": "rigid",
            "hand": {"kind": "recorded_force", "start_m": [0.28, 0.12],
                     "t_s": (np.arange(n) * 1e-5).tolist(), "force_n": [[0.0, 0.0]] * n}}


def _after_queue(c: BenchClient) -> None:
    """Return once the loop has taken every request sent before (its queue is first in, first
    out): a scene change is a loop request; one that timed out was not applied, so ask again."""
    t_end = time.monotonic() + 120
    while True:
        try:
            c.set_walls([])
            return
        except BenchError as exc:
            assert "not applied" in str(exc) and time.monotonic() < t_end, exc


def _start(c: BenchClient, eid: str, doc: dict) -> str | None:
    try:
        c.start_experiment(eid, doc)
        return None
    except BenchError as exc:
        return str(exc)


def _check(c: BenchClient, data_dir: Path, eid: str, refused: str | None) -> str:
    """The start's answer and what the bench did agree. Returns "started" or "refused"."""
    _after_queue(c)
    st = c.status()
    if refused is None:  # reported started: the bench runs it, or has run it, to its end
        summary = c.wait_experiment(timeout_s=120)
        assert summary is not None and summary["id"] == eid, (st["state"], summary)
        assert summary["status"] == "completed", summary
        return "started"
    assert "not applied" in refused, refused
    assert st["state"] == "idle" and st["experiment"] is None, (refused, st["state"],
                                                                st["experiment"])
    assert c.wait_experiment(timeout_s=0.0) is None
    assert not (data_dir / "logs" / eid).exists(), "a refused start wrote a log"
    frames = c.telemetry(0)
    assert frames and all(f["state"] == "idle" for f in frames[-20:])
    assert all(a == 0.0 for f in frames[-20:] for a in f["current_a"]), "brakes not released"
    return "refused"


def test_largest_recorded_force_start_is_started_or_not_run(tmp_path):
    """The validator's largest recording; the bench waits 0.5 s for the loop to take the start
    (a busy host's 5 s). Before the fix the loop spent seconds copying the recording after the
    wait had given up, then ran it: "refused" and running at once."""
    with BenchClient.spawn(rig="emulator", emulator_mode="lockstep", realtime=False,
                           data_dir=tmp_path, start_timeout_s=120,
                           test_hooks=TestHooks(start_request_timeout_s=0.5)) as c:
        outcome = _check(c, tmp_path, "big-1", _start(c, "big-1", _recorded_force(1_000_000)))
        assert outcome in ("started", "refused")


def test_a_start_the_loop_was_too_busy_to_take_never_runs():
    """The loop is held inside a Modbus exchange (a gate in front of the real device) while a
    start waits 0.1 s for it: the start is refused as not applied, and once the loop is free it
    drops the request: idle, no run, the brakes released. Before the fix it ran it anyway."""
    doc = json.loads(EXAMPLE.read_text())
    with run_emulator_in_thread(design="after", mode="lockstep", script=doc) as emu:
        loop = modbus_loop(emu.port, DESIGN)
        try:
            gate, held = threading.Event(), threading.Event()
            exchange = loop.device.exchange

            def gated(cmd):
                if not gate.is_set():
                    held.set()
                    gate.wait(60)
                return exchange(cmd)

            loop.device.exchange = gated
            assert held.wait(30), "the loop never reached the gate"
            with pytest.raises(LoopRefused, match="not applied"):
                loop.request("start", "held", parse_experiment(doc), timeout_s=0.1)
            gate.set()
            loop.request("set_walls", ())  # first in, first out: the start was seen before
            assert loop.state is State.IDLE and loop.run is None and not loop.summaries
            assert wait_until(lambda: loop._last_frame is not None  # noqa: SLF001
                              and max(loop._last_frame.current_a) == 0.0)  # noqa: SLF001
            loop.request("start", "next", parse_experiment(doc))  # and the next one runs
            assert loop.state is State.RUNNING and loop.run.experiment_id == "next"
        finally:
            loop.stop()
