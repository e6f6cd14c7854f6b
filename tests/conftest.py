"""Suite-wide test settings."""

import os
from pathlib import Path

from hypothesis import HealthCheck, settings

from brakebench.realtime.cpus import keep_off_rt_cpus

# The suite runs beside other work, a measured bench included: its benches take no real-time
# priority (brakebench/realtime/process.py, NO_REALTIME_ENV). Timing belongs in bench/.
os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
# ... and keeps off the CPU such a bench's loop runs on, with every process it starts
keep_off_rt_cpus(all_threads=True)

# No timing asserts on these shared machines: hypothesis' per-example deadline is one.
settings.register_profile(
    "brakebench", deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("brakebench")


#: A test's marker is its folder's: ``tests/unit`` (math, codecs, parsers, in-memory loops: no
#: process, socket or browser; ``make test-fast``), ``tests/integration`` (processes, servers,
#: sockets), ``tests/browser`` (a real browser). Shared helpers live in ``tests/support``.
FOLDER_MARKS = ("unit", "integration", "browser")
TESTS = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = item.path.resolve()
        folder = path.relative_to(TESTS).parts[0] if path.is_relative_to(TESTS) else None
        if folder in FOLDER_MARKS:
            item.add_marker(folder)
