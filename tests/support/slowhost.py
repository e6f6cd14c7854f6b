"""A slow, loaded host for the bench process, in tests that start it through code that calls
:meth:`BenchClient.spawn` itself (``brakebench run``, the service): its
:class:`~brakebench.runtime.bench.config.TestHooks`."""

from __future__ import annotations

from brakebench.runtime.bench.config import TestHooks
from brakebench.runtime.client import BenchClient


def slow_bench(monkeypatch, **hooks: float) -> None:
    """Every bench this test starts (in this process) starts with ``TestHooks(**hooks)``."""
    test_hooks = TestHooks(**hooks)
    spawn = BenchClient.spawn.__func__

    def spawn_slowly(cls, **kw):
        kw.setdefault("test_hooks", test_hooks)
        return spawn(cls, **kw)

    monkeypatch.setattr(BenchClient, "spawn", classmethod(spawn_slowly))
