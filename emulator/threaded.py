"""A server of the emulator run from a daemon thread of this process (tests, in-thread tools):
its own event loop, started and stopped from the calling thread."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Awaitable, Callable
from typing import Any

from .build import build_rig
from .rig import EmulatedRig
from .serving import EmulatorServer, new_event_loop, start_server
from .sharing import Arbiter


class ServerThread:
    """Runs the server that ``start()`` (a coroutine function) starts and returns (it has a
    ``close()`` coroutine) on a new event loop in a daemon thread; ``target`` is what
    :meth:`call` hands its function. An error starting it is raised here."""

    def __init__(self, start: Callable[[], Awaitable[Any]], target: Any,
                 event_loop: str = "auto", name: str = "brakebench-emulator"):
        self._target = target
        self._loop = new_event_loop(event_loop)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: Any = None
        self._thread = threading.Thread(target=self._run, args=(start,), daemon=True, name=name)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error

    def _run(self, start: Callable[[], Awaitable[Any]]) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(start())
        except BaseException as exc:  # reported to the constructor
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._server.close())
        self._loop.close()

    def call(self, fn: Callable[[Any], Any], timeout_s: float = 10.0) -> Any:
        """Run ``fn(target)`` on the server's thread and return its result."""

        async def _do():
            return fn(self._target)

        return asyncio.run_coroutine_threadsafe(_do(), self._loop).result(timeout_s)

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class EmulatorHandle(ServerThread):
    """An emulator served from a daemon thread of this process: ``call(fn)`` runs ``fn(rig)``
    on its thread."""

    def __init__(self, rig: EmulatedRig, host: str, port: int, event_loop: str = "auto",
                 **server_kw):
        self.rig = rig
        super().__init__(lambda: start_server(rig, host, port, **server_kw), rig, event_loop)
        self.host, self.port = self._server.host, self._server.port

    def inject(self, **faults) -> None:
        self.call(lambda rig: rig.inject(**faults))

    @property
    def arbiter(self) -> Arbiter:
        """Who commands the rig; ``refused`` counts other connections' writes."""
        return self._server.arbiter

    @property
    def server(self) -> EmulatorServer:
        return self._server


def run_emulator_in_thread(host: str = "127.0.0.1", port: int = 0,
                           max_connections: int = 64, single_master: bool = True,
                           event_loop: str = "auto", master_key: str | None = None,
                           idle_timeout_s: float = 30.0, **kw) -> EmulatorHandle:
    return EmulatorHandle(build_rig(**kw), host, port, event_loop,
                          max_connections=max_connections, single_master=single_master,
                          master_key=master_key, idle_timeout_s=idle_timeout_s)
