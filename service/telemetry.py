"""Live telemetry fan-out: pull decimated frames from the bench, push them to WebSocket viewers.

One asyncio task polls ``BenchClient.telemetry(since_seq)`` (in a worker thread: the client
blocks) and the bench status, keeps a ring of recent frames, and puts every batch into each
viewer's bounded queue. A slow viewer loses its oldest messages, never slows the others or
the bench; frames keep the bench's ``seq`` and each viewer's messages are numbered
(``msg_seq``, per viewer), so a viewer can see both kinds of gap.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from typing import Any

from .bench import BenchGateway

log = logging.getLogger("brakebench.service")

VIEWER_QUEUE = 64  #: messages buffered per viewer before the oldest are dropped


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf become None (browsers' JSON.parse rejects NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if hasattr(x, "tolist"):
        return _clean(x.tolist())
    return x


class Viewer:
    def __init__(self, every: int):
        self.queue: asyncio.Queue[dict] = asyncio.Queue(VIEWER_QUEUE)
        self.every = max(1, every)
        self.dropped = 0
        self.sent = 0  # this viewer's message counter: a jump in msg_seq means dropped messages
        self._n = 0  # frames seen, for decimation by count (bench seq steps are not known)

    def pick(self, frames: list[dict]) -> list[dict]:
        if self.every == 1:
            return frames
        out = [f for i, f in enumerate(frames) if (self._n + i) % self.every == 0]
        self._n += len(frames)
        return out

    def offer(self, msg: dict) -> None:
        self.sent += 1
        msg = {**msg, "msg_seq": self.sent}
        while True:
            try:
                self.queue.put_nowait(msg)
                return
            except asyncio.QueueFull:
                self.queue.get_nowait()
                self.dropped += 1


class TelemetryHub:
    def __init__(self, bench: BenchGateway, poll_s: float = 0.05, ring_frames: int = 2000,
                 status_every_s: float = 0.2, unwatched_poll_s: float = 1.0):
        self.bench = bench
        self.poll_s = poll_s
        self.status_every_s = status_every_s
        #: with no viewer the frames are only kept for one that connects later: fetched in
        #: larger batches (the bench keeps 50 s of them), and the status as seldom
        self.unwatched_poll_s = max(poll_s, unwatched_poll_s)
        self._watched = asyncio.Event()
        self.ring: collections.deque[dict] = collections.deque(maxlen=ring_frames)
        self.viewers: set[Viewer] = set()
        self.last_seq = -1
        self._client: Any = None  #: the bench client last read (a restart brings a new one)
        self.msg_seq = 0
        self.frames_in = 0
        self.status: dict[str, Any] | None = None
        self.error: str | None = None
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="telemetry")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    def subscribe(self, hz: float | None) -> Viewer:
        every = 1 if not hz else max(1, round(100.0 / hz))  # the bench decimates to ~100 Hz
        v = Viewer(every)
        self.viewers.add(v)
        self._watched.set()  # ends an unwatched wait: the first viewer is served at once
        return v

    def unsubscribe(self, v: Viewer) -> None:
        self.viewers.discard(v)

    def _broadcast(self, kind: str, payload: Any) -> None:
        self.msg_seq += 1
        for v in list(self.viewers):
            if kind == "frames":
                sel = v.pick(payload)
                if sel:
                    v.offer({"type": kind, "frames": sel})
            else:
                v.offer({"type": kind, "status": payload})

    def _fetch(self, since_seq: int) -> list[dict]:
        """New frames, JSON-safe (worker thread). The first batch is the bench's whole buffer:
        cleaning it on the event loop would hold every request behind it."""
        client = self.bench.client
        if client is not self._client:  # a new bench process: its frames count from 0 again
            self._client, self.last_seq, since_seq = client, -1, -1
        frames = self.bench.call("telemetry", since_seq)
        return [_clean(f) for f in frames if int(f.get("seq", -1)) > since_seq]

    def _fetch_status(self) -> dict[str, Any]:
        return _clean(self.bench.status())

    async def _run(self) -> None:
        next_status = 0.0
        while True:
            try:
                fresh = await asyncio.to_thread(self._fetch, self.last_seq)
                if fresh:
                    self.last_seq = int(fresh[-1]["seq"])
                    self.frames_in += len(fresh)
                    self.ring.extend(fresh)
                    self._broadcast("frames", fresh)
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + (self.status_every_s if self.viewers
                                         else self.unwatched_poll_s)
                    self.status = await asyncio.to_thread(self._fetch_status)
                    self._broadcast("status", self.status)
                self.error = None
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a dead bench must not kill the service: say why
                if self.error != str(exc):
                    log.warning("telemetry: %s", exc)
                self.error = str(exc)
                await asyncio.sleep(0.5)
            if self.viewers:
                await asyncio.sleep(self.poll_s)
            else:
                self._watched.clear()
                try:
                    await asyncio.wait_for(self._watched.wait(), self.unwatched_poll_s)
                except TimeoutError:
                    pass
                next_status = 0.0 if self.viewers else next_status
