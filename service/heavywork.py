"""Analysis work off the event loop, with an admission limit.

The FME over 10⁴ points or a β map takes seconds of CPU. In the service's own process it
would hold the GIL against the event loop, so every other request — the e-stop included —
would queue behind it. It runs instead in one worker process (started on first use, with the
``spawn`` method: the service has threads), returning its answer as JSON bytes, so the event
loop only copies bytes. At most :attr:`HeavyWork.limit` requests are admitted at once (one
computing, the others waiting their turn); more get 429 with ``Retry-After`` at once.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from fastapi import HTTPException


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
        if self.inflight >= self.limit:
            self.refused += 1
            raise HTTPException(429, f"analysis busy: {self.inflight} requests in progress "
                                     f"(at most {self.limit}); retry shortly",
                                headers={"Retry-After": "1"})
        self.inflight += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(
                self._executor(), _as_json, fn, args)
        finally:
            self.inflight -= 1

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def _as_json(fn: Callable[..., Any], args: tuple) -> bytes:
    """Runs in the worker: a ValueError comes back as one, to become a 422."""
    return json.dumps(fn(*args), allow_nan=False).encode()
