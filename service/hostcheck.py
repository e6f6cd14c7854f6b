"""Refuse requests for other host names (DNS rebinding) and WebSockets from other origins.

A page on ``evil.example`` whose name an attacker re-points at 127.0.0.1 makes the browser send
its requests here with ``Host: evil.example`` (and, for a WebSocket, ``Origin:
http://evil.example``); the same-origin policy then lets that page read the answers. So every
HTTP request and WebSocket must name one of the service's own hosts (127.0.0.1, localhost,
::1 and the ``--host`` it was started with), with any port, and a WebSocket that carries an
``Origin`` must come from one of them. Refused: HTTP 400 (``invalid Host header``) and 403
for a WebSocket origin, before any route runs. Plain ASGI, so it costs a header lookup.
"""

from __future__ import annotations

import ipaddress
import json
from urllib.parse import urlsplit

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
MAX_ECHO = 60  #: characters of a refused value quoted back


def allowed_hosts(bind_host: str | None) -> frozenset[str]:
    hosts = set(LOCAL_HOSTS)
    if bind_host and bind_host not in ("0.0.0.0", "::"):
        hosts.add(bind_host.strip("[]").lower())
    return frozenset(hosts)


def host_name(value: str) -> str | None:
    """``"127.0.0.1:8000"`` → ``127.0.0.1``; ``"[::1]:80"`` → ``::1``; lower case. None for what
    is no Host header (RFC 9110: a host and an optional port, nothing else): user information
    (``127.0.0.1:80@evil.example``), a path, a query, a port that is no number."""
    v = value.strip()
    if not v or any(c in v for c in "@/?#\\ \t"):
        return None
    if v.count(":") > 1 and not v.startswith("["):  # a bare IPv6 address, as some clients send
        try:
            return ipaddress.IPv6Address(v).compressed
        except ValueError:
            return None
    try:
        u = urlsplit("//" + v)
        u.port  # noqa: B018 - raises ValueError for a port that is not a number in range
    except ValueError:
        return None
    return u.hostname or None  # lower case, IPv6 brackets taken off


class HostCheck:
    def __init__(self, app, hosts: frozenset[str]):
        self.app = app
        self.hosts = hosts

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host = origin = None
        for k, v in scope.get("headers", ()):
            if k == b"host":
                host = v.decode("latin-1")
            elif k == b"origin":
                origin = v.decode("latin-1")
        if host is None or host_name(host) not in self.hosts:
            return await _refuse(scope, receive, send, 400,
                                 f"invalid Host header {(host or '')[:MAX_ECHO]!r}: this "
                                 f"service answers to {', '.join(sorted(self.hosts))}")
        if kind == "websocket" and origin is not None and origin != "null" and (
                _origin_host(origin) not in self.hosts):
            return await _refuse(scope, receive, send, 403,
                                 f"WebSocket origin {origin[:MAX_ECHO]!r} is not allowed")
        return await self.app(scope, receive, send)


def _origin_host(origin: str) -> str | None:
    try:
        netloc = urlsplit(origin).netloc
    except ValueError:  # e.g. an unclosed "[" in the address
        return None
    return host_name(netloc)


async def _refuse(scope, receive, send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode())]
    if scope["type"] == "websocket":
        await receive()  # websocket.connect
        if "websocket.http.response" in scope.get("extensions", {}):
            await send({"type": "websocket.http.response.start", "status": status,
                        "headers": headers})
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            await send({"type": "websocket.close", "code": 4403})
        return
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
