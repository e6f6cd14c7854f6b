"""The bench process's start and end: ``python -m brakebench.runtime.benchproc``.

It reads one JSON line of configuration on stdin (:class:`BenchConfig`), opens a
``multiprocessing.connection`` listener on 127.0.0.1 (port chosen by the OS, authenticated with
the key from the config), prints ``{"address": [host, port], "pid": …, "rt_cpu": …}`` on stdout
and serves requests until told to close or until its parent's channel goes away.

The loop has this interpreter to itself apart from the request threads, which only copy small
dicts: the service's HTTP load lives in another process (measured: sharing the GIL with FastAPI
drops a 1 kHz loop to ~812 Hz). The switch interval is lowered so the loop thread gets the GIL
back within ~0.5 ms when a request thread is busy (:mod:`brakebench.realtime.process`).
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time

from brakebench.realtime.process import freeze_heap, short_switch_interval

from .bench import Bench
from .config import BenchConfig
from .ipc import accept_reads, authenticate, serve_conn
from .stdout import say_address, say_error


def serve(cfg: BenchConfig) -> None:
    short_switch_interval()
    import logging

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # faults are reported, not logged
    authkey = bytes.fromhex(cfg.authkey)
    listener = socket.create_server(("127.0.0.1", 0), backlog=8)
    bench = None
    try:
        bench = Bench(cfg)
    except Exception as exc:
        say_error(exc)
        listener.close()
        raise SystemExit(2) from None
    # E-stop out of band: the client signals SIGUSR1, which this (main, request-serving) thread
    # handles between bytecodes even while it is busy with another request such as an emulator
    # swap; the loop latches the fault within one period.
    signal.signal(signal.SIGUSR1, lambda signum, frame: bench.loop.estop_nowait())
    freeze_heap()
    if cfg.test_hooks.start_delay_s:
        time.sleep(cfg.test_hooks.start_delay_s)
    say_address(list(listener.getsockname()[:2]), os.getpid(), bench.rt_cpu)
    stop = threading.Event()

    def on_term(signum, frame):  # noqa: ARG001
        stop.set()
        try:
            listener.close()
        except OSError:
            pass

    signal.signal(signal.SIGTERM, on_term)
    try:
        while not stop.is_set():
            try:
                sock, peer = listener.accept()
            except OSError:
                break
            conn = authenticate(sock, authkey, peer)
            if conn is None:
                continue  # refused and logged: keep listening for the owner
            # while the owner is served here, its read channel is accepted on another thread
            threading.Thread(target=accept_reads, args=(listener, authkey, bench),
                             name="brakebench-reads", daemon=True).start()
            if serve_conn(bench, conn):
                break
    finally:
        bench.close()
        try:
            listener.close()
        except OSError:
            pass


def main() -> None:
    # Ctrl-C in a terminal reaches the whole process group; the owner (service or CLI) decides
    # how to shut down and closes the channel, so the bench ignores SIGINT itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # logs, summaries and emulator files are research data of one user: 0600 files, 0700 dirs
    os.umask(0o077)
    try:
        cfg = BenchConfig.from_json(sys.stdin.readline())
    except (ValueError, TypeError) as exc:  # a configuration this bench does not take
        say_error(exc)
        raise SystemExit(2) from None
    serve(cfg)
