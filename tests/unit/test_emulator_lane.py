"""The realtime emulator's request path in fewer calls: the compiled catch-up
(``Plant.catch_up``, ``kernels.plant.catch_up``) against the Python catch-up loop it replaces,
and the cycle's FC23 lane (``EmulatedRig.fc23_cycle``) against ``handle_pdu``.

Both must be the same computation, not an approximation: replies byte for byte, states field
for field, counters and faults equal.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from brakebench.device.modbus import ModbusDevice
from brakebench.device.protocol import BrakeCommand
from brakebench.device.registers import FaultBits
from brakebench.emulator.modbus_tcp import (
    Arbiter,
    ListTransport,
    ModbusServerProtocol,
    handle_pdu,
)
from brakebench.emulator.server import build_rig
from hypothesis import example, given, settings
from hypothesis import strategies as st

from brakebench import jit

pytestmark = pytest.mark.skipif(not jit.available(), reason="numba is not installed")

ROOT = Path(__file__).resolve().parents[2]
WALL_DOC = json.loads((ROOT / "examples" / "wall_following.json").read_text())
CIRCLE_DOC = {"hand": {
    "start_m": [0.28, 0.12], "stiffness_n_per_m": 300.0, "damping_ns_per_m": 5.0,
    "segments": [{"kind": "hold", "duration_s": 0.01},
                 {"kind": "circle", "center_m": [0.26, 0.1], "radius_m": 0.03,
                  "speed_m_per_s": 0.2, "turns": 1.5, "press_n": [1.0, -2.0]},
                 {"kind": "line", "to_m": [0.3, 0.05], "speed_m_per_s": 0.1}]},
    "fidelity": {"level": "rigid"}}
SCENES = {"wall_following": WALL_DOC, "circle": CIRCLE_DOC}


def _pair(doc: dict, **kw):
    """Two realtime rigs with the compiled plant: the compiled catch-up, and the Python loop."""
    fast = build_rig(script=doc, mode="realtime", now_s=0.0, plant_engine="compiled", **kw)
    ref = build_rig(script=doc, mode="realtime", now_s=0.0, plant_engine="compiled", **kw)
    assert fast.plant.can_catch_up
    ref.plant.can_catch_up = False
    return fast, ref


def _same(a, b) -> None:
    assert a.state == b.state
    assert (a.sample_counter, a.late_steps, a.plant_steps) == (
        b.sample_counter, b.late_steps, b.plant_steps)
    assert a.amp.state == b.amp.state


#: a request schedule: (gap before it [ms], currents [A], new heartbeat?, fault reset?)
REQUEST = st.tuples(
    st.sampled_from([0.25, 0.7, 1.0, 1.0, 1.0, 1.3, 2.0, 12.0, 49.0, 51.0, 80.0, 240.0]),
    st.tuples(*[st.sampled_from([0.0, 0.05, 0.3, 1.0])] * 4),
    st.booleans(), st.booleans())


@settings(max_examples=40, deadline=None)
@given(scene=st.sampled_from(sorted(SCENES)), schedule=st.lists(REQUEST, min_size=1,
                                                                 max_size=60))
def test_the_compiled_catch_up_is_the_python_loop(scene, schedule) -> None:
    """Every request: the same states, sensor values, counters and faults, whatever the gaps
    (fine steps, a backlog past the late threshold caught up in coarse steps, watchdog trips
    inside a catch-up) and the commands (brakes on and off, a heartbeat that stops, resets)."""
    fast, ref = _pair(SCENES[scene])
    t, hb = 0.01, 0
    for rig in (fast, ref):
        rig.on_request(t)  # the plant's time starts here
    for gap_ms, cur, beat, reset in schedule:
        t += gap_ms * 1e-3
        hb += beat
        for rig in (fast, ref):
            rig.on_request(t)
            rig.amp.command(1 | (2 if reset else 0), hb & 0xFFFF, cur, t)
            rig.amp.tick(t)
        assert fast._input_values() == ref._input_values()
        _same(fast, ref)
    assert fast.plant_steps > 0


def test_a_catch_up_that_trips_the_watchdog_releases_the_brakes_at_its_step() -> None:
    """One request, then 120 ms of silence: the trip falls inside the catch-up, which goes on
    with the brakes released from the step after it, and the backlog past 50 ms runs in coarse
    steps counted late."""
    fast, ref = _pair(CIRCLE_DOC)
    for rig in (fast, ref):
        rig.on_request(0.0)
        rig.amp.command(1, 1, (1.0, 1.0, 1.0, 1.0), 0.0)
        rig.on_request(0.12)
        assert rig.amp.faults & FaultBits.WATCHDOG
        assert rig.state.torque_nm == (0.0,) * 4
        assert rig.late_steps > 0
    _same(fast, ref)
    assert fast._input_values() == ref._input_values()


def test_a_failed_compiled_step_leaves_the_arrays_as_they_were() -> None:
    """A non-finite current: the compiled catch-up says so and restores its state and output,
    and the rig's Python loop takes over (the compiled engine's own fallback)."""
    fast, ref = _pair(CIRCLE_DOC)
    plant = fast.plant
    fast.on_request(0.0)
    fast.on_request(0.002)
    _, _, S, _, out, _ = plant._jit
    s0, o0 = S.copy(), out.copy()
    res = plant.catch_up((math.nan, 0.0, 0.0, 0.0), 0.003, math.inf, 0.05, 2.5e-4, 1e-3)
    assert res[3] == 1.0 and res[0] == 0.0
    assert np.array_equal(S, s0) and np.array_equal(out, o0)
    ref.on_request(0.0)
    ref.on_request(0.002)
    _same(fast, ref)


def _frames(n: int, gaps_ms) -> list[tuple[float, bytes]]:
    """The bench's own FC23 frames (the link's exact bytes), one per request time."""
    from brakebench.device.fc23 import Fc23Link

    dev = ModbusDevice("127.0.0.1", 1)
    ((unit, (start, words)),) = dev._command_words(BrakeCommand((0.0,) * 4, 1, True)).items()
    sp = dev._in_spans[0]
    link = Fc23Link("x", 1, unit, sp.address, sp.count, start, len(words), 0.01)
    out, t = [], 0.01
    for i in range(n):
        t += gaps_ms[i % len(gaps_ms)] * 1e-3
        cur = (0.3 if (i // 40) % 2 else 0.0, 0.2, 0.0, 0.05)
        ((_, (_, w)),) = dev._command_words(BrakeCommand(cur, (i + 1) & 0xFFFF, True)).items()
        out.append((t, link.request_frame(i & 0xFFFF, w)))
    return out


def _mbap_split(frame: bytes) -> tuple[int, int, bytes]:
    tid, _, length, unit = struct.unpack_from(">HHHB", frame, 0)
    return tid, unit, bytes(frame[7 : 6 + length])


@pytest.mark.parametrize(("mode", "noise"), [("realtime", False), ("realtime", True),
                                             ("lockstep", False)])
def test_the_cycle_fc23_lane_answers_as_handle_pdu(mode: str, noise: bool) -> None:
    """The server's connection takes the lane for the bench's FC23 and gives the replies that
    ``handle_pdu`` gives, byte for byte; an FC3 read of the image afterwards too. While an
    injection is active the lane is not taken and the replies still agree. In realtime the
    lane from the command on is the compiled one (``kernels.reply.exchange``), with the force
    sensor's noise on or off."""
    doc = WALL_DOC
    if noise:
        doc = {**WALL_DOC, "seed": 7, "fidelity": {**WALL_DOC.get("fidelity", {}),
                                                   "sensor_noise": True}}
    lane = build_rig(script=doc, mode=mode, now_s=0.0)
    ref = build_rig(script=doc, mode=mode, now_s=0.0)
    assert lane.fc23_lane is not None
    assert (lane._lane_jit is not None) == (mode == "realtime")
    assert lane.plant.config.fidelity.sensor_noise == noise
    served = []
    cycle = lane.fc23_cycle
    lane.fc23_cycle = lambda pdu, now: served.append(now) or cycle(pdu, now)
    clock = [0.0]
    proto = ModbusServerProtocol(lane, set(), lambda: clock[0], None, Arbiter(lane))
    proto.connection_made(ListTransport())
    frames = _frames(400, [1.0, 1.0, 0.4, 1.6, 1.0, 30.0, 1.0, 1.0])
    inp = lane.fc23_lane
    fc3 = struct.pack(">BHH", 3, *struct.unpack_from(">HH", inp[1], 0))
    for i, (t, frame) in enumerate(frames):
        if i == 200:
            for rig in (lane, ref):
                rig.inject(freeze_sample=True, force_x_nonfinite="nan")
        if i == 260:
            for rig in (lane, ref):
                rig.inject(freeze_sample=False, force_x_nonfinite=False)
        clock[0] = t
        proto.data_received(frame)
        tid, unit, pdu = _mbap_split(frame)
        expect = handle_pdu(ref, unit, pdu, t)
        got_tid, got_unit, got = _mbap_split(proto.transport.out[-1])
        assert (got_tid, got_unit) == (tid, unit)
        assert got == expect, f"request {i}"
        if i % 50 == 49:  # the image holds what the lane handed out
            assert handle_pdu(lane, unit, fc3, t) == handle_pdu(ref, unit, fc3, t)
    assert 0 < len(served) < len(frames)  # taken, and not while injecting
    assert lane.state == ref.state
    assert (lane.sample_counter, lane.plant_steps) == (ref.sample_counter, ref.plant_steps)


def _low_first_map():
    """The default map with every 32-bit signal low word first."""
    from dataclasses import replace

    from brakebench.device import registers as R

    return R.RegisterMap("low-first", [
        replace(s, word_order=R.WordOrder.LOW_FIRST) if s.words == 2 else s
        for s in R.DEFAULT_MAP.signals])


def _rig_with(low_first: bool, **config):
    from dataclasses import replace

    from brakebench.device import registers as R
    from brakebench.emulator.build import _scene
    from brakebench.emulator.rig import EmulatedRig

    base = build_rig(script=WALL_DOC, mode="realtime", now_s=0.0,
                     regmap=_low_first_map() if low_first else R.DEFAULT_MAP)
    scene = _scene({**WALL_DOC, "seed": 3})
    rig = EmulatedRig(base.plant.design, scene, base.options,
                      replace(base.plant.config, **config), now_s=0.0)
    assert rig._lane_jit is not None
    return rig


_RIGS: dict = {}
ANGLE = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([0.0, -0.0, 1e17, -3e18, math.pi]))
FORCE = st.one_of(st.floats(-2e4, 2e4), st.sampled_from([1e39, -math.inf, math.nan]))
CURRENT = st.one_of(st.floats(0.0, 3.0), st.sampled_from([65.535, 65.5354, 70.0, -0.2,
                                                          math.nan, math.inf]))


def _amp(amp) -> tuple:
    """The amplifier's state and inputs, with their types."""
    return (amp.state, amp.inputs, tuple(type(x) for x in amp.state + amp.inputs))


@settings(max_examples=400, deadline=None)
@given(angles=st.tuples(*[ANGLE] * 4), force=st.tuples(FORCE, FORCE),
       currents=st.tuples(*[CURRENT] * 4), t_s=st.floats(0.0, 1e7),
       sensor=st.sampled_from([(False, (0.0, 0.0), 0.0), (True, (0.0, 0.0), 0.0),
                               (True, (0.3, -1.25), 0.01), (False, (2.0, 0.0), 0.25)]),
       low_first=st.booleans(),
       faults=st.integers(0, 15), bits=st.integers(0, 3), armed=st.booleans(),
       heartbeat=st.one_of(st.none(), st.integers(0, 65535)),
       inputs=st.tuples(st.booleans(), st.booleans(), st.booleans()),
       since_valid_s=st.sampled_from([0.0, 0.001, 0.05, 0.0500001, 0.0625, 0.2, -0.01]),
       timeout_s=st.sampled_from([0.05, 0.0625]), repeat=st.booleans(),
       command=st.tuples(st.integers(0, 65535), st.integers(0, 65535),
                         st.tuples(*[st.sampled_from([0, 1, 300, 2999, 3000, 3001, 65535])] * 4)),
       counters=st.tuples(st.integers(0, 2**40), st.integers(0, 2**40)))
@example(angles=(0.1, 0.2, 0.3, 0.4), force=(1.0, -2.0), currents=(0.3, 0.0, 0.0, 0.0), t_s=1.0,
         sensor=(False, (0.0, 0.0), 0.0), low_first=False, faults=0, bits=1, armed=True,
         heartbeat=7, inputs=(False, False, True), since_valid_s=0.0625, timeout_s=0.0625,
         repeat=True, command=(1, 0, (300, 0, 0, 0)), counters=(0, 5))  # the timeout exactly
def test_the_compiled_lane_is_the_python_lane(angles, force, currents, t_s, sensor, low_first,
                                              faults, bits, armed, heartbeat, inputs,
                                              since_valid_s, timeout_s, repeat, command,
                                              counters) -> None:
    """``EmulatedRig._lane_compiled`` -- the command decoded, ``Amplifier.command``, the read's
    ``tick`` and the reply, in one call -- gives the Python lane's reply bytes and amplifier
    state for any sensor values, amplifier state, command and counters: a new or repeated
    heartbeat, fault reset edges, over-current demands, the e-stop and amplifier-fault inputs,
    the watchdog before, exactly at and past its timeout, or off; angles whose counts pass
    int32 and int64, forces past float32's range and not finite, currents past the register's
    range and NaN, noise and quantisation on the force, 32-bit words in either order. Where
    the Python reply raises, the compiled lane raises the same. It draws the same noise and
    leaves the same frozen counts and image."""
    from brakebench.emulator.plant import Fidelity

    noisy, bias, resolution = sensor
    key = (sensor, low_first)
    if key not in _RIGS:
        _RIGS[key] = _rig_with(low_first, fidelity=Fidelity(level="rigid", sensor_noise=noisy),
                               force_bias_n=bias, force_resolution_n=resolution)
    rig = _RIGS[key]
    sv = rig.plant.sense_array()
    sv[:] = (*angles, *force, *currents, t_s)
    rig._sense_ok = True
    now = 128.0  # a binary-exact time: 0.0625 s before it is exact too
    amp = rig.amp
    amp.watchdog_timeout_s = timeout_s
    amp.estop_input, amp.amplifier_fault_input, amp.watchdog_enabled = inputs
    amp.load((faults, bits, 0.0, 0.1, 0.2, 0.3, -1 if heartbeat is None else heartbeat, armed,
              now - since_valid_s))
    rig.late_steps, rig.sample_counter = counters
    word, hb, raw = command
    if repeat and heartbeat is not None:
        hb = heartbeat  # not a valid command: the watchdog keeps its time
    cmd_codec = rig.regmap.span_codec(rig.regmap.command_spans()[0], "command")
    vals = {"command": word, "heartbeat": hb,
            **{f"brake{i + 1}_current_cmd_a": raw[i] * 0.001 for i in range(4)}}
    words = cmd_codec.encode([vals[n] for n in cmd_codec.names])
    pdu = bytes(10) + struct.pack(f">{len(words)}H", *words)
    (_, i_cmd, i_hb, pick), pk = rig._cmd_fast[1:], rig._packer.spans[0][4]
    amp_before = amp.state
    rng_before = rig.rng.getstate()

    def python_lane():
        v = rig._lane_decode(pdu, 10)
        amp.command(v[i_cmd], v[i_hb], pick(v), now)
        amp.tick(now)
        return rig._lane_head + rig._lane_encode(pk(rig._input_values()))

    def outcome(fn):
        try:
            return fn(), None
        except Exception as exc:  # noqa: BLE001 - the same error either way
            return None, type(exc)

    expect = outcome(python_lane)
    amp_after = _amp(amp)
    frozen, drawn = list(rig._frozen_counts), rig.rng.getstate()
    amp.load(amp_before)
    rig.rng.setstate(rng_before)
    rig._frozen_counts = (0, 0, 0, 0)
    got = outcome(lambda: rig._lane_compiled(pdu, now, pk))
    assert got == expect
    assert _amp(amp) == amp_after
    assert rig.rng.getstate() == drawn
    if expect[1] is None:
        assert list(rig._frozen_counts) == frozen
        iu, start, end, _, _ = rig._packer.spans[0]
        rig._pack_inputs(rig._pending)  # the image from the compiled reply ...
        image = rig.image[iu][start:end]
        rig.rng.setstate(rng_before)
        rig._pack_inputs(rig._input_values())  # ... is the Python path's
        assert image == rig.image[iu][start:end]


#: a lane request: (gap before it [ms], currents [A], new heartbeat?, enable?, fault reset?,
#: a fault input set or cleared before it)
LANE_REQUEST = st.tuples(
    st.sampled_from([0.25, 0.7, 1.0, 1.0, 1.0, 1.3, 2.0, 12.0, 49.0, 50.1, 51.0, 80.0, 240.0]),
    st.tuples(*[st.sampled_from([0.0, 0.05, 0.3, 1.0, 3.5])] * 4),
    st.booleans(), st.booleans(), st.booleans(),
    st.sampled_from([None, None, None, ("estop", True), ("estop", False),
                     ("amplifier_fault", True), ("amplifier_fault", False)]))


@settings(max_examples=25, deadline=None)
@given(scene=st.sampled_from(sorted(SCENES)), noise=st.booleans(),
       schedule=st.lists(LANE_REQUEST, min_size=1, max_size=60))
def test_the_whole_compiled_lane_answers_as_handle_pdu(scene, noise, schedule) -> None:
    """The realtime lane in one compiled call (``kernels.reply.lane``: catch-up, command, amplifier,
    reply) against ``handle_pdu`` over any schedule of the bench's FC23: backlogs past the late
    threshold, watchdog trips inside a catch-up and between its last step and the request
    (served in Python from the start), heartbeats that stop, resets, over-current demands, the
    e-stop and amplifier-fault inputs. Replies byte for byte, states, counters and the
    amplifier's state after every request."""
    from brakebench.device.fc23 import Fc23Link

    doc = {**SCENES[scene], "seed": 11,
           "fidelity": {**SCENES[scene].get("fidelity", {}), "sensor_noise": noise}}
    lane = build_rig(script=doc, mode="realtime", now_s=0.0)
    ref = build_rig(script=doc, mode="realtime", now_s=0.0)
    assert lane._lane_jit is not None and lane._lane_jit.whole is not None
    clock = [0.0]
    proto = ModbusServerProtocol(lane, set(), lambda: clock[0], None, Arbiter(lane))
    proto.connection_made(ListTransport())
    dev = ModbusDevice("127.0.0.1", 1)
    ((_, (start, words)),) = dev._command_words(BrakeCommand((0.0,) * 4, 1, True)).items()
    sp = dev._in_spans[0]
    link = Fc23Link("x", 1, 1, sp.address, sp.count, start, len(words), 0.01)
    t, hb = 0.01, 0
    for i, (gap_ms, cur, beat, enable, reset, fault) in enumerate(schedule):
        t += gap_ms * 1e-3
        hb += beat
        if fault is not None:
            for rig in (lane, ref):
                rig.inject(**{fault[0]: fault[1]})
        cmd = BrakeCommand(cur, hb & 0xFFFF, enable, reset)
        ((unit, (_, w)),) = dev._command_words(cmd).items()
        frame = link.request_frame(i & 0xFFFF, w)
        clock[0] = t
        proto.data_received(frame)
        _, _, pdu = _mbap_split(frame)
        expect = handle_pdu(ref, unit, pdu, t)
        assert _mbap_split(proto.transport.out[-1])[2] == expect, f"request {i}"
        assert lane.state == ref.state
        assert (lane.sample_counter, lane.late_steps, lane.plant_steps) == (
            ref.sample_counter, ref.late_steps, ref.plant_steps)
        assert _amp(lane.amp) == _amp(ref.amp)


def test_a_lane_request_whose_step_fails_is_served_as_handle_pdu_serves_it() -> None:
    """A step that fails inside the compiled lane (a NaN coil current) leaves the plant as it
    was, and the request is served in Python from the start: the same error as
    ``handle_pdu``, the same state after it."""
    frames = _frames(30, [1.0])
    lane = build_rig(script=WALL_DOC, mode="realtime", now_s=0.0)
    ref = build_rig(script=WALL_DOC, mode="realtime", now_s=0.0)
    calls = []
    whole = lane._lane_whole
    lane._lane_whole = lambda pdu, now: calls.append(now) or whole(pdu, now)
    outcome = []
    for i, (t, frame) in enumerate(frames):
        _, unit, pdu = _mbap_split(frame)
        if i == 20:
            for rig in (lane, ref):
                s = rig.amp.state
                rig.amp.load((*s[:2], math.nan, 0.0, 0.0, 0.0, *s[6:]))
        got = []
        for fn, args in ((lane.fc23_cycle, (pdu, t)), (handle_pdu, (ref, unit, pdu, t))):
            try:
                got.append(("reply", fn(*args)))
            except Exception as exc:  # noqa: BLE001 - the same error either way
                got.append(("error", type(exc), str(exc)))
        assert got[0] == got[1], f"request {i}"
        outcome.append(got[0][0])
        if i == 20:
            break
    assert outcome[-1] == "error" and outcome.count("error") == 1
    # the failing request entered the compiled lane, as every one after the first two did
    # (the plant's time starts; the compiled arrays take the state)
    assert calls[-1] == frames[20][0] and len(calls) == 19
    assert lane.state == ref.state
