"""The bench's fault log as an alarm list: every entry has a severity, and faults outlive events.

An entry reads as it always has, ``(wall time, state, reason)``, and carries its severity as
an attribute (:attr:`Event.severity`):

* ``fault`` — a latched fault (the loop's ``_latch``: the brakes were released and the bench
  waits for a reset), an e-stop included;
* ``warning`` — something went wrong without latching: a link lost while idle, a failed
  reconnect, an idle watchdog trip, an emulator process that died and was started again;
* ``info`` — the same link events while the bench interrupts the link on purpose
  (:attr:`EventLog.planned` names why, e.g. the emulator restarted for an experiment's scene),
  and the bench's notes about such planned work.

The severity is decided where the entry is made, never from its text. Faults are kept apart
(the last :data:`FAULTS_KEPT`), so no number of events pushes a fault out of the list a
client sees (:meth:`EventLog.recent`). Pure data: no clock, no I/O.
"""

from __future__ import annotations

from collections import deque

SEVERITIES = ("fault", "warning", "info")
FAULTS_KEPT = 20  #: faults kept whatever the number of events since
EVENTS_KEPT = 100  #: entries of every severity kept


class Event(tuple):
    """``(wall time, state, reason)`` with its :attr:`severity`."""

    severity: str = "warning"

    def as_list(self) -> list:
        """The entry for a status answer: ``[time, state, reason, severity]``."""
        return [*self, self.severity]


class EventLog(deque):
    """A deque of :class:`Event`; :meth:`append` stamps plain ``(t, state, reason)`` tuples."""

    def __init__(self, maxlen: int = EVENTS_KEPT) -> None:
        super().__init__(maxlen=maxlen)
        #: why the link is being interrupted on purpose now (None: it is not): the link events
        #: logged meanwhile are information, not warnings
        self.planned: str | None = None
        self.faults: deque = deque(maxlen=FAULTS_KEPT)

    def append(self, entry, severity: str | None = None) -> None:  # noqa: D102
        if severity is None:
            severity = getattr(entry, "severity", None) or (
                "info" if self.planned else "warning")
        if severity not in SEVERITIES:
            raise ValueError(f"severity: must be one of {SEVERITIES}, got {severity!r}")
        ev = Event(entry)
        ev.severity = severity
        if severity == "fault":
            self.faults.append(ev)
        super().append(ev)

    def recent(self, events: int = 10) -> list[list]:
        """The kept faults and the last ``events`` other entries, oldest first, as lists."""
        every, faults = list(self), list(self.faults)  # copies in one step: other threads append
        others = [e for e in every if e.severity != "fault"][-events:] if events > 0 else []
        return [e.as_list() for e in sorted([*faults, *others], key=lambda e: e[0])]
