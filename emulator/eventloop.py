"""The emulator's event loop: which one (uvloop or asyncio's own) and its timers."""

from __future__ import annotations

import asyncio
import importlib.util
import math
import selectors
import time

#: the asyncio event loop the server runs on: auto (uvloop where installed), uvloop, asyncio
EVENT_LOOPS = ("auto", "uvloop", "asyncio")


def resolve_event_loop(event_loop: str = "auto") -> str:
    """The event loop ``event_loop`` names: ``auto`` is uvloop where it is installed (on Linux
    and macOS it is a dependency), else asyncio's own selector loop."""
    if event_loop not in EVENT_LOOPS:
        raise ValueError(f"event_loop: must be one of {list(EVENT_LOOPS)}, got {event_loop!r}")
    if event_loop == "asyncio":
        return "asyncio"
    have = importlib.util.find_spec("uvloop") is not None
    if event_loop == "uvloop" and not have:
        raise ValueError("event_loop uvloop: uvloop is not installed (pip install uvloop)")
    return "uvloop" if have else "asyncio"


def new_event_loop(event_loop: str = "auto") -> asyncio.AbstractEventLoop:
    """The emulator's event loop (:func:`resolve_event_loop`).

    uvloop (libuv) serves a request for about a third of the CPU of asyncio's selector loop
    (``bench/bench_device_fc23.py`` prints both), and the emulator answers one request per
    control cycle. asyncio's loop uses the platform's default selector (epoll on Linux, no
    descriptor limit). Nothing in the emulator runs on a timer except the comms watchdog and
    injected reply delays: the plant is integrated on demand, when a request arrives."""
    if resolve_event_loop(event_loop) == "uvloop":
        import uvloop

        return uvloop.new_event_loop()
    return asyncio.SelectorEventLoop(selectors.DefaultSelector())


def event_loop_name(loop: asyncio.AbstractEventLoop) -> str:
    """``uvloop`` or ``asyncio``: the kind of a running loop."""
    return "uvloop" if is_uvloop(loop) else "asyncio"


def is_uvloop(loop: asyncio.AbstractEventLoop) -> bool:
    return type(loop).__module__.startswith("uvloop")


def timer_delay_s(loop: asyncio.AbstractEventLoop, wait_s: float) -> float:
    """The delay to give ``loop.call_later`` so the callback runs no earlier than ``wait_s``
    from now. uvloop's timers round to whole milliseconds (libuv), so there it is rounded up to
    the next millisecond; asyncio's own loop keeps the float."""
    if wait_s <= 0.0:
        return 0.0
    if is_uvloop(loop):
        return math.ceil(wait_s * 1e3) * 1e-3
    return wait_s


class WatchdogTimer:
    """The comms watchdog's timer on the event loop: after a request (:meth:`kick`) it fires
    when the amplifiers' watchdog falls due (``due_s()``, on ``time.monotonic``; inf: none
    armed), calls ``tick(now)``, which trips it, and arms itself for the next due time."""

    def __init__(self, due_s, tick) -> None:
        self._due_s = due_s
        self._tick = tick
        self._handle: asyncio.TimerHandle | None = None

    def kick(self) -> None:
        """After a request: arm the timer unless it is armed."""
        if self._handle is None:
            self._arm()

    def _arm(self) -> None:
        due = self._due_s()
        if math.isfinite(due):
            loop = asyncio.get_running_loop()
            self._handle = loop.call_later(
                timer_delay_s(loop, due + 1e-4 - time.monotonic()), self._fire)

    def _fire(self) -> None:
        self._handle = None
        now = time.monotonic()
        if now > self._due_s():
            self._tick(now)  # trips it; a realtime plant is integrated up to now
        self._arm()

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

