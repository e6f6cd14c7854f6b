"""The loop shell against the in-memory fake: transitions, faults, experiments (lockstep)."""

from __future__ import annotations

import math
import threading
import time

import pytest
from brakebench.control.cycle import CycleConfig
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.control.loop import (
    TRANSITIONS,
    ControlLoop,
    LoopConfig,
    LoopRefused,
    State,
    next_state,
)
from brakebench.device.fake import DEFAULT_FRAME, FakeDevice
from brakebench.device.protocol import DeviceDisconnected, DeviceTimeout
from support.loop import wait_until

DESIGN = load_design("after")


def _frame_at(p, force=(2.0, 0.0)):
    pose = inverse_kinematics(DESIGN, [p])
    tb = tuple(float(x) for x in brake_angles(pose.theta, DESIGN.k)[0])
    return DEFAULT_FRAME.__class__(theta_b_rad=tb, force_n=force, status=1, faults=0, counter=0,
                                   t_s=0.0)


def _loop(dev, mode="lockstep", **kw):
    loop = ControlLoop(dev, CycleConfig(DESIGN, "coercive"),
                       LoopConfig(rate_hz=1000.0, mode=mode, realtime=False, **kw))
    loop.start()
    return loop


def test_transition_table_is_explicit():
    assert next_state(State.IDLE, "arm") is State.ARMED
    assert next_state(State.FAULTED, "arm") is None
    assert next_state(State.RUNNING, "reset") is None
    for s in State:
        assert next_state(s, "fault") is State.FAULTED
    assert ((State.FAULTED, "reset") in TRANSITIONS
            and TRANSITIONS[(State.FAULTED, "reset")] is State.IDLE)


def test_arm_needs_fresh_data_and_renders_walls():
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    dev.freeze = True  # no fresh samples: arming is refused
    loop = _loop(dev, mode="realtime", stale_limit_cycles=10**9)
    try:
        time.sleep(0.05)
        with pytest.raises(LoopRefused, match="fresh"):
            loop.request("arm")
        dev.freeze = False
        assert wait_until(lambda: loop._fresh_cycles > 5)
        # idle: every write is zero current with ENABLE off
        assert all(w.current_a == (0.0,) * 4 and not w.enable for w in dev.writes)
        from brakebench.control.experiment import parse_wall
        loop.request("set_walls", (parse_wall({"point_m": [0.3, 0], "normal": [-1, 0],
                                               "stiffness_n_per_m": 1e7}),))
        loop.request("arm")
        assert loop.state is State.ARMED
        assert wait_until(lambda: any(max(w.current_a) > 0 for w in dev.writes))
        hb = [w.heartbeat for w in dev.writes[-50:]]
        assert all(b != a for a, b in zip(hb, hb[1:], strict=False))  # every command is a new one
        loop.request("disarm")
        n = len(dev.writes)
        assert wait_until(lambda: len(dev.writes) > n + 3)
        assert dev.writes[-1].current_a == (0.0,) * 4
        with pytest.raises(LoopRefused, match="not allowed"):
            loop.request("disarm")
    finally:
        loop.stop()


@pytest.mark.parametrize("fault", ["timeout", "disconnect", "amplifier", "stale", "nan"])
def test_faults_release_latch_and_reset(fault):
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = _loop(dev, mode="realtime")
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        loop.request("arm")
        if fault == "timeout":
            dev.fail_with = DeviceTimeout("unit 1 @16: no reply within 10 ms")
        elif fault == "disconnect":
            dev.fail_with = DeviceDisconnected("connection reset")
        elif fault == "amplifier":
            dev.faults = 0x8
        elif fault == "stale":
            dev.freeze = True
        else:
            dev.nan = True
        assert wait_until(lambda: loop.state is State.FAULTED)
        words = {"timeout": "timeout", "disconnect": "disconnected", "amplifier": "amplifier",
                 "stale": "stale", "nan": "non-finite"}
        assert words[fault] in loop.fault
        n = len(dev.writes)
        if dev.fail_with is None:
            assert wait_until(lambda: len(dev.writes) > n + 2)
            assert dev.writes[-1].current_a == (0.0,) * 4 and not dev.writes[-1].enable
        with pytest.raises(LoopRefused):
            loop.request("arm")  # latched
        if fault in ("amplifier",):
            with pytest.raises(LoopRefused, match="not healthy"):
                loop.request("reset")
            assert loop.state is State.FAULTED
        dev.fail_with, dev.faults, dev.freeze, dev.nan = None, 0, False, False
        dev.connected = True if fault == "timeout" else dev.connected
        assert wait_until(lambda: loop._link_ok and loop._fresh_cycles > 3, 3.0)
        loop.request("reset")
        assert loop.state is State.IDLE and loop.fault is None
        assert any(w.fault_reset for w in dev.writes[n:])
        assert loop.fault_log  # the reason is kept
    finally:
        loop.stop()


def test_status_after_an_out_of_band_estop_shows_it_latched():
    # The e-stop signal queues the request without waiting; a status read that follows must
    # not report the state from before it, even while the loop thread is held up (here: in
    # the device exchange).
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = _loop(dev, mode="realtime")
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        out: list[dict] = []
        with dev._lock:  # the loop thread blocks in its next exchange
            loop.estop_nowait()
            reader = threading.Thread(target=lambda: out.append(loop.status()))
            reader.start()
            time.sleep(0.05)
        reader.join(5)
        assert out and out[0]["state"] == "faulted", out and out[0]["state"]
        assert "e-stop" in out[0]["fault"]
    finally:
        loop.stop()


def test_estop_from_running_ends_experiment_faulted():
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = _loop(dev, mode="realtime")
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        exp = parse_experiment({"controller": "passive", "duration_s": 60.0,
                                "walls": [{"point_m": [0.3, 0], "normal": [-1, 0],
                                           "stiffness_n_per_m": 1e7}]})
        loop.request("start", "e1", exp)
        assert loop.state is State.RUNNING
        loop.request("estop")
        assert loop.state is State.FAULTED and "e-stop" in loop.fault
        # the summary follows the logged release cycles
        assert wait_until(lambda: loop.last_summary is not None)
        assert loop.last_summary["status"] == "faulted"
    finally:
        loop.stop()


def test_lockstep_idle_holds_the_plant_still():
    """Idle in lockstep: the heartbeat repeats (not a valid command), so the plant is frozen."""
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = _loop(dev)
    try:
        assert wait_until(lambda: len(dev.writes) > 20)
        hb = {w.heartbeat for w in dev.writes[5:]}
        assert len(hb) == 1
        loop.request("arm")  # held samples are fresh: arming is allowed, and the plant moves
        n = len(dev.writes)
        assert wait_until(lambda: len(dev.writes) > n + 10)
        tail = [w.heartbeat for w in dev.writes[n:]]
        assert len(set(tail)) == len(tail)
    finally:
        loop.stop()


def test_experiment_runs_to_completion_in_lockstep():
    dev = FakeDevice(_frame_at((0.3005, 0.05), force=(3.0, -1.0)))
    loop = _loop(dev)
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        exp = parse_experiment({"controller": "coercive", "duration_s": 0.5,
                                "walls": [{"point_m": [0.3, 0], "normal": [-1, 0],
                                           "stiffness_n_per_m": 1e7}]})
        loop.request("start", "e2", exp)
        assert wait_until(lambda: loop.last_summary is not None)
        s = loop.last_summary
        assert s["status"] == "completed" and math.isclose(s["duration_s"], 0.5, abs_tol=2e-3)
        assert s["max_penetration_m"] > 4e-4 and s["reference_forces_used"]
        assert loop.state is State.IDLE
        frames = loop.telemetry_since(0)
        assert frames and frames[-1]["seq"] > frames[0]["seq"]
        assert loop.telemetry_since(frames[-1]["seq"]) == []
    finally:
        loop.stop()


def test_lost_reply_while_idle_takes_the_link_down_but_latches_nothing():
    """Idle: brakes released, nothing commanded. A lost reply is noted and the link comes back;
    it must not leave a freshly started bench faulted (arming still needs fresh samples)."""
    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = _loop(dev, mode="realtime")
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        dev.fail_with = DeviceTimeout("unit 1 @16: no reply within 10 ms")
        assert wait_until(lambda: not loop._link_ok)
        assert loop.state is State.IDLE and loop.fault is None
        assert "timeout" in loop.status()["rig"]["last_link_error"]
        assert any("link lost while idle" in r for _, _, r in loop.fault_log)
        with pytest.raises(LoopRefused):
            loop.request("arm")  # no fresh samples while the link is down
        dev.fail_with = None
        dev.connected = True
        assert wait_until(lambda: loop._link_ok and loop._fresh_cycles > 3, 3.0)
        loop.request("arm")
        assert loop.state is State.ARMED
    finally:
        loop.stop()


@pytest.mark.parametrize("arm", [False, True])
def test_current_not_commanded_latches_in_every_state(arm):
    """A measured current the bench did not command (another master, a stuck amplifier) is a
    latched fault whether idle or armed; at the tolerance exactly it is not."""
    dev = FakeDevice(_frame_at((0.3005, 0.05), force=(0.0, 0.0)))
    loop = _loop(dev, mode="realtime", current_tolerance_a=0.25)
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        if arm:
            loop.request("arm")
        dev.extra_current_a = (0.0, 0.25, 0.0, 0.0)  # at the tolerance: no fault
        n = loop.cycles
        assert wait_until(lambda: loop.cycles > n + 3 * loop._cur_lim)
        assert loop.state is (State.ARMED if arm else State.IDLE), loop.fault
        dev.extra_current_a = (0.0, 1.98, 0.0, 0.0)
        assert wait_until(lambda: loop.state is State.FAULTED)
        assert loop.fault.startswith("current 1.98 A on brake 2 while commanding 0"), loop.fault
        assert loop._cur_bad >= loop._cur_lim
    finally:
        loop.stop()


def test_a_fault_during_a_run_logs_the_release_cycles():
    class Sink:
        error = None

        def __init__(self):
            self.rows, self.ended = [], None

        def begin(self, eid, meta):
            return "mem"

        def row(self, values):
            self.rows.append(values)

        def end(self, summary):
            self.ended = summary

    sink = Sink()
    dev = FakeDevice(_frame_at((0.3005, 0.05), force=(3.0, -1.0)))
    loop = ControlLoop(dev, CycleConfig(DESIGN, "coercive"),
                       LoopConfig(rate_hz=1000.0, mode="lockstep", realtime=False), sink=sink)
    loop.start()
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        exp = parse_experiment({"duration_s": 5.0, "walls": [
            {"point_m": [0.3, 0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}]})
        loop.request("start", "e-f", exp)
        assert wait_until(lambda: len(sink.rows) > 50)
        loop.request("estop")
        assert wait_until(lambda: sink.ended is not None)
        assert sink.ended["status"] == "faulted" and sink.ended["reason"] == "e-stop requested"
        from brakebench.control.loop import LOG_COLUMNS, STATE_CODES
        st, i1 = LOG_COLUMNS.index("state"), LOG_COLUMNS.index("i1_a")
        tail = [r for r in sink.rows if r[st] == STATE_CODES[State.FAULTED]]
        assert len(tail) >= loop.cfg.release_cycles - 1
        assert all(r[i1:i1 + 4] == (0.0, 0.0, 0.0, 0.0) for r in tail)
    finally:
        loop.stop()


def test_log_that_cannot_be_written_faults_the_run_at_once():
    class FullSink:
        error = None

        def begin(self, eid, meta):
            return "mem"

        def row(self, values):
            self.error = "disk full (OSError: [Errno 28] No space left on device)"

        def end(self, summary):
            self.ended = summary

    dev = FakeDevice(_frame_at((0.3005, 0.05), force=(3.0, -1.0)))
    loop = ControlLoop(dev, CycleConfig(DESIGN, "coercive"),
                       LoopConfig(rate_hz=1000.0, mode="lockstep", realtime=False),
                       sink=FullSink())
    loop.start()
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        loop.request("start", "e-d", parse_experiment({"duration_s": 5.0}))
        assert wait_until(lambda: loop.state is State.FAULTED)
        assert loop.fault.startswith("disk full (")
        assert wait_until(lambda: loop.last_summary is not None)
        assert loop.last_summary["status"] == "faulted"
        assert dev.writes[-1].current_a == (0.0, 0.0, 0.0, 0.0)
    finally:
        loop.stop()


@pytest.mark.parametrize("where", ["compute", "log sink"])
def test_an_exception_in_the_cycle_releases_latches_and_keeps_the_loop(where):
    # A controller (a plugged-in compute, the compiled cycle) or a log sink that raises must not
    # end the loop thread with the brakes commanded: it faults, says why, and can be reset.
    from brakebench.control.cycle import compute_cycle

    broken = threading.Event()

    def compute(*a):
        if where == "compute" and broken.is_set():
            raise RuntimeError("boom")
        return compute_cycle(*a)

    class Sink:
        error = None

        def begin(self, experiment_id, meta):
            return "memory://x"

        def row(self, values):
            if where == "log sink" and broken.is_set():
                raise RuntimeError("boom")

        def end(self, summary):
            pass

    dev = FakeDevice(_frame_at((0.3005, 0.05)))
    loop = ControlLoop(dev, CycleConfig(DESIGN, "coercive"),
                       LoopConfig(rate_hz=1000.0, mode="realtime", realtime=False),
                       sink=Sink(), compute=compute)
    loop.start()
    try:
        assert wait_until(lambda: loop._fresh_cycles > 5)
        exp = parse_experiment({"controller": "coercive", "duration_s": 60, "walls": [
            {"point_m": [0.3, 0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}]})
        loop.request("start", "run-1", exp)
        assert wait_until(lambda: any(max(w.current_a) > 0 for w in dev.writes))
        broken.set()
        assert wait_until(lambda: loop.state is State.FAULTED)
        assert "boom" in loop.fault and "RuntimeError" in loop.fault
        n = len(dev.writes)
        assert wait_until(lambda: len(dev.writes) > n + 3)  # the thread goes on
        assert loop.alive
        assert dev.writes[-1].current_a == (0.0,) * 4 and not dev.writes[-1].enable
        assert wait_until(lambda: "run-1" in loop.summaries)
        assert loop.summaries["run-1"]["status"] == "faulted"
        broken.clear()
        loop.request("reset")
        assert loop.state is State.IDLE
    finally:
        loop.stop()
