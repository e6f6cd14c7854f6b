"""Suite-wide test settings."""

import os

from brakebench.runtime.rtcpu import keep_off_rt_cpus
from hypothesis import HealthCheck, settings

# The suite runs beside other work, a measured bench included: its benches take no real-time
# priority (runtime/benchproc.py, NO_REALTIME_ENV). Timing belongs in bench/.
os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
# ... and keeps off the CPU such a bench's loop runs on, with every process it starts
keep_off_rt_cpus(all_threads=True)

# No timing asserts on these shared machines: hypothesis' per-example deadline is one.
settings.register_profile(
    "brakebench", deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("brakebench")


#: Modules of pure unit tests: math, codecs, parsers, in-memory loops. ``make test-fast``
#: runs these (``-m "unit and not slow"``); everything else starts processes, servers or
#: browsers and runs in ``make test`` only. A module joins this set once none of its tests
#: spawns a process or binds a socket.
UNIT_MODULES = frozenset({
    "test_controller_settings", "test_controllers", "test_design", "test_device_jitcodec",
    "test_device_layers", "test_edges", "test_emulator_hand", "test_emulator_plant_engines",
    "test_emulator_lane", "test_emulator_plant", "test_eventlog", "test_fme", "test_fme_core",
    "test_gp_weights", "test_guide", "test_jit", "test_kinematics", "test_log_dictionary", "test_loop",
    "test_optimize", "test_profile_layout", "test_registers", "test_registers_codec",
    "test_runtime_logwriter", "test_service_readcache", "test_shapes", "test_smooth_pathfollow",
    "test_smooth_pathfollow_shapes", "test_telemetry_codec", "test_telemetry_pose",
    "test_workspace",
})


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in UNIT_MODULES:
            item.add_marker(pytest.mark.unit)
