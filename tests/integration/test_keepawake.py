"""keep_awake: one SCHED_IDLE busy loop per CPU for the bench's lifetime, gone with it."""

from __future__ import annotations

import os
import time

import pytest
from brakebench.runtime.client import BenchClient


def _policy(pid: int) -> int | None:
    try:
        return os.sched_getscheduler(pid)
    except (ProcessLookupError, PermissionError):
        return None


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"  # a zombie until its parent reaps it
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="needs Linux scheduling policies")
def test_keep_awake_spins_at_sched_idle_per_cpu_and_ends_with_the_bench(tmp_path):
    # realtime=False: the suite runs beside other work and takes no real-time priority
    c = BenchClient.spawn(rig="emulator", data_dir=tmp_path, keep_awake=True, realtime=False)
    try:
        info = c.status()["realtime"]["keep_awake"]
        assert info["cpus"] == sorted(os.sched_getaffinity(0))
        assert info["alive"] == len(info["cpus"]) == len(info["pids"])
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and any(_policy(p) != os.SCHED_IDLE
                                               for p in info["pids"]):
            time.sleep(0.05)  # each child switches itself to SCHED_IDLE as it starts
        assert all(_policy(p) == os.SCHED_IDLE for p in info["pids"])
        assert all(os.sched_getaffinity(p) == {cpu} for p, cpu in zip(info["pids"],
                                                                       info["cpus"],
                                                                       strict=True))
    finally:
        c.close()
    assert all(_gone(p) for p in info["pids"])


def test_keep_awake_is_off_by_default(tmp_path):
    c = BenchClient.spawn(rig="emulator", data_dir=tmp_path, realtime=False)
    try:
        assert c.status()["realtime"]["keep_awake"] is None
    finally:
        c.close()
