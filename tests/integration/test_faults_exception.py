"""Modbus exception replies injected by the emulator (``inject_exception_code``).

The rig refuses every request with an exception and executes nothing. The loop must latch
``faulted`` naming the exception and keep a running experiment's log; the brakes are released
by the zero-current command once the link answers again, and - while it does not - by the
amplifier's comms watchdog, which sees no valid command (realtime mode, where it runs on the
wall clock).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import State
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile
from brakebench.device.protocol import BrakeCommand, DeviceException
from brakebench.device.registers import FaultBits
from brakebench.emulator.server import run_emulator_in_thread
from brakebench.runtime.logwriter import LogWriter, read_log
from support.loop import modbus_loop, wait_until


def _wait(pred, timeout_s=30.0):
    return wait_until(pred, timeout_s)


EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
DESIGN = load_design("after")
PROFILE = load_profile(None, DESIGN.limits)


def test_exception_replies_fault_the_running_loop_keep_the_log_and_release(tmp_path):
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 30.0  # still pressing when the fault comes
    exp = parse_experiment(doc)
    sink = LogWriter(tmp_path)
    with run_emulator_in_thread(design="after", mode="lockstep", script=doc) as emu:
        loop = modbus_loop(emu.port, DESIGN, "coercive", timeout_s=2.0, sink=sink)
        try:
            loop.request("start", "x1", exp)
            assert _wait(lambda: max(emu.call(lambda r: r.amp.output_a)) > 0.0), loop.fault
            emu.inject(exception_code=4)
            assert _wait(lambda: loop.state is State.FAULTED)
            assert "Modbus exception 4" in loop.fault, loop.fault
            s = loop.last_summary
            assert s["status"] == "faulted" and "Modbus exception 4" in s["reason"]
            assert sink.wait_idle(30.0)
            rows = read_log(s["log_path"]).num_rows
            assert rows > 0 and rows == s["cycles"], (rows, s["cycles"])
            # nothing was executed meanwhile: the amplifier still holds the last command
            assert max(emu.call(lambda r: r.amp.output_a)) > 0.0
            emu.inject(exception_code=0)
            # the link answers again: the loop reconnects and its first commands release
            assert _wait(lambda: emu.call(lambda r: r.amp.output_a) == (0.0,) * 4, 10.0)
            assert loop.state is State.FAULTED  # latched until an explicit reset
            assert _wait(lambda: loop._link_ok and loop._fresh_cycles > 3, 10.0)
            loop.request("reset")
            assert loop.state is State.IDLE
        finally:
            loop.stop()
            sink.close()


def test_while_the_rig_refuses_everything_its_watchdog_releases_the_brakes():
    with run_emulator_in_thread(design="after", mode="realtime") as emu:
        dev = ModbusDevice("127.0.0.1", emu.port, PROFILE, timeout_s=0.5)
        dev.connect()
        try:
            cur = (0.5, 0.5, 0.5, 0.5)
            for hb in range(1, 20):  # valid commands (a new heartbeat each) arm the watchdog
                dev.exchange(BrakeCommand(cur, hb))
                time.sleep(0.002)
            assert emu.call(lambda r: r.amp.output_a) == cur
            emu.inject(exception_code=4)
            with pytest.raises(DeviceException, match="Modbus exception 4"):
                dev.exchange(BrakeCommand(cur, 20))
            assert _wait(lambda: emu.call(lambda r: r.amp.output_a) == (0.0,) * 4, 10.0)
            assert emu.call(lambda r: r.amp.faults) & FaultBits.WATCHDOG
        finally:
            dev.close()
            emu.inject(exception_code=0)


def test_inject_exception_code_is_validated():
    with run_emulator_in_thread(design="after", mode="lockstep") as emu:
        for bad in (-1, 256, 1.5):
            with pytest.raises(ValueError, match="exception_code"):
                emu.inject(exception_code=bad)
