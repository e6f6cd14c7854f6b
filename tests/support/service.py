"""Helpers for the service tests: run the real app under uvicorn on a free loopback port."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import uvicorn
from brakebench.service.app import create_app
from brakebench.service.config import ServiceConfig

TOKEN = "test-token-0123456789"
_clients: list[httpx.Client] = []  # closed when the service they talk to stops


@contextmanager
def running_service(data_dir: Path, factory, token: str | None = TOKEN, cfg_kw=None, **app_kw):
    """Serve ``create_app`` on 127.0.0.1:<free port>; yields (base_url, app)."""
    cfg = ServiceConfig(data_dir=Path(data_dir), token=token, telemetry_poll_s=0.02,
                        **(cfg_kw or {}))
    app = create_app(cfg, factory, **app_kw)
    sock = socket.socket()
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # see brakebench/cli/cmd_serve.py
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio",
                                           lifespan="on"))
    server.install_signal_handlers = lambda: None  # not the main thread
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    t0 = time.monotonic()
    while not server.started:
        if not th.is_alive() or time.monotonic() - t0 > 20:
            raise RuntimeError("service did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}", app
    finally:
        while _clients:
            _clients.pop().close()
        server.should_exit = True
        th.join(20)
        sock.close()


def controller(base: str, token: str = TOKEN, name: str = "test") -> httpx.Client:
    """An httpx client holding the control lock."""
    c = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=20)
    _clients.append(c)
    r = c.post("/api/control", json={"client": name, "force": True})
    r.raise_for_status()
    c.headers["X-Bench-Lease"] = r.json()["lease"]
    return c


def wait_for(fn, timeout_s: float = 60.0, every_s: float = 0.02, what=None):
    """fn's first truthy answer; AssertionError after timeout_s (with `what`, if given: what
    was seen before the wait, for the failure's message)."""
    t0 = time.monotonic()
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("condition not met in time" + (f"; seen: {what}" if what else ""))
        time.sleep(every_s)
