"""Who may command the rig, and how the other connections are served (the module docstring of
:mod:`.modbus_tcp` says what the rules are): :class:`Arbiter` (the commanding master, the
master key) and :class:`Fairness` (the strangers' round-robin queue and share of serving time).
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections import deque
from collections.abc import Callable

from brakebench.device.registers import TEST_UNIT_ID

from .errors import ILLEGAL_VALUE

#: the share of serving time all strangers together may take, per window
STRANGER_SHARE = 0.25
STRANGER_WINDOW_S = 0.1
_WRITE_FCS = frozenset((6, 16, 23))


def _write_span(fc: int, pdu: bytes) -> tuple[int, int] | None:
    """(first address, count) a write PDU writes, or None if it is malformed."""
    if fc == 6 and len(pdu) >= 3:
        return struct.unpack_from(">H", pdu, 1)[0], 1
    if fc == 16 and len(pdu) >= 5:
        return struct.unpack_from(">HH", pdu, 1)
    if fc == 23 and len(pdu) >= 9:
        return struct.unpack_from(">HH", pdu, 5)
    return None


def key_words(key: str | bytes | None) -> tuple[int, ...] | None:
    """A master key (16 hex digits, or 8 bytes) as the four ``master_key`` words; None: none.
    Raises ValueError."""
    if key is None or key == "":
        return None
    if isinstance(key, str):
        try:
            key = bytes.fromhex(key)
        except ValueError:
            raise ValueError("master key: must be 16 hex digits") from None
    if len(key) != 8:
        raise ValueError(f"master key: must be 8 bytes (16 hex digits), got {len(key)}")
    return struct.unpack(">4H", key)


class Arbiter:
    """Who commands the rig (see the module docstring): shared by a server's connections."""

    def __init__(self, rig, single_master: bool = True,
                 key: str | bytes | None = None):
        self.rig = rig
        self.single_master = single_master
        self.key = key_words(key)
        #: connections that presented the key (with a key, the masters)
        self.keyed: set[object] = set()
        self.master: object | None = None
        self.master_t = -math.inf
        self.refused = 0  #: writes refused from other connections
        self.takeovers = 0  #: times the place changed hands while a master had held it
        self.bad_keys = 0  #: wrong keys presented
        self._cmd_regs = frozenset(
            (sg.unit_id, a) for sg in rig.regmap.block("command")
            for a in range(sg.address, sg.end))
        ks = rig.regmap.block("session")
        self.key_span = ((ks[0].unit_id, ks[0].address, len(ks)) if ks else None)

    def is_master(self, conn: object) -> bool:
        """``conn`` commands the rig (or may: a keyed connection); served first."""
        if self.key is not None:
            return conn in self.keyed
        return conn is self.master

    def claim(self, conn: object, unit: int, pdu: bytes) -> bytes | None:
        """A write to the ``master_key`` registers: the reply PDU (None: not such a write).
        ``conn.close()`` is called after a wrong key's reply."""
        ks = self.key_span
        if ks is None or pdu[0] not in _WRITE_FCS or unit != ks[0]:
            return None
        span = _write_span(pdu[0], pdu)
        if span is None or span[0] + span[1] <= ks[1] or span[0] >= ks[1] + ks[2]:
            return None
        fc = pdu[0]
        if fc != 16 or span != (ks[1], ks[2]) or len(pdu) != 6 + 2 * ks[2]:
            return bytes((fc | 0x80, ILLEGAL_VALUE))  # all four words in one FC16, nothing else
        if self.key is None:
            return bytes((fc | 0x80, 0x02))  # no key: the registers are not in use
        if struct.unpack_from(">4H", pdu, 6) != self.key:
            self.bad_keys += 1
            return bytes((fc | 0x80, ILLEGAL_VALUE))
        if self.master is not None and self.master is not conn:
            self.takeovers += 1
        self.keyed.add(conn)
        self.master, self.master_t = conn, math.inf
        return struct.pack(">BHH", 16, span[0], span[1])

    def allow(self, conn: object, unit: int, fc: int, pdu: bytes, now_s: float) -> bool:
        if not self.single_master or fc not in _WRITE_FCS or unit == TEST_UNIT_ID:
            return True
        if self.key is not None:
            if conn in self.keyed:
                self.master = conn
                return True
            self.refused += 1
            return False
        live = (self.master is not None and self.master is not conn
                and now_s - self.master_t <= self.rig.amp.watchdog_timeout_s)
        span = _write_span(fc, pdu)
        commands = span is not None and any(
            (unit, a) in self._cmd_regs for a in range(span[0], span[0] + min(span[1], 125)))
        if live:
            self.refused += 1
            return False
        if commands:
            if self.master is not None and self.master is not conn:
                self.takeovers += 1
            self.master, self.master_t = conn, now_s
        elif self.master is conn:
            self.master_t = now_s
        return True

    def keep(self, conn: object, now_s: float) -> bool:
        """:meth:`allow` for a write to the command registers from ``conn`` when ``conn``
        already commands the rig (or every connection may write): True, and the place is
        held; False: ask :meth:`allow`."""
        if not self.single_master:
            return True
        if self.key is not None:
            return conn in self.keyed
        if self.master is conn:
            self.master_t = now_s
            return True
        return False

    def closed(self, conn: object) -> None:
        self.keyed.discard(conn)
        if self.master is conn:
            self.master = None
            if self.keyed:  # another of the bench's keyed connections
                self.master = next(iter(self.keyed))


class Fairness:
    """The strangers' queue (see the module docstring): one request per turn of the event
    loop, round robin, within :data:`STRANGER_SHARE` of each :data:`STRANGER_WINDOW_S`."""

    def __init__(self, share: float = STRANGER_SHARE, window_s: float = STRANGER_WINDOW_S,
                 clock: Callable[[], float] = time.perf_counter):
        self.share, self.window_s, self.clock = share, window_s, clock
        self._queue: deque = deque()
        self._queued: set = set()
        self._handle: asyncio.Handle | None = None
        self._window_t = -math.inf
        self._used = 0.0
        self.served = 0  #: strangers' requests served
        self.deferred = 0  #: times the strangers waited for the next window

    def want(self, conn) -> None:
        if conn not in self._queued:
            self._queued.add(conn)
            self._queue.append(conn)
        if self._handle is None:
            self._handle = asyncio.get_running_loop().call_soon(self._run)

    def _run(self) -> None:
        self._handle = None
        now = self.clock()
        if now - self._window_t >= self.window_s:
            self._window_t, self._used = now, 0.0
        loop = asyncio.get_running_loop()
        if self._used >= self.share * self.window_s:
            self.deferred += 1
            self._handle = loop.call_at(
                loop.time() + self._window_t + self.window_s - now, self._run)
            return
        q = self._queue
        while q:
            conn = q.popleft()
            self._queued.discard(conn)
            if conn.transport is None or conn._write_paused:
                continue
            if conn._protected():  # it presented the key meanwhile: a master from now on
                loop.call_soon(conn._continue)
                continue
            t0 = self.clock()
            more = conn._serve_counted(1)
            self._used += self.clock() - t0
            self.served += 1
            if more and conn.transport is not None:
                self._queued.add(conn)
                q.append(conn)
            conn._update_reading()
            break
        if q:
            self._handle = loop.call_soon(self._run)

    def close(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

