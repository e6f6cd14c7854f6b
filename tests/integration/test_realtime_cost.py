"""What keeps an idle bench cheap and its figures honest, checked without timing asserts:

* the loop steps down to ``idle_rate_hz`` while idle and is at the full rate from the cycle
  after an arm;
* a skipped deadline counts in the lateness figures (at least one period late) and in the
  loop's health;
* a refused reset says why in words;
* the realtime emulator does no plant work between requests, and its on-demand catch-up gives
  the trajectory a step-by-step clock would (the watchdog trip included);
* the rest step of a plant with no hand equals the full step.
"""

from __future__ import annotations

import struct
import time

import pytest
from brakebench.control.cycle import CycleConfig
from brakebench.control.design import load_design
from brakebench.control.experiment import Fidelity
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.control.loop import ControlLoop, LoopConfig, LoopRefused, State
from brakebench.device import registers as R
from brakebench.device.fake import DEFAULT_FRAME, FakeDevice
from brakebench.device.protocol import BrakeCommand
from brakebench.emulator.modbus_tcp import handle_pdu
from brakebench.emulator.plant import Plant, PlantCommand, PlantConfig
from brakebench.emulator.server import build_rig, run_emulator_in_thread
from hypothesis import given, settings
from hypothesis import strategies as st
from support.loop import wait_until

DESIGN = load_design("after")
HAND_DOC = {"name": "hold", "duration_s": 1.0,
            "hand": {"start_m": [0.3, 0.05], "stiffness_n_per_m": 400.0,
                     "segments": [{"kind": "line", "to_m": [0.36, 0.05],
                                   "speed_m_per_s": 0.1}]}}


def _frame():
    pose = inverse_kinematics(DESIGN, [(0.3, 0.05)])
    tb = tuple(float(x) for x in brake_angles(pose.theta, DESIGN.k)[0])
    return DEFAULT_FRAME._replace(theta_b_rad=tb, force_n=(0.0, 0.0))


def _loop(dev, **kw):
    loop = ControlLoop(dev, CycleConfig(DESIGN, "coercive"),
                       LoopConfig(rate_hz=1000.0, mode="realtime", realtime=False, spin_s=0.0,
                                  spin_min_s=0.0, **kw))
    loop.start()
    return loop


# ----------------------------------------------------------------------------------- loop rate
def test_idle_loop_steps_down_and_arming_goes_to_full_rate_at_once():
    dev = FakeDevice(_frame())
    loop = _loop(dev, idle_rate_hz=100.0)
    try:
        assert wait_until(lambda: loop._fresh_cycles >= 3)
        assert loop.status()["loop"]["rate_hz_now"] == pytest.approx(100.0)
        n0, t0 = dev.reads, time.perf_counter()
        time.sleep(0.5)
        n1, t1 = dev.reads, time.perf_counter()
        # never more than the idle rate allows (a slow host only makes it fewer)
        assert n1 - n0 <= 100.0 * (t1 - t0) * 1.2 + 3, (n1 - n0, t1 - t0)
        loop.request("arm")
        # the request ended the idle wait; the cycle that armed set the full period
        assert loop.period_now_s == pytest.approx(1e-3)
        assert loop.status()["loop"]["rate_hz_now"] == pytest.approx(1000.0)
        loop.request("disarm")
        assert wait_until(lambda: loop.period_now_s == pytest.approx(1e-2))
    finally:
        loop.stop()


def test_full_rate_always_without_an_idle_rate():
    loop = _loop(FakeDevice(_frame()), idle_rate_hz=None)
    try:
        assert wait_until(lambda: loop.cycles > 5)
        assert loop.period_now_s == pytest.approx(1e-3)
    finally:
        loop.stop()


@pytest.mark.parametrize("bad", [10.0, 5000.0, float("nan")])
def test_idle_rate_is_validated(bad):
    with pytest.raises(ValueError, match="idle_rate_hz"):
        LoopConfig(rate_hz=1000.0, idle_rate_hz=bad)


class _StallingDevice(FakeDevice):
    """Every 50th exchange blocks 20 ms: the loop must skip deadlines."""

    def exchange(self, cmd: BrakeCommand):
        if self.reads and self.reads % 50 == 0:
            time.sleep(0.02)
        return super().exchange(cmd)


def test_skipped_deadlines_count_as_late_and_the_loop_is_not_healthy():
    dev = _StallingDevice(_frame())
    loop = _loop(dev, idle_rate_hz=None)
    try:
        assert wait_until(lambda: loop.missed > 50, timeout_s=20.0)
        t = loop.timing(window=loop.cycles)
        # ~19 skipped per 50 run: p99 of lateness over all deadlines is at least one period
        assert t["missed_in_window"] > 0
        assert t["lateness_us"]["p99"] >= 1000.0, t["lateness_us"]
        assert t["lateness_us"]["max"] >= 2000.0
        st_ = loop.status()["loop"]
        assert st_["health"] == "failing", st_
        assert any("skipped" in r for r in st_["health_reasons"])
    finally:
        loop.stop()


class _SlowFirstDevice(FakeDevice):
    """The first exchange takes 1 s (a first transaction, a first call into compiled code)."""

    def exchange(self, cmd: BrakeCommand):
        if not self.reads:
            time.sleep(1.0)
        return super().exchange(cmd)


def test_the_first_cycles_warm_up_is_not_a_skipped_deadline():
    """A slow first cycle counted ~50 skipped deadlines at 50 Hz idle, and the status said
    "degraded: 1 deadlines skipped" for the window's length after every start."""
    loop = _loop(_SlowFirstDevice(_frame()), idle_rate_hz=50.0)
    try:
        assert wait_until(lambda: loop.cycles >= 3, timeout_s=20.0)
        # a skip counted from the first cycle would be ≥ 49 at once; later ones are the host's
        assert loop.missed < 49, loop.missed
    finally:
        loop.stop()


def test_a_refused_reset_says_why_in_words():
    dev = FakeDevice(_frame())
    dev.info = lambda: {"kind": "fake", "watchdog_timeout_ms": 50}  # type: ignore[method-assign]
    loop = _loop(dev, idle_rate_hz=None)
    try:
        assert wait_until(lambda: loop._fresh_cycles >= 3)
        loop.request("arm")
        dev.faults = int(R.FaultBits.WATCHDOG)
        assert wait_until(lambda: loop.state is State.FAULTED)
        # the rig goes silent for 80 ms, then answers with the bit still latched
        dev.fail_with = None
        orig = dev.exchange
        gap = {"done": False}

        def slow(cmd):
            if not gap["done"]:
                gap["done"] = True
                time.sleep(0.08)
            return orig(cmd)

        dev.exchange = slow  # type: ignore[method-assign]
        assert wait_until(lambda: gap["done"] and loop.cycles > 20)
        blocker = loop.status()["reset_blocker"]
        assert blocker and "watchdog still tripping" in blocker and "limit 50 ms" in blocker
        with pytest.raises(LoopRefused, match="watchdog still tripping"):
            loop.request("reset")
        dev.faults = 0  # the cause is gone: the reset clears
        loop.request("reset")
        assert loop.state is State.IDLE
    finally:
        loop.stop()


# ------------------------------------------------------------------------------ the emulator
def _fc23(hb: int, currents=(0, 0, 0, 0), enable=1) -> bytes:
    return (struct.pack(">BHHHHB", 23, 16, 25, 0, 6, 12)
            + struct.pack(">6H", enable, hb, *currents))


def test_realtime_emulator_does_no_plant_work_between_requests():
    from pymodbus.client import ModbusTcpClient

    with run_emulator_in_thread(design="after", mode="realtime", script=HAND_DOC) as emu:
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=2, retries=0)
        assert c.connect()
        try:
            for _ in range(5):  # reads only: the watchdog stays unarmed
                assert not c.read_holding_registers(16, count=25, device_id=1).isError()
            steps0 = emu.call(lambda r: r.plant_steps)
            time.sleep(0.3)
            assert emu.call(lambda r: r.plant_steps) == steps0  # nothing ran meanwhile
            t_req = time.monotonic()
            assert not c.read_holding_registers(16, count=25, device_id=1).isError()
            steps1, plant_t, t0 = emu.call(lambda r: (r.plant_steps, r.state.t_s, r.t0_wall_s))
            # the request caught up the 0.3 s (the part beyond late_threshold_s in coarser
            # steps), to its arrival time
            assert steps1 - steps0 >= 0.25 / 1e-3
            assert abs((t0 + plant_t) - t_req) < 0.005
        finally:
            c.close()


def test_on_demand_catch_up_matches_a_step_by_step_clock_with_the_watchdog_trip():
    """Commands with currents, then silence: the watchdog trips inside a long catch-up. The
    on-demand rig (one request at the end) and a rig ticked before every plant step agree."""
    kw = dict(design="after", mode="realtime", script=HAND_DOC, watchdog_timeout_ms=20,
              plant_step_s=3e-4, now_s=0.0)
    lazy, ticked = build_rig(**kw), build_rig(**kw)
    cur = (300, 300, 300, 300)  # mA
    for rig in (lazy, ticked):
        for k in range(1, 11):  # 10 commands, 1 ms apart
            handle_pdu(rig, 1, _fc23(k, cur), k * 1e-3)
        assert rig.amp.output_a == (0.3, 0.3, 0.3, 0.3)
    t_end = 0.055  # a backlog below late_threshold_s (0.05 s): all in the fine step
    t = 0.01
    while t < t_end:  # the reference: a clock that ticks every plant step
        t += 3e-4
        ticked.tick(min(t, t_end))
    lazy.on_request(t_end)
    ticked.on_request(t_end)
    for rig in (lazy, ticked):
        assert rig.amp.faults & R.FaultBits.WATCHDOG
        assert rig.amp.output_a == (0.0, 0.0, 0.0, 0.0)
    assert lazy.state.t_s == ticked.state.t_s
    assert lazy.state.q == ticked.state.q
    assert lazy.state.v == ticked.state.v


@settings(max_examples=40)
@given(level=st.sampled_from(["rigid", "kinematic"]), lag=st.booleans(),
       cur=st.tuples(*[st.floats(0.0, 2.0)] * 4), dt=st.floats(1e-5, 2e-3),
       n=st.integers(1, 5))
def test_rest_step_equals_the_full_step(level, lag, cur, dt, n):
    plant = Plant(DESIGN, None, PlantConfig(fidelity=Fidelity(level=level, brake_lag=lag)))
    s = plant.initial_state()
    cmd = PlantCommand(cur)
    for _ in range(n):
        full = plant.step(s, cmd, dt)
        rest = plant.rest_step(s, cmd, dt)
        assert rest is not None
        for name in full._fields:
            if name == "m":  # a cache of M(q): None means "recompute"
                continue
            assert getattr(rest, name) == getattr(full, name), name
        s = full


def test_a_watchdog_trip_while_idle_is_noted_and_cleared_not_latched():
    dev = FakeDevice(_frame())
    loop = _loop(dev, idle_rate_hz=None)
    try:
        assert wait_until(lambda: loop._fresh_cycles >= 3)
        dev.faults = int(R.FaultBits.WATCHDOG)
        assert wait_until(lambda: any(w.fault_reset for w in dev.writes[-20:]))
        assert loop.state is State.IDLE
        assert any("watchdog tripped while idle" in f[2] for f in loop.fault_log)
        with pytest.raises(LoopRefused, match="fresh sensor data|faults"):
            loop.request("arm")  # not while the rig still reports it
        dev.faults = 0  # the rig cleared it on the reset edge
        assert wait_until(lambda: loop._fresh_cycles >= 3)
        loop.request("arm")
        assert loop.state is State.ARMED
        dev.faults = int(R.FaultBits.WATCHDOG)  # armed: a trip latches
        assert wait_until(lambda: loop.state is State.FAULTED)
    finally:
        loop.stop()


BUDGET = r"""
import json, os
from brakebench.realtime.scheduling import Scheduling
s = Scheduling("fifo", budget=0.5, window_s=0.1)
out = {"refused": s.refused, "start": os.sched_getscheduler(0) == os.SCHED_FIFO}
s.charge(0.01, 0.0)
out["under"] = os.sched_getscheduler(0) == os.SCHED_FIFO
s.charge(0.05, 0.05)  # 60 ms of 100: over half the window
out["over"] = os.sched_getscheduler(0) == os.SCHED_FIFO
out["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
s.charge(0.001, 0.11)  # the next window
out["next"] = os.sched_getscheduler(0) == os.SCHED_FIFO
out["demotions"] = s.demotions
s.release()  # shutting down: an ordinary process for good
out["released"] = os.sched_getscheduler(0) == os.SCHED_OTHER
s.charge(0.001, 0.25)  # a later window does not promote it again
out["after_release"] = os.sched_getscheduler(0) == os.SCHED_FIFO
print(json.dumps(out))
"""


def test_fifo_emulator_drops_to_normal_scheduling_when_its_budget_is_spent(tmp_path):
    import json
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", BUDGET], capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    if out["refused"]:
        pytest.skip(f"SCHED_FIFO not permitted here: {out['refused']}")
    assert out == {"refused": None, "start": True, "under": True, "over": False, "nice": -10,
                   "next": True, "demotions": 1, "released": True, "after_release": False}


def test_scheduling_is_validated():
    from brakebench.realtime.scheduling import Scheduling

    with pytest.raises(ValueError, match="priority"):
        Scheduling("turbo")
    with pytest.raises(ValueError, match="budget"):
        Scheduling("normal", budget=0.0)


CLAIM = r"""
import sys, time
from brakebench.realtime.cpus import claim_rt_cpu
print(claim_rt_cpu(), flush=True)
sys.stdin.readline()  # hold the claim until told
"""


def test_two_benches_claim_different_cpus(tmp_path):
    import os
    import subprocess
    import sys

    cpus = sorted(os.sched_getaffinity(0), reverse=True)
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # a private set of claims
    procs = [subprocess.Popen([sys.executable, "-c", CLAIM], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    try:
        got = [int(p.stdout.readline()) for p in procs]
    finally:
        for p in procs:
            p.communicate("\n", timeout=30)
    if len(cpus) >= 2:
        assert sorted(got, reverse=True) == cpus[:2]  # the highest free one each
    else:
        assert got == [cpus[0], cpus[0]]  # one CPU: they share it
    # the claims end with the processes
    p = subprocess.run([sys.executable, "-c", CLAIM], input="\n", capture_output=True,
                       text=True, env=env, timeout=30)
    assert int(p.stdout.split()[0]) == cpus[0]


def test_cpu_meter_reports_rates_over_its_window():
    import os
    import threading

    from brakebench.realtime.accounting import CpuMeter, rt_budget

    m = CpuMeter(min_window_s=0.2)
    pids = {"me": os.getpid()}
    tid = threading.get_native_id()
    first = m.sample(pids, tid)
    assert first["window_s"] is None  # one sample is no rate yet
    t_end = time.perf_counter() + 0.3
    while time.perf_counter() < t_end:  # busy: this process uses CPU meanwhile
        pass
    r = m.sample(pids, tid)
    assert r["window_s"] >= 0.2
    assert r["cpu_pct"]["me"] > 10.0
    assert r["loop_wait_ms_per_s"] is not None and r["loop_wait_ms_per_s"] >= 0.0
    assert m.sample(pids, tid) is r  # within the window: the same figures
    assert set(rt_budget()) == {"sched_rt_runtime_us", "sched_rt_period_us"}
