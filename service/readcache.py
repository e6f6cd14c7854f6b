"""Encoded copies of the queue and the history, rebuilt only when the store changes.

``GET /api/queue`` and ``GET /api/experiments`` are polled by every open page. A poll cost the
service process ~1.5 ms of CPU (queue: thread-pool hops for its dependencies, see
:mod:`brakebench.service.deps`, three SQLite reads, pydantic validation) and 10–12 ms (history of
100 records with summaries: mostly parsing their JSON columns and validating them) — at 300 req/s
0.45 and ~3 CPU-seconds per second, near or past what the niced service gets of two shared
cores, so requests queued up. Here each record is encoded once per :attr:`Store.generation`
(the count of committed changes) with the same pydantic model the OpenAPI document names; a
request joins bytes. The running experiment's ``progress`` changes without a store change, so
that one record is encoded per request.

Durability is unchanged: every change still commits to SQLite first; this is a read-side copy.
A miss (the first read after a change) reads SQLite in a worker thread, so a commit's fsync
never stalls the event loop, and a copy built while another commit landed is not kept.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import TypeAdapter

from .schemas import Experiment
from .store import Store

_EXPERIMENT = TypeAdapter(Experiment)


def encode_record(rec: dict[str, Any]) -> bytes:
    """One experiment record as the API sends it (NaN/inf become null, as pydantic does)."""
    return _EXPERIMENT.dump_json(_EXPERIMENT.validate_python(rec))


@dataclass(frozen=True, slots=True)
class Encoded:
    """A record and its encoding (``progress`` null)."""

    rec: dict[str, Any]
    body: bytes


def _encode(rec: dict[str, Any]) -> Encoded:
    return Encoded(rec, encode_record(rec))


MAX_RECORDS = 512  #: single records kept per generation (an open endpoint: bounded memory)


class ReadCache:
    def __init__(self, store: Store):
        self.store = store
        self._entries: tuple[int, dict[Any, Any]] = (-1, {})
        self.misses = 0  #: reads that went to SQLite (tests, benchmarks)

    def _current(self) -> tuple[int, dict[Any, Any]]:
        gen = self.store.generation
        if self._entries[0] != gen:
            self._entries = (gen, {})
        return self._entries

    async def _build(self, gen: int, entries: dict[Any, Any], key: Any,
                     build: Callable[[], Any]) -> Any:
        self.misses += 1
        value = await asyncio.to_thread(build)
        if self.store.generation == gen:  # else built during a commit: correct now, not kept
            entries[key] = value
        return value

    async def _get(self, key: Any, build: Callable[[], Any]) -> Any:
        gen, entries = self._current()
        if key in entries:
            return entries[key]
        return await self._build(gen, entries, key, build)

    async def queue(self) -> tuple[Encoded | None, bytes]:
        """The running record (if any), and the queue's items as one JSON array."""

        def build() -> tuple[Encoded | None, bytes]:
            cur = self.store.running()
            items = [encode_record(r) for r in self.store.queue()]
            return (_encode(cur) if cur else None), b"[" + b",".join(items) + b"]"

        return await self._get("queue", build)

    async def history(self, limit: int) -> list[Encoded]:
        """The newest ``limit`` records. One list per generation, of the largest limit asked
        so far (at least 100), sliced: any number of different limits cost one copy."""
        gen, entries = self._current()
        have = entries.get("history")
        if have is not None and (have[0] >= limit or len(have[1]) < have[0]):
            return have[1][:limit]
        n = max(limit, 100, have[0] if have else 0)
        built = await self._build(gen, entries, "history",
                                  lambda: (n, [_encode(r) for r in self.store.history(n)]))
        return built[1][:limit]

    async def record(self, eid: str) -> Encoded:
        """One record; :class:`brakebench.service.store.NotFound` if there is none."""
        gen, entries = self._current()
        key = ("record", eid)
        if key in entries:
            return entries[key]
        if sum(1 for k in entries if isinstance(k, tuple)) >= MAX_RECORDS:
            self.misses += 1  # full: answer without keeping it
            return await asyncio.to_thread(lambda: _encode(self.store.get(eid)))
        return await self._build(gen, entries, key, lambda: _encode(self.store.get(eid)))


def with_progress(enc: Encoded, progress: float | None) -> bytes:
    """The record's encoding, with ``progress`` filled in when there is one."""
    if progress is None:
        return enc.body
    return encode_record({**enc.rec, "progress": progress})


def queue_body(running: bool, note: str | None, current: bytes | None, items: bytes) -> bytes:
    """The ``QueueState`` document, fields in the model's order."""
    return b'{"running":%s,"note":%s,"current":%s,"items":%s}' % (
        b"true" if running else b"false", json.dumps(note).encode(), current or b"null", items)
