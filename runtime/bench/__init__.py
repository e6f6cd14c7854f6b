"""The bench process (``python -m brakebench.runtime.benchproc``): device, control-loop thread,
command channel, telemetry, log writer; and, for ``rig="emulator"``, the emulator process.

* :mod:`.config` — :class:`~.config.BenchConfig`, what it is started with (and
  :class:`~.config.TestHooks`, for tests);
* :mod:`.requests` — what a client asks of it, one type per request; :mod:`.api` — the
  handler of each, by type;
* :mod:`.ipc` — the authenticated channels (the owner's and its read channel);
  :mod:`.stdout` — what it prints before its address line;
* :mod:`.bench` — the rig, the loop and the log writer; :mod:`.supervision` — the emulator
  child and its restart; :mod:`.numerics` — what the plant resolves to and what a run records;
* :mod:`.main` — the process's start and end.

Its real-time policy is :mod:`brakebench.realtime`'s.
"""
