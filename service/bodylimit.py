"""A cap on request bodies: anything larger is refused with 413 before it is parsed.

Uvicorn and FastAPI read a body of any size into memory. The largest legitimate bodies are an
experiment document (at most 16 walls and 1000 hand segments, ~0.2 MB) and
``POST /api/analysis/fme`` (at most 10 000 points, ~0.5 MB); 2 MiB leaves room. A plain ASGI
middleware (no per-request task, unlike Starlette's ``BaseHTTPMiddleware``): a GET costs one
header scan.
"""

from __future__ import annotations

import json
from typing import Any

MAX_BODY_BYTES = 2 * 2**20


class BodyLimit:
    def __init__(self, app: Any, max_bytes: int = MAX_BODY_BYTES):
        self.app, self.max_bytes = app, max_bytes

    async def _refuse(self, send: Any, why: str) -> None:
        body = json.dumps({"detail": why, "field": "body"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        why = f"body: request bodies are limited to {limit} bytes"
        chunked = False
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                if not v.isdigit() or int(v) > limit:
                    await self._refuse(send, f"{why}, content-length is {v[:20].decode('latin-1')}")
                    return
            elif k == b"transfer-encoding":
                chunked = True
        if not chunked:  # no body, or one the server stops at its declared length
            await self.app(scope, receive, send)
            return
        # A chunked body declares no length: read it here, up to the limit, then hand it on.
        chunks: list[bytes] = []
        seen = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":  # client gone
                return
            chunk = msg.get("body", b"")
            seen += len(chunk)
            if seen > limit:
                await self._refuse(send, f"{why}, got more")
                return
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        replay = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replayed() -> dict:
            return replay.pop() if replay else await receive()

        await self.app(scope, replayed, send)
