"""The bench process's entry point: ``python -m brakebench.runtime.benchproc``, as
:meth:`brakebench.runtime.client.BenchClient.spawn` starts it.

The process itself is :mod:`brakebench.runtime.bench`: its configuration (``config``), the
requests it answers (``requests``, ``api``), its channels (``ipc``), the bench with its rig
and loop (``bench``), the emulator child and its supervision (``supervision``), the numerics
of a run (``numerics``) and its start (``main``).
"""

from __future__ import annotations

from .bench.main import main

if __name__ == "__main__":
    main()
