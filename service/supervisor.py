"""The service's watch on the bench process: a dead one is started again.

A bench process that dies (``kill -9``, a crash) takes its loop with it; the rig's comms
watchdog releases the brakes, and the emulator (its child, with ``PR_SET_PDEATHSIG``) goes
too. Without a new one every command would answer 409 for ever. The supervisor polls the
client's process; when it is gone it records why, starts a new bench through the same factory
(with a doubling back-off, at most :data:`RETRIES` failed starts in a row), hands it to the
:class:`~brakebench.service.bench.BenchGateway` and pushes the scene's walls again. The new
bench comes up idle (brakes released). A start counts as failed when the factory raises, when
what it returns is not running (or is the dead client itself), and when the new bench dies
within :data:`STABLE_S` of its start; only a bench that has run that long clears the count.
What happened is in ``GET /api/bench`` under ``service_supervisor`` (with ``bench_pid``, the
process now watched) and on the page. The queue runner records a run that was in progress as
``faulted`` ("lost the bench process") and stops the queue.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from .bench import BenchClientLike, BenchGateway

log = logging.getLogger("brakebench.service")

POLL_S = 0.2
RETRIES = 5
BACKOFF_S = 0.5
#: a restarted bench that dies sooner than this after its start counts as a failed start
STABLE_S = 10.0


class BenchSupervisor:
    def __init__(self, gw: BenchGateway, spawn: Callable[[], BenchClientLike], scene: Any):
        self.gw, self.spawn, self.scene = gw, spawn, scene
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="bench-supervisor", daemon=True)
        self.restarts = 0
        self.gave_up = False
        self.events: list[list] = []  # [wall time, text], the last 10
        gw.extra_status["service_supervisor"] = self.info

    def info(self) -> dict[str, Any]:
        return {"bench_restarts": self.restarts, "gave_up": self.gave_up,
                "bench_pid": getattr(self.gw.client, "pid", None),
                "events": [list(e) for e in self.events]}

    def start(self) -> None:
        if callable(getattr(self.gw.client, "alive", None)):
            self._thread.start()  # a client without a process to watch (tests): nothing to do

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)

    def _note(self, text: str) -> None:
        self.events.append([time.time(), text])
        del self.events[:-10]
        self.gw.note = text
        log.warning("%s", text)

    def _main(self) -> None:
        failures = 0
        started: float | None = None  # when the bench in place was started here (None: not)
        while not self._stop.wait(POLL_S):
            client = self.gw.client
            if client.alive():
                if failures and started is not None and \
                        time.monotonic() - started >= STABLE_S:
                    failures = 0  # the restarted bench holds: a new series of attempts
                continue
            if started is not None:
                if time.monotonic() - started < STABLE_S:
                    failures += 1  # it died right after its start: that start failed
                started = None
            proc = getattr(client, "_proc", None)
            code = proc.returncode if proc is not None else None
            gone = f"pid {getattr(client, 'pid', '?')}, code {code}"
            if failures >= RETRIES:
                if not self.gave_up:
                    self.gave_up = True
                    self._note(f"bench process exited ({gone}); gave up after {failures} "
                               "failed restarts: restart the service")
                continue
            wait = BACKOFF_S * 2 ** failures
            self._note(f"bench process exited ({gone}); starting a new one in {wait:g} s "
                       f"(attempt {failures + 1} of {RETRIES}); the brakes are released")
            if self._stop.wait(wait):
                return
            try:
                new = self.spawn()
            except Exception as exc:  # noqa: BLE001 - count it and back off
                failures += 1
                self._note(f"bench restart failed: {type(exc).__name__}: {exc}")
                continue
            if new is client or not _running(new):
                # the factory handed back the dead client, or a process that is gone already
                failures += 1
                self._note("bench restart failed: the new bench process "
                           f"(pid {getattr(new, 'pid', '?')}) is not running")
                if new is not client:
                    _close_quietly(new)
                continue
            old = self.gw.replace_client(new)
            _close_quietly(old)  # the old process is gone; free what is left
            started = time.monotonic()
            self.restarts += 1
            try:
                self.scene.push()
            except Exception as exc:  # noqa: BLE001 - the walls come back with the next change
                log.warning("could not push the walls to the new bench: %s", exc)
            self._note(f"bench process restarted (pid {getattr(new, 'pid', '?')}); "
                       "the bench is idle")


def _running(client: BenchClientLike) -> bool:
    alive = getattr(client, "alive", None)
    return bool(alive()) if callable(alive) else True


def _close_quietly(client: BenchClientLike) -> None:
    try:
        client.close()
    except Exception:  # noqa: BLE001 - a dead or half-started bench: free what is left
        pass
