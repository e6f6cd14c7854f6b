"""The loop's CPU kept for the loop (brakebench/realtime/cpus.py): which CPUs benches claimed,
where every other brakebench process runs, and the kernel's preemption model read from what the
machine shows."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from brakebench.realtime.cpus import cpus_besides, preemption_model

CLAIM = r"""
import sys
from brakebench.realtime.cpus import claim_rt_cpu
print(claim_rt_cpu(), flush=True)
sys.stdin.readline()  # hold the claim until told
"""

PROBE = r"""
import json, os, threading
from brakebench.realtime.cpus import claimed_cpus, keep_off_rt_cpus
ev = threading.Event()
t = threading.Thread(target=ev.wait)
t.start()  # a thread that exists before the move
own = int(os.environ["OWN"]) if os.environ.get("OWN") else None
info = keep_off_rt_cpus(own, all_threads=os.environ.get("ALL") == "1")
after = {}
def later():  # a thread started after the move inherits it
    after["cpus"] = sorted(os.sched_getaffinity(0))
t2 = threading.Thread(target=later); t2.start(); t2.join()
print(json.dumps({"info": info, "main": sorted(os.sched_getaffinity(0)),
                  "old_thread": sorted(os.sched_getaffinity(t.native_id)),
                  "new_thread": after["cpus"], "claimed": sorted(claimed_cpus())}))
ev.set()
"""


FOLLOW = r"""
import json, os, sys
from brakebench.realtime.cpus import keep_off_rt_cpus
keep_off_rt_cpus(all_threads=True)
print(json.dumps(sorted(os.sched_getaffinity(0))), flush=True)
sys.stdin.readline()  # the claim ends meanwhile
keep_off_rt_cpus(all_threads=True)
print(json.dumps(sorted(os.sched_getaffinity(0))), flush=True)
"""


def _holders(env: dict, n: int) -> tuple[list[subprocess.Popen], list[int]]:
    procs = [subprocess.Popen([sys.executable, "-c", CLAIM], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env) for _ in range(n)]
    return procs, [int(p.stdout.readline()) for p in procs]


def _release(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.communicate("\n", timeout=30)


def _probe(env: dict, **extra: str) -> dict:
    import json

    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         env={**env, **extra}, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.parametrize("allowed, claimed, own, include_own, expect", [
    ({0, 1}, set(), None, False, {0, 1}),        # nothing claimed: everywhere
    ({0, 1}, {1}, None, False, {0}),             # off the loop's CPU
    ({0, 1}, {1}, 1, False, {0}),                # off it even when it is its own bench's
    ({0, 1}, {0, 1}, 0, False, {0}),             # all claimed: its own bench's, not the other's
    ({0, 1}, {0, 1}, None, False, {0, 1}),       # all claimed, no bench of its own: everywhere
    ({0}, {0}, 0, False, {0}),                   # one CPU: it is shared
    ({0, 1, 2, 3}, {3, 2}, None, False, {0, 1}),
    ({0, 1}, {1}, 5, False, {0}),                # an own CPU outside the allowed set: nothing
    ({2}, {2}, 1, False, {2}),
    ({0, 1}, {1}, 1, True, {0, 1}),              # a bench's own threads: its CPU too
    ({0, 1}, {0, 1}, 1, True, {1}),              # ... but never another bench's
    ({0, 1, 2}, {1, 2}, 2, True, {0, 2}),
    ({0, 1}, {0}, None, True, {1}),
])
def test_where_a_process_that_is_not_a_loop_runs(allowed, claimed, own, include_own, expect):
    assert cpus_besides(allowed, claimed, own, include_own) == expect


def test_processes_keep_off_the_cpus_benches_claimed(tmp_path):
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to keep off")
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # a private set of claims
    assert _probe(env)["claimed"] == []  # no bench yet: nowhere to keep off
    procs, got = _holders(env, 1)
    try:
        r = _probe(env)
        rest = sorted(set(cpus) - set(got))
        assert r["claimed"] == got
        assert r["main"] == rest and r["new_thread"] == rest
        assert r["old_thread"] == cpus  # this thread only, unless asked for every one
        r = _probe(env, ALL="1")
        assert r["main"] == r["old_thread"] == r["new_thread"] == rest
        assert r["info"] == {"cpus": rest, "claimed": got}
    finally:
        _release(procs)
    assert _probe(env)["claimed"] == []  # the claim ended with its process


def test_keeping_off_follows_the_claims_as_they_end(tmp_path):
    import json

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to keep off")
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    procs, got = _holders(env, 1)
    p = subprocess.Popen([sys.executable, "-c", FOLLOW], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert json.loads(p.stdout.readline()) == sorted(set(cpus) - set(got))
    finally:
        _release(procs)
    out, _ = p.communicate("\n", timeout=30)
    assert json.loads(out) == cpus  # called again, it is back on every CPU it started with


def test_with_every_cpu_claimed_a_bench_keeps_to_its_own(tmp_path):
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) != 2:
        pytest.skip("the case of a 2-CPU machine with two benches")
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    procs, got = _holders(env, 2)
    try:
        assert sorted(got) == cpus
        r = _probe(env, OWN=str(got[1]), ALL="1")
        assert r["main"] == r["old_thread"] == r["new_thread"] == [got[1]]
        assert _probe(env, ALL="1")["main"] == cpus  # no bench of its own: everywhere
    finally:
        _release(procs)


def test_a_bench_and_its_emulator_keep_off_another_benchs_cpu(tmp_path, monkeypatch):
    from brakebench.runtime.client import BenchClient

    cpus = set(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to keep off")
    claims = tmp_path / "claims"
    claims.mkdir()
    env = {**os.environ, "TMPDIR": str(claims)}
    procs, got = _holders(env, 1)
    before = {int(t): os.sched_getaffinity(int(t)) for t in os.listdir("/proc/self/task")}
    monkeypatch.setenv("TMPDIR", str(claims))  # the bench process sees the claim
    c = None
    try:
        c = BenchClient.spawn(rig="emulator", data_dir=tmp_path / "data", realtime=False)
        st = c.status()
        assert st["realtime"]["cpus"]["claimed"] == got
        assert set(st["realtime"]["cpus"]["cpus"]) == cpus - set(got)
        assert st["realtime"]["kernel_preemption"]["model"] in (
            "none", "voluntary", "full", "lazy", "rt", "unknown")
        for pid in (c.info["pid"], st["rig"]["emulator_pid"]):
            for tid in os.listdir(f"/proc/{pid}/task"):
                assert os.sched_getaffinity(int(tid)) == cpus - set(got), (pid, tid)
    finally:
        if c is not None:
            c.close()
        _release(procs)
        for tid, mask in before.items():  # this test process stays where it was
            try:
                os.sched_setaffinity(tid, mask)
            except OSError:
                pass


# -- the kernel's preemption model

CONFIG_NONE = "CONFIG_PREEMPT_BUILD=y\nCONFIG_PREEMPT_NONE=y\n# CONFIG_PREEMPT is not set\n" \
              "CONFIG_PREEMPT_DYNAMIC=y\n"
CONFIG_FULL = "# CONFIG_PREEMPT_NONE is not set\nCONFIG_PREEMPT=y\n"
DYN = "#1 SMP PREEMPT_DYNAMIC @0"


@pytest.mark.parametrize("kw, model, source", [
    ({"debugfs": "none voluntary (full) lazy\n"}, "full", "/sys/kernel/debug/sched/preempt"),
    ({"debugfs": "(none) voluntary full lazy\n", "config": CONFIG_FULL}, "none",
     "/sys/kernel/debug/sched/preempt"),
    ({"realtime_flag": "1\n", "debugfs": "(none)"}, "rt", "/sys/kernel/realtime"),
    ({"realtime_flag": "0\n", "config": CONFIG_NONE}, "none", "the kernel config's default"),
    ({"cmdline": "quiet preempt=full ro", "config": CONFIG_NONE, "uname_version": DYN},
     "full", "boot option preempt="),
    ({"cmdline": "preempt=voluntary", "config": CONFIG_NONE}, "voluntary",
     "boot option preempt="),  # the config says the kernel is dynamic
    ({"cmdline": "preempt=full", "config": CONFIG_FULL.replace("CONFIG_PREEMPT=y", "")
      + "CONFIG_PREEMPT_VOLUNTARY=y\n", "uname_version": "#1 SMP"}, "voluntary",
     "the kernel config's default"),  # not dynamic: the boot option means nothing
    ({"cmdline": "nopreempt=full", "config": CONFIG_NONE}, "none",
     "the kernel config's default"),
    ({"cmdline": "quiet", "config": CONFIG_NONE, "uname_version": DYN}, "none",
     "the kernel config's default"),
    ({"config": CONFIG_FULL}, "full", "the kernel config's default"),
    ({"config": "CONFIG_PREEMPT_RT=y\nCONFIG_PREEMPT=y\n"}, "rt",
     "the kernel config's default"),
    ({"uname_version": "#1 SMP PREEMPT_RT Fri"}, "rt", "uname -v"),
    ({"uname_version": "#1 SMP PREEMPT Fri"}, "full", "uname -v"),
    ({"uname_version": DYN}, "unknown", None),  # dynamic, no config: its default is unknown
    ({}, "unknown", None),
    ({"debugfs": "garbage"}, "unknown", None),
])
def test_preemption_model_from_what_the_machine_shows(kw, model, source):
    assert preemption_model(**kw) == {"model": model, "source": source}


def test_this_machines_preemption_model_says_what_it_means():
    from brakebench.realtime.cpus import kernel_preemption

    info = kernel_preemption()
    assert info["model"] in ("none", "voluntary", "full", "lazy", "rt", "unknown")
    assert ("note" in info) == (info["model"] in ("none", "voluntary"))


def test_steal_of_one_cpu():
    from brakebench.realtime.accounting import cpu_steal_s

    cpu = min(os.sched_getaffinity(0))
    s = cpu_steal_s(cpu)
    if not os.path.exists("/proc/stat"):
        assert s is None
        return
    # one CPU's steal is part of the whole machine's (read after it: the counters only grow)
    assert s is not None and 0.0 <= s <= cpu_steal_s(None)
    assert cpu_steal_s(100_000) is None  # no such CPU


WIDEN = r"""
import os, sys
from brakebench.realtime.cpus import claim_rt_cpu, home_cpus, set_home_cpus
lo = min(os.sched_getaffinity(0))
os.sched_setaffinity(0, {lo})  # started by a process that kept off the others
cpus = [int(c) for c in sys.argv[1].split(",")]
set_home_cpus(cpus)  # the starter's CPUs, as a bench is told them
print(claim_rt_cpu(), sorted(home_cpus()), flush=True)
"""


def test_a_bench_started_by_a_process_that_kept_off_may_claim_every_cpu(tmp_path):
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to keep off")
    out = subprocess.run([sys.executable, "-c", WIDEN, ",".join(map(str, cpus))],
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "TMPDIR": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    claimed, home = out.stdout.split(" ", 1)
    assert int(claimed) == cpus[-1] and home.strip() == str(cpus)
