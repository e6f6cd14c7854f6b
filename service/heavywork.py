"""Analysis work off the event loop, with an admission limit.

The FME over 10⁴ points or a β map takes seconds of CPU. In the service's own process it
would hold the GIL against the event loop, so every other request — the e-stop included —
would queue behind it. It runs instead in one worker process (started on first use, with the
``spawn`` method: the service has threads), returning its answer as JSON bytes, so the event
loop only copies bytes. At most :attr:`HeavyWork.limit` requests are admitted at once (one
computing, the others waiting their turn); more get 429 with ``Retry-After`` at once.

Admission and the token check happen in :class:`HeavyGate`, an ASGI wrapper, *before* the
request body is read: a 10⁴-point body is ~0.5 MB of JSON whose parsing and validation would
otherwise run on the event loop for every refused request too.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

HEAVY = {("POST", "/api/analysis/fme"), ("GET", "/api/analysis/beta-map")}


class HeavyGate:
    """Token and admission for the heavy analysis routes, before the body is read."""

    def __init__(self, app, get_state: Callable[[], Any]):
        self.app, self.get_state = app, get_state

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or (scope["method"], scope["path"]) not in HEAVY:
            return await self.app(scope, receive, send)
        state = self.get_state()
        heavy: HeavyWork | None = getattr(state, "heavy", None)
        if heavy is None:
            return await self.app(scope, receive, send)
        from .auth import token_ok

        given = None
        for k, v in scope.get("headers", ()):
            if k == b"authorization" and v[:7].lower() == b"bearer ":
                given = v[7:].decode("latin-1").strip()
                break
            if k == b"x-bench-token":
                given = v.decode("latin-1")
                break
        if not token_ok(state.token, given):
            return await _answer(send, 401, "missing or wrong access token "
                                 "(Authorization: Bearer <token>)",
                                 [(b"www-authenticate", b"Bearer")])
        if heavy.inflight >= heavy.limit:
            heavy.refused += 1
            return await _answer(send, 429, f"analysis busy: {heavy.inflight} requests in "
                                 f"progress (at most {heavy.limit}); retry shortly",
                                 [(b"retry-after", b"1")])
        heavy.inflight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            heavy.inflight -= 1


async def _answer(send, status: int, detail: str, extra: list) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *extra]})
    await send({"type": "http.response.body", "body": body})


class HeavyWork:
    def __init__(self, limit: int = 2):
        self.limit = limit
        self.inflight = 0  #: admitted requests (event-loop thread only)
        self.refused = 0
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1,
                                             mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    async def run(self, fn: Callable[..., Any], *args: Any) -> bytes:
        """``json.dumps(fn(*args))`` computed in the worker process."""
        return await asyncio.get_running_loop().run_in_executor(
            self._executor(), _as_json, fn, args)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def _as_json(fn: Callable[..., Any], args: tuple) -> bytes:
    """Runs in the worker: a ValueError comes back as one, to become a 422."""
    return json.dumps(fn(*args), allow_nan=False).encode()
