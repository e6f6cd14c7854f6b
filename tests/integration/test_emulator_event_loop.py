"""The emulator's event loop (``--event-loop``): uvloop and asyncio's own serve the same."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from brakebench.device import registers as R
from brakebench.device.modbus import ModbusDevice
from brakebench.device.protocol import BrakeCommand
from brakebench.emulator import eventloop as S
from brakebench.emulator.eventloop import timer_delay_s
from brakebench.emulator.server import run_emulator_in_thread
from pymodbus.client import ModbusTcpClient

LOOPS = ["uvloop", "asyncio"]
DOC = {"name": "t", "duration_s": 1.0,
       "hand": {"start_m": [0.3, 0.05], "segments": [
           {"kind": "line", "to_m": [0.33, 0.05], "speed_m_per_s": 0.1}]}}


def test_auto_is_uvloop_where_installed_and_names_are_checked(monkeypatch) -> None:
    assert S.resolve_event_loop("auto") == "uvloop"  # a dependency on this platform
    assert S.resolve_event_loop("asyncio") == "asyncio"
    with pytest.raises(ValueError, match="event_loop: must be one of"):
        S.resolve_event_loop("trio")
    monkeypatch.setattr(S.importlib.util, "find_spec", lambda name: None)
    assert S.resolve_event_loop("auto") == "asyncio"
    with pytest.raises(ValueError, match="uvloop is not installed"):
        S.resolve_event_loop("uvloop")


def test_timers_never_fire_early_on_uvloops_millisecond_clock() -> None:
    uv = type("Loop", (), {"__module__": "uvloop.loop"})()
    plain = type("Loop", (), {"__module__": "asyncio.unix_events"})()
    assert timer_delay_s(uv, 0.0004) == pytest.approx(0.001)
    assert timer_delay_s(uv, 0.0201) == pytest.approx(0.021)
    assert timer_delay_s(uv, 0.002) == pytest.approx(0.002)
    assert timer_delay_s(plain, 0.0004) == 0.0004
    assert timer_delay_s(uv, -1.0) == timer_delay_s(plain, 0.0) == 0.0


def test_both_loops_give_the_same_lockstep_frames() -> None:
    frames = {}
    for loop in LOOPS:
        with run_emulator_in_thread(design="after", mode="lockstep", script=DOC,
                                      event_loop=loop) as emu:
            assert S.event_loop_name(emu._loop) == loop
            # the frames are compared, not the timing: a stall of the shared host (the
            # emulator's thread shares this process's GIL) must not end the run
            dev = ModbusDevice("127.0.0.1", emu.port, timeout_s=1.0)
            dev.connect()
            try:
                frames[loop] = [dev.exchange(BrakeCommand((0.2, 0.0, 0.1, 0.0), hb))
                                for hb in range(1, 200)]
            finally:
                dev.close()
    assert frames["uvloop"] == frames["asyncio"]


@pytest.mark.parametrize("loop", LOOPS)
def test_reply_delay_is_never_short_and_the_watchdog_trips(loop) -> None:
    with run_emulator_in_thread(mode="realtime", watchdog_timeout_ms=20,
                                  event_loop=loop) as emu:
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=10, retries=0)
        assert c.connect()
        try:
            sig = R.DEFAULT_MAP["map_version"]
            emu.inject(reply_delay_s=0.0305)
            for _ in range(3):
                t0 = time.monotonic()
                rr = c.read_holding_registers(sig.address, count=1, device_id=sig.unit_id)
                assert not rr.isError() and rr.registers[0] == R.MAP_VERSION
                assert time.monotonic() - t0 >= 0.030  # held back, not answered early
            emu.inject(reply_delay_s=0.0)
            dev = ModbusDevice("127.0.0.1", emu.port)
            dev.connect()
            try:
                assert not dev.exchange(BrakeCommand((1.0,) * 4, 1, enable=True)).faults
                # no further command: the server's own timer trips the watchdog
                deadline = time.monotonic() + 10
                while not emu.call(lambda rig: rig.amp.fault_bits) & R.FaultBits.WATCHDOG:
                    assert time.monotonic() < deadline, "the watchdog did not trip"
                    time.sleep(0.01)
            finally:
                dev.close()
        finally:
            c.close()


@pytest.mark.parametrize("loop", LOOPS)
def test_the_cli_says_which_loop_it_runs(loop) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "brakebench.emulator", "--port", "0",
                             "--mode", "realtime", "--event-loop", loop],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert f"event loop {loop}," in line
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()


def test_a_bad_event_loop_is_one_line_and_exit_2() -> None:
    r = subprocess.run([sys.executable, "-m", "brakebench.emulator", "--event-loop", "trio"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--event-loop" in r.stderr


def test_the_spin_covers_its_quantile_of_the_overshoot() -> None:
    import numpy as np
    from brakebench.control.loop import DeadlineWait, LoopConfig

    over = np.arange(256) * 1e-6  # 0 .. 255 µs
    for q, want_us in ((0.5, 127 + 10), (0.9, 229 + 10), (0.0, 30), (0.99, 200)):
        # + 10 µs, within [spin_min_s 30 µs, spin_s 200 µs]
        w = DeadlineWait(LoopConfig(spin_quantile=q))
        assert w.adapt(over) == pytest.approx(min(want_us, 200) * 1e-6)
    with pytest.raises(ValueError, match="spin_quantile"):
        LoopConfig(spin_quantile=1.5)


def test_the_wait_adapts_its_spin_to_the_sleeps_it_measures() -> None:
    """A fake clock whose sleeps overshoot by 40 µs: after 256 sleeps the spin is 50 µs."""
    from brakebench.control.loop import DeadlineWait, LoopConfig

    now = [0.0]

    def perf():
        now[0] += 1e-7  # each reading moves the clock on a little, so the spin ends
        return now[0]

    def sleep(s):
        now[0] += s + 40e-6

    w = DeadlineWait(LoopConfig(spin_quantile=0.9))
    assert w.spin_s == pytest.approx(200e-6)
    for k in range(1, 257):
        w(k * 1e-3, perf, sleep)
        assert now[0] >= k * 1e-3  # never returns before its deadline
    assert w.spin_s == pytest.approx(50e-6, abs=1e-6)
