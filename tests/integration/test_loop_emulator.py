"""The loop over Modbus TCP against the emulator: faults by injection, reset, §8 end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import LoopRefused, State
from brakebench.device.profile import load_profile
from brakebench.emulator.server import run_emulator_in_thread
from support.loop import modbus_loop, wait_until

DESIGN = load_design("after")
PROFILE = load_profile(None, DESIGN.limits)
MOVING = {"hand": {"start_m": [0.28, 0.12], "segments": [
    {"kind": "circle", "center_m": [0.28, 0.10], "radius_m": 0.02, "speed_m_per_s": 0.1,
     "turns": 50}]}, "fidelity": "kinematic"}
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _loop(port, design=DESIGN, controller="coercive", timeout_s=0.5):
    return modbus_loop(port, design, controller, timeout_s)


@pytest.mark.parametrize("fault,expect", [
    ("amplifier_fault", "AMPLIFIER"),
    ("estop", "ESTOP"),
    ("reply_delay_s", "timeout"),
    ("drop_connections", "disconnected"),
    ("freeze_encoders", "encoders inconsistent"),
])
def test_injected_fault_releases_latches_and_resets(fault, expect):
    with run_emulator_in_thread(design="after", mode="lockstep", script=MOVING) as emu:
        loop = _loop(emu.port)
        try:
            loop.request("arm")
            value = {"reply_delay_s": 1.0, "freeze_encoders": [3]}.get(fault, True)
            emu.inject(**{fault: value})
            assert wait_until(lambda: loop.state is State.FAULTED), fault
            assert expect in loop.fault
            with pytest.raises(LoopRefused):
                loop.request("arm")
            if fault in ("amplifier_fault", "estop"):
                with pytest.raises(LoopRefused, match="not healthy"):
                    loop.request("reset")  # the cause is still there
            # the brakes were released: the rig reports zero output current
            assert wait_until(lambda: loop._last_frame is not None
                         and max(loop._last_frame.current_a) == 0.0)
            emu.inject(**{fault: 0 if fault == "freeze_encoders" else False})
            if fault == "freeze_encoders":
                # the frozen shaft's count jumped: the pose is consistent again once unfrozen
                pass
            assert wait_until(lambda: loop._link_ok and loop._fresh_cycles > 3, 5.0)
            loop.request("reset")
            assert loop.state is State.IDLE and loop.fault is None
            loop.request("arm")
            assert loop.state is State.ARMED
        finally:
            loop.stop()


def test_lost_emulator_faults_and_reconnect_is_refused_until_it_is_back():
    emu = run_emulator_in_thread(design="after", mode="lockstep", script=MOVING)
    loop = _loop(emu.port)
    try:
        loop.request("arm")
        emu.stop()
        assert wait_until(lambda: loop.state is State.FAULTED)
        assert any(w in loop.fault for w in ("disconnected", "timeout"))
        with pytest.raises(LoopRefused, match="no link"):
            loop.request("reset")
    finally:
        loop.stop()


@pytest.mark.parametrize("design", ["after", "before"])
@pytest.mark.parametrize("controller", ["passive", "approximation", "coercive"])
def test_wall_following_runs_end_to_end(design, controller):
    doc = json.loads(EXAMPLE.read_text())
    doc.update(design=design, controller=controller)
    # a shorter follow (1 s) keeps the suite fast; docs/control.md has the full runs
    doc["hand"]["segments"][2]["duration_s"] = 1.0
    exp = parse_experiment(doc)
    d = load_design(design)
    with run_emulator_in_thread(design=design, mode="lockstep", script=doc) as emu:
        loop = _loop(emu.port, d, controller, timeout_s=2.0)
        try:
            loop.request("start", "wf", exp)
            assert wait_until(lambda: loop.last_summary is not None, 60.0)
            s = loop.last_summary
            assert s["status"] == "completed", s
            assert s["max_penetration_m"] > 0  # the wall was reached
            assert s["distance_along_wall_m"] > 0.01  # and followed
            assert s["reference_forces_used"]
            assert 0.0 <= s["max_gamma_deg"] <= 180.0
        finally:
            loop.stop()
