"""Connections that cannot starve the e-stop: descriptors, a connection cap and a header deadline.

A process that runs out of file descriptors cannot accept the e-stop's connection: uvloop
(libuv) then accepts and at once closes every pending connection ("Server disconnected without
sending a response"). ``brakebench serve`` therefore

* raises its soft ``RLIMIT_NOFILE`` toward the hard limit at start
  (:func:`raise_nofile_limit`, at most :data:`NOFILE_TARGET`);
* keeps at most :func:`connection_cap` HTTP and WebSocket connections open, which leaves a
  reserve of descriptors (:data:`RESERVE_FDS`) for what the service opens itself (SQLite, the
  bench channels, log downloads, a restarted bench's pipes);
* makes room for every new connection: at the cap, the connection that has waited longest for
  its client (headers or body not yet sent, or idle between requests) is closed, so a new
  client, the e-stop among them, is always served; only when every connection is being
  answered is the new one closed;
* closes a connection whose request headers are not complete :data:`HEADER_TIMEOUT_S` after it
  opened or after its previous response (a "slowloris" that sends a partial header and waits).

uvicorn's own ``limit_concurrency`` answers 503 to every request once the limit is reached (the
e-stop too), and its ``timeout_keep_alive`` is cancelled by the first byte of a next request,
so neither bounds a partial header: :class:`GuardedH11Protocol` subclasses uvicorn's h11
protocol (``uvicorn.Config(http=...)`` takes a protocol class) and adds the two rules.
"""

from __future__ import annotations

import logging
import os
import resource
import time
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("brakebench.service")

#: the soft descriptor limit ``serve`` asks for (or the hard limit, if lower)
NOFILE_TARGET = 65536
#: at most this many connections, whatever the descriptor limit (a lab's few browsers need ~10)
MAX_CONNECTIONS = 512
#: descriptors kept free for the service's own files, sockets and child processes
RESERVE_FDS = 64
#: a request's headers must be complete this long after the connection opened or its last
#: response was sent
HEADER_TIMEOUT_S = 5.0


def raise_nofile_limit(target: int = NOFILE_TARGET) -> tuple[int, int]:
    """Raise the soft ``RLIMIT_NOFILE`` to ``min(hard, target)``; returns (soft, hard) after."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = target if hard == resource.RLIM_INFINITY else min(hard, target)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError) as exc:  # e.g. a hard limit above the kernel's nr_open
            log.warning("cannot raise the open-file limit to %d: %s", want, exc)
    return soft, hard


def open_fds() -> int:
    """Descriptors this process has open now (Linux; 64 where ``/proc`` is missing)."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return 64


def connection_cap(soft_limit: int, open_now: int, most: int = MAX_CONNECTIONS) -> int:
    """Connections to allow with ``soft_limit`` descriptors of which ``open_now`` are in use:
    a reserve of :data:`RESERVE_FDS` (a quarter of a small limit) stays free."""
    if soft_limit == resource.RLIM_INFINITY:
        return most
    reserve = min(RESERVE_FDS, soft_limit // 4)
    return max(4, min(most, soft_limit - open_now - reserve))


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a connection cap and a header deadline (module docstring).
    Set the limits with :func:`guarded_protocol`."""

    max_connections = MAX_CONNECTIONS
    header_timeout_s = HEADER_TIMEOUT_S

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: Any = None
        #: since when this connection waits for its client's request (None: being answered)
        self.waiting_since: float | None = None

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._await_request()
        if len(self.connections) > self.max_connections:
            self._make_room()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timer()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        state = self.conn.their_state
        if state is not h11.IDLE:  # the request's headers are in (or it became a WebSocket)
            self._cancel_timer()
            if state is not h11.SEND_BODY:
                self.waiting_since = None  # the whole request is in: the service's turn

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if (not self.transport.is_closing() and self.conn.their_state is h11.IDLE
                and self._header_timer is None):
            self._await_request()  # idle between requests: the next headers have a deadline

    # ------------------------------------------------------------------ the rules
    def _await_request(self) -> None:
        self.waiting_since = time.monotonic()
        self._cancel_timer()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _cancel_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.conn.their_state is h11.IDLE and self in self.connections:
            self.transport.close()  # no complete request headers in time

    def _make_room(self) -> None:
        open_ = [c for c in self.connections
                 if not getattr(c, "transport", None) or not c.transport.is_closing()]
        if len(open_) <= self.max_connections:
            return  # the excess is already closing
        waiting = [c for c in open_ if c is not self and isinstance(c, GuardedH11Protocol)
                   and c.waiting_since is not None]
        victim = min(waiting, key=lambda c: c.waiting_since or 0.0, default=self)
        if victim is self:
            log.warning("%d connections open, each being answered: closed a new one",
                        len(open_) - 1)
        victim.transport.close()


def guarded_protocol(max_connections: int,
                     header_timeout_s: float = HEADER_TIMEOUT_S) -> type[GuardedH11Protocol]:
    """A :class:`GuardedH11Protocol` class with these limits, for ``uvicorn.Config(http=...)``."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,),
                {"max_connections": int(max_connections),
                 "header_timeout_s": float(header_timeout_s)})
