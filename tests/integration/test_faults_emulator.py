"""Stale samples and non-finite sensor data injected by the emulator, seen by the real loop.

``brakebench.control.loop.ControlLoop`` with ``brakebench.device.modbus.ModbusDevice`` over loopback
TCP against the in-thread lockstep emulator (the §8 wall scene, so the brakes carry current), armed
or running an experiment with a log. The emulator freezes its input image
(``inject_freeze_sample``) or serves NaN/inf on a force channel; the loop must latch the
right fault, the commands it writes from then on must be zero currents with ENABLE off (read
back from the emulator's amplifier: the frozen image cannot show them), and a running
experiment's log must keep its rows.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import State
from brakebench.emulator import sensors
from brakebench.emulator.server import run_emulator_in_thread
from brakebench.runtime.logwriter import LogWriter, read_log
from support.loop import modbus_loop, wait_until


def _wait(pred, timeout_s=30.0):
    return wait_until(pred, timeout_s)


EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
DESIGN = load_design("after")


def _record_commands(emu) -> list:
    """From now on, every command the emulated amplifier receives: (bits, heartbeat, currents)."""
    seen: list = []

    def install(rig):
        original = rig.amp.command

        def command(bits, heartbeat, current_a, now_s):
            seen.append((bits, heartbeat, tuple(current_a)))
            return original(bits, heartbeat, current_a, now_s)

        rig.amp.command = command

    emu.call(install)
    return seen


@pytest.mark.parametrize("fault,phase,expect", [
    ({"freeze_sample": True}, "armed", "stale sample counter"),
    ({"freeze_sample": True}, "running", "stale sample counter"),
    ({"force_x_nonfinite": "nan"}, "running", "non-finite sensor data"),
    ({"force_y_nonfinite": "inf"}, "armed", "non-finite sensor data"),
], ids=["stale-armed", "stale-running", "nan-running", "inf-armed"])
def test_injected_sensor_fault_releases_latches_and_keeps_the_log(tmp_path, fault, phase,
                                                                  expect):
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 30.0  # still pressing when the fault comes
    exp = parse_experiment(doc)
    sink = LogWriter(tmp_path)
    with run_emulator_in_thread(design="after", mode="lockstep", script=doc) as emu:
        loop = modbus_loop(emu.port, DESIGN, "coercive", timeout_s=2.0, sink=sink)
        try:
            if phase == "armed":
                loop.request("set_walls", exp.walls)
                loop.request("arm")
            else:
                loop.request("start", "f1", exp)
            # the handle reaches the wall and the brakes carry current
            assert _wait(lambda: max(emu.call(lambda r: r.amp.output_a)) > 0.0), loop.fault
            assert loop.state is (State.ARMED if phase == "armed" else State.RUNNING)
            seen = _record_commands(emu)
            emu.inject(**fault)
            assert _wait(lambda: loop.state is State.FAULTED)
            assert expect in loop.fault, loop.fault
            # the release and every command after it: zero currents, ENABLE off
            assert _wait(lambda: len(seen) > 5 and any(not b & 1 for b, _, _ in seen))
            first = next(i for i, (b, _, _) in enumerate(seen) if not b & 1)
            assert all(c == (0.0,) * 4 and not b & 1 for b, _, c in seen[first:]), seen
            # before the fault was seen the brakes still carried current (the release is real)
            assert first >= 1 and any(max(c) > 0.0 for _, _, c in seen[:first]), seen
            out, cmd_regs, measured = emu.call(lambda r: (
                r.amp.output_a,
                [r._value(f"brake{i}_current_cmd_a") for i in (1, 2, 3, 4)],
                sensors.brake_currents_a(r.plant, r.state)))
            assert out == (0.0,) * 4 and cmd_regs == [0.0] * 4
            assert max(measured) == 0.0  # the plant's brakes were released
            if phase == "running":
                assert _wait(lambda: loop.last_summary is not None)  # after the release rows
                s = loop.last_summary
                assert s["status"] == "faulted" and expect in s["reason"]
                assert sink.wait_idle(30.0)
                rows = read_log(s["log_path"]).num_rows  # the running cycles, then the release
                assert rows > 0 and s["cycles"] <= rows <= s["cycles"] + loop.cfg.release_cycles, (
                    rows, s["cycles"])
                saved = json.loads((Path(s["log_path"]) / "summary.json").read_text())
                assert saved["status"] == "faulted"
            # the cause goes away: a reset brings the bench back to idle
            emu.inject(**{k: 0 for k in fault})
            assert _wait(lambda: loop._link_ok and loop._fresh_cycles > 3, 10.0)
            loop.request("reset")
            assert loop.state is State.IDLE and loop.fault is None
        finally:
            loop.stop()
            sink.close()
