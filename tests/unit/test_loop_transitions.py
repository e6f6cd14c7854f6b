"""The loop's state changes go through its transition table, and its requests are typed.

Every illegal transition class: a request the state does not allow, leaving FAULTED by
anything but a reset, an internal event out of place, an event the table does not know. A
refused request leaves the state as it was; an illegal internal event faults the loop.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import re

import pytest
from brakebench.control.cycle import CycleConfig
from brakebench.control.design import load_design
from brakebench.control.experiment import ExperimentError, parse_experiment, parse_wall
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.control.loop import (
    ANY_STATE_EVENTS,
    REQUEST_TYPES,
    TRANSITIONS,
    Arm,
    ControlLoop,
    IllegalTransition,
    LoopConfig,
    LoopRefused,
    RequestKind,
    SetController,
    SetScene,
    Start,
    State,
    apply_transition,
    make_request,
)
from brakebench.control.shapes import parse_shape
from brakebench.device.fake import DEFAULT_FRAME, FakeDevice
from support.loop import wait_until

DESIGN = load_design("after")
S = State
EVENTS = sorted({e for _, e in TRANSITIONS})
#: events a request makes (the others are the loop's own: released, finish)
REQUEST_EVENTS = {t.event for t in REQUEST_TYPES.values() if t.event} - set(ANY_STATE_EVENTS)
ILLEGAL = [(s, e) for s in State for e in EVENTS if (s, e) not in TRANSITIONS]


def _frame_at(p, force=(2.0, 0.0)):
    pose = inverse_kinematics(DESIGN, [p])
    tb = tuple(float(x) for x in brake_angles(pose.theta, DESIGN.k)[0])
    return DEFAULT_FRAME.__class__(theta_b_rad=tb, force_n=force, status=1, faults=0, counter=0,
                                   t_s=0.0)


class WatchedLoop(ControlLoop):
    """A loop that notes every state change made outside ``_go`` (the table's way)."""

    def __init__(self, *a, **kw):
        self._in_go = False
        self.bypassed: list[tuple[State, State]] = []
        super().__init__(*a, **kw)

    def _go(self, event):
        self._in_go = True
        try:
            super()._go(event)
        finally:
            self._in_go = False

    @property
    def state(self):
        return self._st

    @state.setter
    def state(self, v):
        old = getattr(self, "_st", None)
        if old is not None and v is not old and not self._in_go:
            self.bypassed.append((old, v))
        self._st = v


def _loop(cls=ControlLoop, **kw):
    loop = cls(FakeDevice(_frame_at((0.3005, 0.05))), CycleConfig(DESIGN, "coercive"),
               LoopConfig(rate_hz=1000.0, mode="realtime", realtime=False, **kw))
    loop.start()
    assert wait_until(lambda: loop._fresh_cycles > 5)
    return loop


def _experiment(**over):
    doc = {"name": "t", "design": "after", "controller": "coercive", "duration_s": 0.05,
           "walls": [{"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5}]}
    return parse_experiment({**doc, **over})


# -- the table


@pytest.mark.parametrize(("state", "event"), sorted(TRANSITIONS, key=str))
def test_every_move_of_the_table_applies(state, event):
    assert apply_transition(state, event) is TRANSITIONS[(state, event)]


@pytest.mark.parametrize("event", ANY_STATE_EVENTS)
def test_a_fault_or_an_estop_is_legal_from_every_state(event):
    assert all(apply_transition(s, event) is S.FAULTED for s in State)


@pytest.mark.parametrize(("state", "event"),
                         [(s, e) for s, e in ILLEGAL if e in REQUEST_EVENTS and s is not S.FAULTED])
def test_a_request_event_the_state_does_not_allow_raises(state, event):
    with pytest.raises(IllegalTransition, match=f"{event}: not allowed in state {state.value}"):
        apply_transition(state, event)


@pytest.mark.parametrize("event", [e for e in EVENTS if e != "reset"])
def test_faulted_is_left_by_a_reset_only(event):
    with pytest.raises(IllegalTransition, match=r"\(fault: why\)"):
        apply_transition(S.FAULTED, event, fault="why")


@pytest.mark.parametrize(("state", "event"),
                         [(s, e) for s, e in ILLEGAL if e not in REQUEST_EVENTS])
def test_an_internal_event_out_of_place_raises(state, event):
    with pytest.raises(IllegalTransition):
        apply_transition(state, event)


def test_an_event_the_table_does_not_know_raises():
    for s in State:
        with pytest.raises(IllegalTransition):
            apply_transition(s, "fly")


# -- the loop


def test_every_state_change_of_a_run_goes_through_the_table():
    # arm, disarm, start, the stop and the release, an e-stop, a reset, a fault, a reset
    loop = _loop(WatchedLoop)
    try:
        loop.request("arm")
        loop.request("disarm")
        loop.submit(Start("x", _experiment()))
        assert wait_until(lambda: loop.state is S.IDLE and loop.run is None, 10.0)
        loop.request("estop")
        assert loop.state is S.FAULTED
        loop.request("reset")
        loop.device.faults = 0x8
        assert wait_until(lambda: loop.state is S.FAULTED)
        loop.device.faults = 0
        assert wait_until(lambda: loop._fresh_cycles > 3)
        loop.request("reset")
        assert loop.state is S.IDLE
        assert loop.bypassed == []
    finally:
        loop.stop()


def test_a_refused_request_leaves_the_state_as_it_was():
    loop = _loop()
    try:
        for name in ("stop", "disarm", "reset"):  # idle: nothing to stop, disarm or reset
            with pytest.raises(LoopRefused):
                loop.request(name)
            assert loop.state is S.IDLE
        loop.request("arm")
        with pytest.raises(LoopRefused, match="arm: not allowed in state armed"):
            loop.request("arm")
        assert loop.state is S.ARMED
        loop.request("estop")
        for name in ("arm", "disarm", "stop"):  # faulted: only a reset leaves it
            with pytest.raises(LoopRefused):
                loop.request(name)
            assert loop.state is S.FAULTED
        with pytest.raises(LoopRefused, match=r"fault: e-stop requested"):
            loop.submit(Start("x", _experiment()))
        assert loop.state is S.FAULTED and loop.run is None
    finally:
        loop.stop()


def test_an_illegal_internal_event_faults_the_loop():
    class Broken(ControlLoop):
        def _process(self, frame):
            if self.state is S.ARMED:
                self._go("released")  # only STOPPING is released
            return super()._process(frame)

    loop = _loop(Broken)
    try:
        loop.request("arm")
        assert wait_until(lambda: loop.state is S.FAULTED)
        assert "internal error" in loop.fault and "released: not allowed in state armed" \
            in loop.fault
        assert loop._cmd.current_a == (0.0,) * 4 and not loop._cmd.enable
    finally:
        loop.stop()


# -- the typed requests


def test_every_request_kind_has_a_type_and_a_handler():
    assert set(REQUEST_TYPES) == set(RequestKind)
    assert set(ControlLoop._HANDLERS) == set(REQUEST_TYPES.values())
    for kind, t in REQUEST_TYPES.items():
        assert t.kind is kind and dataclasses.is_dataclass(t)
        assert t.__dataclass_params__.frozen


def test_a_request_crosses_a_process_boundary_as_itself():
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    for req in (Arm(), SetController("passive"), SetScene((wall,), ()),
                Start("x", _experiment(), {"plant_step_s": 1e-3})):
        back = pickle.loads(pickle.dumps(req))
        assert back == req and type(back).kind is req.kind


def test_requests_are_built_by_kind_and_refused_by_name():
    assert make_request("arm") == Arm() == make_request(RequestKind.ARM)
    assert make_request("set_scene", (), ()) == SetScene((), ())
    with pytest.raises(ValueError, match="unknown request 'fly'"):
        make_request("fly")
    loop = _loop()
    try:
        with pytest.raises(LoopRefused, match="unknown request 'fly'"):
            loop.request("fly")
        with pytest.raises(LoopRefused, match="set_walls: TypeError"):
            loop.request("set_walls")  # its walls missing
        loop.submit(Arm())
        assert loop.state is S.ARMED
        loop.request(RequestKind.DISARM)
        assert loop.state is S.IDLE
    finally:
        loop.stop()


def test_every_request_carrying_a_stiffness_or_a_duration_meets_the_one_check():
    loop = _loop(wall_stiffness_max_n_per_m=1000.0)
    stiff = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e4})
    circle = parse_shape({"kind": "circle", "center_m": [0.3, 0.12], "radius_m": 0.01,
                          "side": "outside", "stiffness_n_per_m": 1e4})
    try:
        for req, field in ((("set_walls", (stiff,)), "walls[0]"),
                           (("set_shapes", (circle,)), "shapes[0]"),
                           (("set_scene", (), (circle,)), "shapes[0]"),
                           (("start", "x", _experiment()), "walls[0]")):
            msg = re.escape(f"{field}.stiffness_n_per_m: must be in [0, 1000] N/m")
            with pytest.raises(ExperimentError, match=msg):
                loop.request(*req)
            assert loop.state is S.IDLE and loop.walls == () and loop.shapes == ()
        soft = _experiment(walls=[])
        for bad in (math.nan, 0.0, -1.0, math.inf):
            with pytest.raises(ExperimentError, match="duration_s: must be in"):
                loop.submit(Start("x", dataclasses.replace(soft, duration_s=bad)))
            assert loop.state is S.IDLE and loop.run is None
    finally:
        loop.stop()
