"""The plant step's two engines: one kernel source (emulator/kernels/plant.py), interpreted
(``engine="python"``) and compiled with numba (``engine="compiled"``), computes the same
floats, step by step and over batched trajectories, catch-ups and refusals; which engine runs
where.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import Fidelity, parse_experiment, parse_hand
from brakebench.device.registers import FaultBits
from brakebench.emulator.plant import Plant, PlantCommand, PlantConfig, pieces
from brakebench.emulator.rig import EmulatedRig, RigOptions
from brakebench.emulator.scene import Scene
from brakebench.emulator.server import build_rig, resolve_engine
from hypothesis import given, settings
from hypothesis import strategies as st

from brakebench import jit

pytestmark = pytest.mark.skipif(not jit.available(), reason="numba is not installed")

ROOT = Path(__file__).resolve().parents[2]
WALL = parse_experiment(json.loads((ROOT / "examples" / "wall_following.json").read_text()))
DESIGNS = {n: load_design(n) for n in ("after", "before")}
CIRCLE_HAND = parse_hand({
    "start_m": [0.28, 0.12], "stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0,
    "segments": [{"kind": "hold", "duration_s": 0.01},
                 {"kind": "circle", "center_m": [0.26, 0.1], "radius_m": 0.03,
                  "speed_m_per_s": 0.2, "turns": 1.5, "press_n": [1.0, -2.0]},
                 {"kind": "line", "to_m": [0.3, 0.05], "speed_m_per_s": 0.1}]})
PRESS_IN_HAND = parse_hand({
    "start_m": [0.29, 0.1], "stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0,
    "segments": [{"kind": "circle", "center_m": [0.26, 0.1], "radius_m": 0.03,
                  "speed_m_per_s": 0.15, "turns": 1.0, "press_in_n": 3.0}]})
PATH_HAND = parse_hand({
    "start_m": [0.28, 0.12], "stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0,
    "segments": [{"kind": "follow_path", "speed_m_per_s": 0.1, "press_left_n": 2.0,
                  "path": {"kind": "polyline", "points_m": [[0.28, 0.12], [0.25, 0.08],
                                                           [0.3, 0.05]]}}]})
#: the hand drags the handle out of the workspace: stops at the reach boundary
FAR_HAND = parse_hand({
    "start_m": [0.28, 0.12], "stiffness_n_per_m": 2000.0,
    "segments": [{"kind": "line", "to_m": [0.9, 0.6], "speed_m_per_s": 1.0},
                 {"kind": "line", "to_m": [0.0, 0.0], "speed_m_per_s": 1.0}]})
HANDS = {"wall": WALL.hand, "circle": CIRCLE_HAND, "press_in": PRESS_IN_HAND,
         "path": PATH_HAND, "far": FAR_HAND}


def _same(a, b) -> None:
    """Bit for bit: repr tells 0.0 from -0.0 and shows every digit."""
    assert repr(a) == repr(b)


def _pair(design, hand, lag: bool):
    fid = Fidelity(level="rigid", brake_lag=lag)
    return (Plant(design, hand, PlantConfig(fidelity=fid, engine="python")),
            Plant(design, hand, PlantConfig(fidelity=fid, engine="compiled")))


def test_engine_choice() -> None:
    assert resolve_engine("auto", "lockstep") == "python"
    assert resolve_engine("auto", "realtime", moves=False) == "python"
    assert resolve_engine("auto", "realtime") == "compiled"
    assert build_rig(mode="realtime").plant.engine == "python"  # no hand: never leaves rest
    script = str(ROOT / "examples" / "wall_following.json")
    assert build_rig(mode="realtime", script=script).plant.engine == "compiled"
    assert build_rig(mode="lockstep", script=script).plant.engine == "python"
    assert build_rig(mode="lockstep", script=script, plant_engine="compiled").plant.engine == \
        "compiled"
    with pytest.raises(ValueError, match="plant_engine"):
        resolve_engine("fast", "realtime")
    with pytest.raises(ValueError, match="engine"):
        PlantConfig(engine="fast")
    # karnopp and kinematic plants have no compiled step: the Python one runs
    d = DESIGNS["after"]
    assert Plant(d, WALL.hand, PlantConfig(fidelity=Fidelity(level="rigid"), integrator="karnopp",
                                           engine="compiled")).engine == "python"
    assert Plant(d, WALL.hand, PlantConfig(fidelity=Fidelity(level="kinematic"),
                                           engine="compiled")).engine == "python"


@settings(max_examples=100, deadline=None)
@given(design=st.sampled_from(sorted(DESIGNS)), lag=st.booleans(), hand=st.booleans(),
       x=st.floats(0.2, 0.34), y=st.floats(-0.1, 0.15),
       v=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
       cur=st.tuples(*[st.sampled_from([0.0, 1e-9, 0.01, 0.3, 1.0, 2.0, 50.0])] * 4),
       dt=st.sampled_from([1e-5, 1e-4, 2.5e-4, 1e-3, 5e-3]), t=st.floats(0.0, 5.0))
def test_one_step_is_the_same_in_both_engines(design, lag, hand, x, y, v, cur, dt, t) -> None:
    py, cc = _pair(DESIGNS[design], WALL.hand if hand else None, lag)
    try:
        s0 = py.initial_state((x, y))
    except ValueError:
        return  # not a reachable working-mode pose
    s0 = s0._replace(v=v, t_s=t, torque_nm=(0.1, 0.2, 0.0, 0.05))
    cmd = PlantCommand(cur)
    a, b = py.step(s0, cmd, dt), cc.step(s0, cmd, dt)
    _same(a, b)
    _same(py.step(a, cmd, dt), cc.step(b, cmd, dt))  # and from the compiled side's arrays


@pytest.mark.parametrize("design", sorted(DESIGNS))
@pytest.mark.parametrize("hand", sorted(HANDS))
def test_batched_trajectory_is_the_python_trajectory(design: str, hand: str) -> None:
    """§8's hand (line, follow_wall, hold), a circle, a circle pressed toward its centre, a
    polyline followed with a side press (its target from Python) and a drag past the reach
    boundary (stops), 1 s in batches of four 0.25 ms steps, the currents switching between
    light and saturating every 0.1 s: every batch's state equal."""
    py, cc = _pair(DESIGNS[design], HANDS[hand], lag=True)
    assert (pieces(cc.hand) is None) == (hand == "path")
    a = b = py.initial_state()
    moved = 0.0
    for i in range(1000):
        cmd = PlantCommand((0.6, 0.3, 0.2, 0.5) if (i // 100) % 2 else (0.02, 0.01, 0.0, 0.05))
        for _ in range(4):
            a = py.step(a, cmd, 2.5e-4)
        b = cc.advance(b, cmd, 2.5e-4, 4)
        _same(a, b)
        moved = max(moved, math.hypot(a.kin.px - 0.28, a.kin.py - 0.12))
    assert moved > 0.01  # the handle did move
    assert (a.limit_hits > 0) == (hand == "far")


def test_stops_and_refusals_match() -> None:
    """A push into the reach boundary is refused (inelastic stop) the same way; a non-finite
    current raises the Python step's error."""
    py, cc = _pair(DESIGNS["after"], None, lag=False)
    s0 = py.initial_state((0.2, 0.0))._replace(v=(-400.0, 400.0))
    a, b = py.step(s0, PlantCommand(), 5e-3), cc.step(s0, PlantCommand(), 5e-3)
    assert a.limit_hits == 1
    _same(a, b)
    with pytest.raises(ValueError, match="current_a"):
        cc.step(s0, PlantCommand((math.nan, 0.0, 0.0, 0.0)), 1e-3)
    with pytest.raises(ValueError, match="current_a"):
        cc.advance(s0, PlantCommand((0.0, math.inf, 0.0, 0.0)), 1e-3, 3)


def test_a_hand_without_a_piece_table_takes_its_targets_from_python() -> None:
    """A circle run as if its pieces had no compiled form, and replay's recorded hands (force
    and target): the compiled step takes their targets from Python, one step at a time."""
    t = [0.001 * i for i in range(1, 401)]
    recorded = [parse_hand(doc) for doc in (
        {"kind": "recorded_force", "start_m": [0.28, 0.12], "t_s": t,
         "force_n": [[2.0, -1.0 + 0.01 * i] for i in range(400)]},
        {"kind": "recorded_target", "start_m": [0.28, 0.12], "t_s": t,
         "stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0,
         "target_m": [[0.28 - 0.0001 * i, 0.12 - 0.0001 * i] for i in range(400)]})]
    for hand in (CIRCLE_HAND, *recorded):
        py, cc = _pair(DESIGNS["after"], hand, lag=False)
        if hand is CIRCLE_HAND:
            fn, P, S, inp, out, _ = cc._jit
            cc._jit = (fn, P, S, inp, out, None)
        else:
            assert pieces(cc.hand) is None and cc.engine == "compiled"
        a = b = py.initial_state((0.28, 0.12))
        for _ in range(100):
            for _ in range(4):
                a = py.step(a, PlantCommand((0.05, 0.05, 0.0, 0.0)), 2.5e-4)
            b = cc.advance(b, PlantCommand((0.05, 0.05, 0.0, 0.0)), 2.5e-4, 4)
        _same(a, b)
        assert math.hypot(*a.v) > 0.0


def _rig(engine: str) -> EmulatedRig:
    scene = Scene(hand=CIRCLE_HAND, fidelity=Fidelity(level="rigid"))
    return EmulatedRig(DESIGNS["after"], scene, RigOptions(mode="realtime"),
                       PlantConfig(fidelity=scene.fidelity, engine=engine), now_s=0.0)


def test_realtime_catch_up_in_one_call_lands_the_watchdog_trip_at_its_step() -> None:
    """Both engines: command once, then catch up 48 ms in one request. The 50 ms watchdog
    trips inside the catch-up; the steps after it run released, in both."""
    rigs = {e: _rig(e) for e in ("python", "compiled")}
    for rig in rigs.values():
        rig.on_request(0.0)
        rig.amp.command(1, 1, (1.0, 1.0, 1.0, 1.0), 0.0)  # ENABLE, first heartbeat
        rig._tick_released(0.0)
        assert rig.advance_to(0.01) == 40
    assert rigs["python"].state.torque_nm != (0.0,) * 4
    _same(rigs["python"].state, rigs["compiled"].state)
    for rig in rigs.values():
        rig.advance_to(0.058)
        assert rig.amp.faults & FaultBits.WATCHDOG
    a, b = rigs["python"].state, rigs["compiled"].state
    assert a.steps == 232 and a.torque_nm == (0.0,) * 4
    _same(a, b)
    assert math.hypot(*a.v) > 0.01  # released, the hand moves the handle
    assert rigs["python"].plant_steps == rigs["compiled"].plant_steps
    assert rigs["python"].sample_counter == rigs["compiled"].sample_counter


def test_a_lockstep_period_of_several_compiled_steps_is_one_call_with_the_same_state() -> None:
    """Lockstep with a plant step below the period: the compiled engine runs the period's
    steps in one ``Plant.advance`` call; the state is the one its steps one at a time give."""
    script = str(ROOT / "examples" / "wall_following.json")
    batched = build_rig(mode="lockstep", script=script, plant_step_s=1e-4,
                        plant_engine="compiled")
    single = build_rig(mode="lockstep", script=script, plant_step_s=1e-4,
                       plant_engine="compiled")
    calls = []
    advance = batched.plant.advance
    batched.plant.advance = lambda *a: calls.append(a[3]) or advance(*a)
    for rig in (batched, single):
        rig.amp.command(1, 1, (0.03, 0.01, 0.0, 0.02), 0.0)
    for _ in range(500):  # through the hold and into the line segment
        batched.step_period()
        cmd = PlantCommand(single.amp.output_a)
        for _ in range(10):
            single.state = single.plant.step(single.state, cmd, 1e-4)
        single.plant_steps += 10
    assert calls == [10] * 500
    assert batched.state == single.state and batched.plant_steps == single.plant_steps == 5000
    assert batched.state.kin.px > 0.281  # the hand pulled the handle along its line
