"""The emulator's Modbus TCP server on an asyncio event loop: the listener, its connections and
the comms watchdog's timer.
"""

from __future__ import annotations

import asyncio
import math
import time

from brakebench.realtime.scheduling import Scheduling

from .eventloop import (  # noqa: F401 - re-exported
    EVENT_LOOPS,
    WatchdogTimer,
    event_loop_name,
    new_event_loop,
    resolve_event_loop,
    timer_delay_s,
)
from .modbus_tcp import ModbusServerProtocol
from .rig import EmulatedRig
from .sharing import Arbiter, Fairness


class EmulatorServer:
    """A running server on an asyncio loop (create with :func:`start_server`).

    Nothing runs between requests but the comms watchdog: one timer, due when the watchdog
    would trip, that checks again when it fires (commands keep moving the due time) and lets
    the rig catch up to the trip when it is real, so the brakes release on time even when no
    client asks.
    """

    def __init__(self, rig: EmulatedRig, max_connections: int = 64, single_master: bool = True,
                 sched: Scheduling | None = None, master_key: str | bytes | None = None,
                 idle_timeout_s: float = 30.0):
        if not 2 <= max_connections <= 10000:
            raise ValueError(f"max_connections: must be in [2, 10000], got {max_connections}")
        if not (math.isfinite(idle_timeout_s) and 0.1 <= idle_timeout_s <= 86400):
            raise ValueError(f"idle_timeout_s: must be in [0.1, 86400] s, got {idle_timeout_s}")
        self.rig = rig
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self.arbiter = Arbiter(rig, single_master, master_key)
        self.fair = Fairness()
        self.sched = sched
        self.connections: set[ModbusServerProtocol] = set()
        self.server: asyncio.base_events.Server | None = None
        # the amplifier's watchdog trips on time even when no request comes
        self._watchdog = WatchdogTimer(lambda: self.rig.amp.watchdog_due_s(),
                                       lambda now: self.rig.tick(now))
        self._sweep: asyncio.TimerHandle | None = None
        self.idle_closed = 0  #: strangers closed for being idle
        self.host = ""
        self.port = 0

    def _sweep_idle(self) -> None:
        """Close the strangers idle past ``idle_timeout_s`` (a master is never closed)."""
        now = time.monotonic()
        for c in list(self.connections):
            if now - c.last_active > self.idle_timeout_s and not c._protected():
                c.closed_for = "idle"
                c.abort()
                self.idle_closed += 1
        self._sweep = asyncio.get_running_loop().call_later(
            min(1.0, self.idle_timeout_s / 4), self._sweep_idle)

    def _after_request(self) -> None:
        if self.rig.drop_requested:
            self.rig.drop_requested = False
            for c in list(self.connections):
                c.close()
        self._watchdog.kick()

    async def start(self, host: str, port: int) -> None:
        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(
            lambda: ModbusServerProtocol(
                self.rig, self.connections, time.monotonic, self._after_request,
                self.arbiter, self.max_connections,
                self.sched.charge if self.sched is not None and self.sched.priority == "fifo"
                else None,
                self.fair,
            ),
            host,
            port,
            reuse_address=True,
            backlog=128,
        )
        self.host, self.port = self.server.sockets[0].getsockname()[:2]
        self._sweep = loop.call_later(min(1.0, self.idle_timeout_s / 4), self._sweep_idle)

    async def close(self) -> None:
        self._watchdog.cancel()
        if self._sweep is not None:
            self._sweep.cancel()
        self.fair.close()
        for c in list(self.connections):
            c.close()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


async def start_server(rig: EmulatedRig, host: str = "127.0.0.1", port: int = 0,
                       max_connections: int = 64, single_master: bool = True,
                       sched: Scheduling | None = None, master_key: str | bytes | None = None,
                       idle_timeout_s: float = 30.0) -> EmulatorServer:
    srv = EmulatorServer(rig, max_connections, single_master, sched, master_key,
                         idle_timeout_s)
    await srv.start(host, port)
    return srv

