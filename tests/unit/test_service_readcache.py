"""The read side of the queue and history (service.readcache): encoded once per store change,
never stale, byte-for-byte what the pydantic models say; and the single-flight bench status."""

from __future__ import annotations

import asyncio
import json
import math
import threading

import pytest
from brakebench.service.bench import BenchGateway
from brakebench.service.readcache import ReadCache, queue_body, with_progress
from brakebench.service.schemas import EXPERIMENT_EXAMPLE, Experiment, QueueState
from brakebench.service.store import NotFound, Store
from pydantic import TypeAdapter

SUMMARY = {"status": "completed", "max_gamma_deg": 12.5, "stuck_s": float("nan"),
           "max_penetration_m": float("inf"), "reference_forces_used": ["+W1", "-W2"]}


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "db.sqlite3")
    yield s
    s.close()


def test_generation_counts_commits_not_reads(store):
    g0 = store.generation
    rec = store.add(EXPERIMENT_EXAMPLE, "a")
    assert store.generation == g0 + 1
    store.get(rec["id"]), store.queue(), store.history(), store.running(), store.get_flag("x")
    assert store.generation == g0 + 1
    with pytest.raises(NotFound):
        store.remove("nope")  # rolled back: not a change
    assert store.generation == g0 + 1
    store.set_flag("x", "1")
    assert store.generation == g0 + 2


def test_cache_is_rebuilt_on_every_change_and_only_then(store):
    cache = ReadCache(store)

    async def main():
        a = store.add(EXPERIMENT_EXAMPLE, "a")["id"]
        cur, items = await cache.queue()
        assert cur is None and [e["id"] for e in json.loads(items)] == [a]
        misses = cache.misses
        for _ in range(5):
            assert (await cache.queue())[1] == items
        assert cache.misses == misses  # no SQLite read while nothing changed
        b = store.add(EXPERIMENT_EXAMPLE, "b")["id"]
        assert [e["id"] for e in json.loads((await cache.queue())[1])] == [a, b]
        store.mark_running(a, EXPERIMENT_EXAMPLE)
        cur, items = await cache.queue()
        assert cur.rec["id"] == a and [e["id"] for e in json.loads(items)] == [b]
        store.finish(a, "completed", None, SUMMARY)
        hist = await cache.history(100)
        assert [e.rec["id"] for e in hist] == [a] and (await cache.record(a)).rec["summary"]
        store.remove(a)
        assert await cache.history(100) == []
        with pytest.raises(NotFound):
            await cache.record(a)

    asyncio.run(main())


def test_encoding_is_what_the_response_models_make(store):
    """The hand-joined bodies parse to exactly what FastAPI's response_model would send,
    NaN/inf in a summary included (null, as pydantic writes them)."""
    cache = ReadCache(store)
    done = store.add(EXPERIMENT_EXAMPLE, "done")["id"]
    store.mark_running(done, EXPERIMENT_EXAMPLE)
    store.finish(done, "completed", None, SUMMARY)
    run = store.add(EXPERIMENT_EXAMPLE, "run")["id"]
    store.mark_running(run, {**EXPERIMENT_EXAMPLE, "walls": []})
    for i in range(3):
        store.add({**EXPERIMENT_EXAMPLE, "name": f"q{i}"}, f"q{i}")

    cur, items = asyncio.run(cache.queue())
    body = queue_body(True, 'note with "quotes"', with_progress(cur, 0.25), items)
    want = QueueState.model_validate({
        "running": True, "note": 'note with "quotes"',
        "current": {**store.running(), "progress": 0.25}, "items": store.queue()})
    assert json.loads(body) == json.loads(want.model_dump_json())

    hist = asyncio.run(cache.history(100))
    got = json.loads(b"[" + b",".join(e.body for e in hist) + b"]")
    ta = TypeAdapter(list[Experiment])
    assert got == json.loads(ta.dump_json(ta.validate_python(store.history(100))))
    summary = next(e for e in got if e["id"] == done)["summary"]
    assert summary["stuck_s"] is None and summary["max_penetration_m"] is None
    assert math.isclose(summary["max_gamma_deg"], 12.5)
    assert json.loads(queue_body(False, None, None, b"[]")) == {
        "running": False, "note": None, "current": None, "items": []}


def test_a_copy_built_during_a_commit_is_not_kept(store):
    cache = ReadCache(store)
    a = store.add(EXPERIMENT_EXAMPLE, "a")["id"]
    real_queue = store.queue

    def queue_then_commit():
        out = real_queue()
        store.add(EXPERIMENT_EXAMPLE, "b")  # lands while the copy is being built
        return out

    store.queue = queue_then_commit
    first = asyncio.run(cache.queue())[1]
    store.queue = real_queue
    assert [e["id"] for e in json.loads(first)] == [a]
    assert len(json.loads(asyncio.run(cache.queue())[1])) == 2  # rebuilt, not the old copy


def test_status_refresh_is_single_flight_and_never_from_before_a_command():
    gate = threading.Event()

    class Slow:
        calls = 0

        def status(self):
            Slow.calls += 1
            n = Slow.calls
            gate.wait(10)
            return {"state": "idle", "n": n}

        def estop(self):  # out of band: does not wait for the channel
            pass

    gw = BenchGateway(Slow())

    async def main():
        waiting = [asyncio.ensure_future(gw.fresh_status()) for _ in range(50)]
        await asyncio.sleep(0.05)
        gate.set()
        got = await asyncio.gather(*waiting)
        assert Slow.calls == 1 and {g["n"] for g in got} == {1}
        gate.clear()
        first = asyncio.ensure_future(gw.fresh_status())
        await asyncio.sleep(0.05)
        gw.estop()  # an e-stop while that refresh is in flight
        second = asyncio.ensure_future(gw.fresh_status())
        await asyncio.sleep(0.05)
        gate.set()
        a, b = await asyncio.gather(first, second)
        assert a["n"] == 2 and b["n"] == 3  # the later reader asked again, after the command

    asyncio.run(main())


def test_history_limits_share_one_copy_and_records_are_bounded(store, monkeypatch):
    import brakebench.service.readcache as rc

    cache = ReadCache(store)
    ids = []
    for i in range(5):
        ids.append(store.add(EXPERIMENT_EXAMPLE, f"e{i}")["id"])
        store.mark_running(ids[-1], EXPERIMENT_EXAMPLE)
        store.finish(ids[-1], "completed", None, SUMMARY)

    async def main():
        newest = [e.rec["id"] for e in await cache.history(2)]
        misses = cache.misses
        for limit in (1, 3, 5, 150, 1000):  # an open endpoint: any limits, one copy
            got = [e.rec["id"] for e in await cache.history(limit)]
            assert got == [r["id"] for r in store.history(limit)]
        assert newest == got[:2] and cache.misses == misses
        monkeypatch.setattr(rc, "MAX_RECORDS", 2)
        for eid in ids:
            assert (await cache.record(eid)).rec["id"] == eid
        assert sum(1 for k in cache._entries[1] if isinstance(k, tuple)) == 2

    asyncio.run(main())
