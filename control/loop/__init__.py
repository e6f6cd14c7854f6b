"""The control loop: a thread that reads the rig, computes the cycle and writes the brakes
against absolute deadlines, with explicit states and latched faults.

This is the one package of ``control/`` that touches clocks and threads. Its modules:

* :mod:`.core`: :class:`ControlLoop`, the thread and the cycle (read → checks → compute →
  next command) — each cycle's frame checks latch a fault (transport error, amplifier fault
  bits, a stale sample counter, non-finite data, a current that does not follow, a handle
  force above the profile's limit);
* :mod:`.pacing`: absolute deadlines, the adaptive spin before each (:class:`DeadlineWait`),
  skips, the idle rate;
* :mod:`.timingstats`: the rings of the last cycles' timing, their percentiles, the health;
* :mod:`.supervision`: the link, its loss and return, the latch of a fault;
* :mod:`.requests` and :mod:`.dispatch`: the typed requests other threads send, the one limit
  check they pass, their handlers by type;
* :mod:`.lifecycle`: an experiment's start, stop and end, and the hand-off to its log;
* :mod:`.status`: the status, timing and telemetry other threads read;
* :mod:`brakebench.realtime.loopthread`: what the loop thread asks of the OS (SCHED_FIFO,
  CPU, memory lock, ``/dev/cpu_dma_latency``, timer slack);
* :mod:`.config`: :class:`LoopConfig` and :class:`LogSink`.

States (:class:`State`) change only through :data:`TRANSITIONS`
(:func:`~brakebench.control.loopstate.apply_transition`); ``fault``/``estop`` go to FAULTED
from anywhere, and FAULTED leaves only by ``reset`` once the rig reports healthy (FAULT_RESET
is sent for one cycle, then the fault bits must read 0 on fresh samples). Every fault releases
the brakes at once (zero currents, ENABLE off; if the link is gone the rig's watchdog does it)
and latches the reason.

Rate: the full rate while the brakes may be on (armed, running, stopping, a reset in
progress); ``idle_rate_hz`` while idle or faulted. Lockstep mode (the emulator advancing one
period per command): while an experiment runs the loop does not sleep at all; otherwise it is
paced like realtime so an idle bench does not burn CPU.

Other threads talk to the loop only through :meth:`ControlLoop.submit` /
:meth:`ControlLoop.request` (processed at the top of the next cycle) and read
:meth:`ControlLoop.status`, :meth:`ControlLoop.telemetry_since`.
"""

from __future__ import annotations

from brakebench.realtime.loopthread import try_realtime

from ..loopstate import (
    ANY_STATE_EVENTS,
    FAST_STATES,
    LOG_COLUMNS,
    MODE_CODES,
    STATE_CODES,
    TRANSITIONS,
    ExperimentRun,
    IllegalTransition,
    LoopRefused,
    State,
    TelemetryCodec,
    account,
    apply_transition,
    clock_note,
    fault_names,
    log_row,
    next_state,
    wall_to_dict,
)
from .config import ESTOP_LATCH_WAIT_S, STATUS_WINDOW_S, LogSink, LoopConfig
from .core import ControlLoop
from .pacing import DeadlineWait
from .requests import (
    REQUEST_TYPES,
    Arm,
    Disarm,
    EStop,
    LoopRequest,
    RequestKind,
    Reset,
    SetController,
    SetScene,
    SetShapes,
    SetWalls,
    Start,
    Stop,
    SwapDevice,
    make_request,
)

__all__ = [
    "ANY_STATE_EVENTS", "ESTOP_LATCH_WAIT_S", "FAST_STATES", "LOG_COLUMNS", "MODE_CODES",
    "REQUEST_TYPES", "STATE_CODES", "STATUS_WINDOW_S", "TRANSITIONS", "Arm", "ControlLoop",
    "DeadlineWait", "Disarm", "EStop", "ExperimentRun", "IllegalTransition", "LogSink",
    "LoopConfig", "LoopRefused", "LoopRequest", "RequestKind", "Reset", "SetController",
    "SetScene", "SetShapes", "SetWalls", "Start", "State", "Stop", "SwapDevice",
    "TelemetryCodec", "account", "apply_transition", "clock_note", "fault_names", "log_row",
    "make_request", "next_state", "try_realtime", "wall_to_dict",
]
