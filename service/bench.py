"""The service's one handle on the bench process: a :class:`brakebench.runtime.client.BenchClient`.

:class:`BenchGateway` serialises calls (the client owns one channel to the bench process),
keeps the last status for cheap reads, and turns the client's "state does not allow it"
errors into :class:`BenchRefused` (HTTP 409). Input errors stay ``ValueError`` (HTTP 422).
The gateway never reaches into the loop: it only calls the client's public methods.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from typing import Any, Protocol

from brakebench.realtime.accounting import CpuMeter


class BenchRefused(RuntimeError):
    """The bench refused a command (wrong state, fault latched, process gone)."""


def _bench_error_types() -> tuple[type[BaseException], ...]:
    types: list[type[BaseException]] = [ConnectionError, EOFError, TimeoutError]
    try:
        from brakebench.runtime.client import BenchError  # the bench process's refusal

        types.append(BenchError)
    except ImportError:  # pragma: no cover - runtime not installed yet
        pass
    return tuple(types)


class BenchClientLike(Protocol):
    """The bench-process contract (see ``runtime/client.py``)."""

    def status(self) -> dict: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def reset_fault(self) -> None: ...
    def estop(self) -> None: ...
    def set_walls(self, walls: list[dict]) -> None: ...
    def set_scene(self, walls: list[dict], shapes: list[dict]) -> None: ...
    def start_experiment(self, experiment_id: str, doc: dict) -> None: ...
    def stop_experiment(self) -> None: ...
    def wait_experiment(self, timeout_s: float) -> dict | None: ...
    def telemetry(self, since_seq: int) -> list[dict]: ...
    def log_files(self, experiment_id: str) -> dict: ...
    def close(self) -> None: ...


#: the client calls that may run beside a command in progress, where the client says so
#: (``concurrent_reads``: :class:`brakebench.runtime.client.BenchClient` has a read channel)
READS = frozenset({"status", "telemetry", "timing", "log_files", "wait_experiment"})


class BenchGateway:
    def __init__(self, client: BenchClientLike):
        self.client = client
        self._lock = threading.RLock()
        self._errors = _bench_error_types() + (BenchRefused,)
        self._status: dict[str, Any] | None = None
        self._status_t = 0.0
        self._refreshing = False
        self._gen = 0  #: bumped by every command
        self._inflight: tuple[int, asyncio.Future[dict[str, Any]]] | None = None
        self._cpu = CpuMeter()  #: this process's CPU, beside the bench's and the emulator's
        #: sections added to every status: name -> callable returning a dict
        self.extra_status: dict[str, Any] = {}
        self.note: str | None = None  #: the supervisor's last word, for errors

    def _with_service_cost(self, st: dict[str, Any]) -> dict[str, Any]:
        """``cost.cpu_pct.service`` (% of one core, over at least a second) added to the bench's
        figures, and ``cost.total_cpu_pct`` the sum of all three: what the bench costs the host
        is the service too."""
        svc = self._cpu.sample({"service": os.getpid()}, None)["cpu_pct"].get("service")
        cost = dict(st.get("cost") or {})
        cpu = {**(cost.get("cpu_pct") or {}), "service": svc}
        known = [v for v in cpu.values() if v is not None]
        cost["cpu_pct"], cost["total_cpu_pct"] = cpu, (sum(known) if known else None)
        return {**st, "cost": cost}

    def replace_client(self, client: BenchClientLike) -> BenchClientLike:
        """Put a new bench client in place of a dead one; returns the old one."""
        with self._lock:
            old, self.client = self.client, client
            self._gen += 1
            self._status = None
            return old

    def call(self, method: str, *args: Any) -> Any:
        client = self.client
        if method in READS and getattr(client, "concurrent_reads", False):
            # the client's read channel: not behind a command in progress (a start that
            # starts an emulator takes seconds)
            return self._guarded(client, method, args)
        with self._lock:
            return self._guarded(self.client, method, args)

    def _guarded(self, client: BenchClientLike, method: str, args: tuple) -> Any:
        try:
            return getattr(client, method)(*args)
        except ValueError:
            raise
        except self._errors as exc:
            raise BenchRefused(self._why(exc)) from exc

    def _why(self, exc: BaseException) -> str:
        msg = str(exc) or type(exc).__name__
        if self.note and "gone" in msg:
            msg += f"; {self.note}"
        return msg

    def cached_status(self, max_age_s: float) -> dict[str, Any] | None:
        """The last status if younger than ``max_age_s``; also (marked ``stale_s``) if older
        while a refresh is already waiting on the bench (e.g. behind a slow
        ``start_experiment``): readers then never pile up threads behind the channel."""
        st = self._status
        if st is None:
            return None
        age = time.monotonic() - self._status_t
        if age <= max_age_s:
            return st
        if self._refreshing:
            return {**st, "stale_s": round(age, 3)}
        return None

    def status(self, max_age_s: float = 0.0) -> dict[str, Any]:
        """Bench status; a cached copy no older than ``max_age_s`` when that is > 0."""
        now = time.monotonic()
        if max_age_s > 0 and self._status is not None and now - self._status_t <= max_age_s:
            return self._status
        gen = self._gen
        self._refreshing = True
        try:
            st = self._with_service_cost(self.call("status"))
        finally:
            self._refreshing = False
        if self.extra_status:
            st = {**st, **{k: fn() for k, fn in self.extra_status.items()}}
        if gen == self._gen:  # a status read before a command must not be kept after it
            self._status, self._status_t = st, time.monotonic()
        return st

    async def fresh_status(self) -> dict[str, Any]:
        """Ask the bench, from the event loop, with at most one question in flight: requests
        that arrive meanwhile await the same answer. (Readers that found no fresh copy before
        a refresh thread had marked itself each started another worker thread; while the
        bench is slow to answer, each waits on the one channel holding a thread-pool slot.)"""
        gen, cur = self._gen, self._inflight
        if cur is not None and cur[0] == gen and not cur[1].done():
            fut = cur[1]
        else:  # none in flight, or asked before a command since: a status from after it
            fut = asyncio.ensure_future(asyncio.to_thread(self.status))
            self._inflight = (gen, fut)
        return await asyncio.shield(fut)  # one caller giving up does not cancel the others'

    def estop(self) -> None:
        # Safety first: no waiting behind the lock if another call is stuck on a dead channel;
        # the client must accept an e-stop from any thread (contract: "at once, from any state").
        try:
            self.client.estop()
        except ValueError:
            raise
        except self._errors as exc:
            raise BenchRefused(str(exc) or type(exc).__name__) from exc
        self._gen += 1
        self._status = None

    def command(self, method: str, *args: Any) -> Any:
        out = self.call(method, *args)
        self._gen += 1
        self._status = None  # the next read asks the bench: no copy from before the command
        return out

    def close(self) -> None:
        with self._lock:
            self.client.close()
