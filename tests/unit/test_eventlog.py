"""The bench's fault log as an alarm list (control/eventlog.py): severities stamped where an
entry is made, faults kept whatever the number of events since."""

from __future__ import annotations

import pytest
from brakebench.control.eventlog import EVENTS_KEPT, FAULTS_KEPT, EventLog
from hypothesis import given
from hypothesis import strategies as st


def test_entries_read_as_before_and_carry_their_severity():
    log = EventLog()
    log.append((1.0, "idle", "link lost while idle: timeout"))
    log.append((2.0, "running", "e-stop"), "fault")
    log.planned = "emulator restart"
    log.append((3.0, "idle", "reconnect: Modbus exception 6"))
    log.planned = None
    t, state, reason = log[0]  # three long, as every reader of the log expects
    assert (t, state, reason) == (1.0, "idle", "link lost while idle: timeout")
    assert [e.severity for e in log] == ["warning", "fault", "info"]
    assert log.recent(10)[1] == [2.0, "running", "e-stop", "fault"]
    with pytest.raises(ValueError, match="severity"):
        log.append((4.0, "idle", "x"), "alarm")


@given(st.lists(st.booleans(), max_size=400), st.integers(0, 12))
def test_no_number_of_events_pushes_a_fault_out(kinds, n):
    log = EventLog()
    for i, is_fault in enumerate(kinds):
        log.append((float(i), "idle", f"e{i}"), "fault" if is_fault else None)
    shown = log.recent(n)
    faults = [float(i) for i, k in enumerate(kinds) if k][-FAULTS_KEPT:]
    # events: the last n of those still among the last EVENTS_KEPT entries
    events = [float(i) for i, k in enumerate(kinds) if not k and i >= len(kinds) - EVENTS_KEPT]
    assert [e[0] for e in shown if e[3] == "fault"] == faults
    assert [e[0] for e in shown if e[3] != "fault"] == (events[-n:] if n else [])
    assert [e[0] for e in shown] == sorted(e[0] for e in shown)
