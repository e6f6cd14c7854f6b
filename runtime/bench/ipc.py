"""The bench process's channels: one authenticated ``multiprocessing.connection`` listener on
127.0.0.1 (port chosen by the OS), the owner's command channel and its read channel.

The owner connects first; while it is served, its read channel (the same key) is accepted on
another thread, so a command that takes seconds (an experiment start that starts an emulator,
a reset) does not freeze the page's status and telemetry. Each message is a request
(:mod:`.requests`) answered ``("ok", result)``, ``("value_error", message)`` or
``("refused", message)`` (:func:`brakebench.runtime.bench.api.handle`).
"""

from __future__ import annotations

import os
import socket
import sys
import threading
import traceback
from multiprocessing import AuthenticationError
from multiprocessing.connection import Connection, answer_challenge, deliver_challenge

from .api import handle
from .bench import Bench
from .requests import READ_REQUESTS, Close, Refused, request_name

#: how long a connecting client may take over the authentication handshake
HANDSHAKE_TIMEOUT_S = 5.0


def authenticate(sock: socket.socket, authkey: bytes, peer) -> Connection | None:
    """The HMAC challenge both ways (as ``multiprocessing.connection.Listener.accept``), or
    None for a client that fails it, closes early or stalls: the owner must still be able to
    connect after a wrong-key, connect-and-close or silent connection."""
    sock.setblocking(True)
    conn = Connection(sock.detach())
    # a client that never answers would hold the only accepting thread: cut it off
    timer = threading.Timer(HANDSHAKE_TIMEOUT_S, _shutdown_fd, (conn.fileno(),))
    timer.daemon = True
    timer.start()
    try:
        deliver_challenge(conn, authkey)
        answer_challenge(conn, authkey)
        return conn
    except (AuthenticationError, EOFError, OSError) as exc:
        print(f"brakebench bench: refused a connection from {peer[0]}:{peer[1]} "
              f"({type(exc).__name__}: {exc or 'closed'})", file=sys.stderr, flush=True)
        conn.close()
        return None
    finally:
        timer.cancel()


def _shutdown_fd(fd: int) -> None:
    try:
        s = socket.socket(fileno=os.dup(fd))
    except OSError:
        return
    try:
        s.shutdown(socket.SHUT_RDWR)  # the blocked read returns EOF
    except OSError:
        pass
    finally:
        s.close()


def accept_reads(listener: socket.socket, authkey: bytes, bench: Bench) -> None:
    """Serve the owner's read channel: status, telemetry and the other reads
    (:data:`READ_REQUESTS`), on their own thread. One read connection at a time; it needs the
    same key as the owner's."""
    while True:
        try:
            sock, peer = listener.accept()
        except OSError:
            return  # the listener closed: the process is shutting down
        conn = authenticate(sock, authkey, peer)
        if conn is not None:
            serve_conn(bench, conn, READ_REQUESTS)


def serve_conn(bench: Bench, conn, only: frozenset[type] | None = None) -> bool:
    """Serve one client connection. Returns True when the client asked the process to close
    (or, for the owner's channel, went away). ``only``: the request types this channel serves
    (a read channel: its end or a :class:`Close` on it ends only the channel)."""
    with conn:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                return only is None  # the owner is gone: shut down (brakes released in close)
            except Exception as exc:  # noqa: BLE001 - a message that does not unpickle
                request = exc
            if isinstance(request, Close):
                conn.send(("ok", None))
                return only is None
            if only is not None and type(request) not in only:
                served = ", ".join(sorted(request_name(t) for t in only))
                conn.send(("refused", f"{request_name(request)}: the read channel serves only "
                                      f"{served}"))
                continue
            try:
                reply = ("ok", handle(bench, request))
            except ValueError as exc:
                reply = ("value_error", str(exc))
            except Refused as exc:
                reply = ("refused", str(exc))
            except Exception as exc:  # report, keep serving
                reply = ("refused", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            try:
                conn.send(reply)
            except (EOFError, OSError):
                return True
