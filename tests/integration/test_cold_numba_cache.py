"""A first start on a cold numba cache waits for the compile and says so;
``--start-timeout-s`` reaches the start's wait for the link and fresh samples.

Each cold-cache test points ``NUMBA_CACHE_DIR`` at an empty directory of its own: numba then
reads and writes its cache there only (its user-provided locator comes before the
``__pycache__`` one), so the tree's cache, which ``make install`` filled and the other tests
load, is neither read nor touched. The ``brakebench`` command runs in a child process, as a
user runs it, with its bench and emulator processes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from support.slowhost import slow_bench

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _cli(tmp_path: Path, *argv: str, env: dict | None = None,
         timeout_s: float = 900) -> subprocess.CompletedProcess:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.5  # a short follow keeps the test shorter
    exp = tmp_path / "exp.json"
    exp.write_text(json.dumps(doc))
    return subprocess.run([sys.executable, "-m", "brakebench", "run", str(exp), "--data-dir",
                           str(tmp_path / "data"), "--summary-json", *argv],
                          env={**os.environ, "BRAKEBENCH_NO_REALTIME": "1", **(env or {})},
                          capture_output=True, text=True, timeout=timeout_s)


def _cold(tmp_path: Path) -> dict:
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    return {"NUMBA_CACHE_DIR": str(cache)}


def test_default_run_on_a_cold_cache_compiles_says_so_and_completes(tmp_path):
    pytest.importorskip("numba")
    env = _cold(tmp_path)
    p = _cli(tmp_path, env=env)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["status"] == "completed"
    # lockstep: the Python plant and cycle; the bench's device codec is compiled
    assert "brakebench bench: compiling the device codec with numba, once" in p.stderr, p.stderr
    assert "brakebench bench: compiled the device codec in " in p.stderr, p.stderr
    # the compile went to the test's cache (the tree's, warm, would have been loaded silently)
    assert any(Path(env["NUMBA_CACHE_DIR"]).rglob("*.nbi"))
    # the second start loads what the first compiled, silently
    p = _cli(tmp_path, env=env)
    assert p.returncode == 0, p.stderr
    assert "compiling" not in p.stderr, p.stderr


def test_realtime_start_on_a_cold_cache_does_not_count_the_compile(tmp_path):
    # the emulator's plant step and reply, the device codec and the control cycle compile
    # (about 15 s on the project's idle 2-vCPU host): more than the start timeout, which
    # runs only outside the compiles. Only the start matters: a realtime run on a loaded test
    # host may fault on timing, and still reports its summary.
    pytest.importorskip("numba")
    p = _cli(tmp_path, "--realtime", "--start-timeout-s", "10", env=_cold(tmp_path))
    assert "timed out" not in p.stderr, p.stderr
    assert json.loads(p.stdout)["numerics"]["plant_engine"] == "compiled", p.stderr
    for who, what in (("emulator", "the plant step"), ("emulator", "the reply"),
                      ("bench", "the device codec"), ("bench", "the control cycle")):
        assert f"brakebench {who}: compiling {what} with numba" in p.stderr, p.stderr
        assert f"brakebench {who}: compiled {what} in " in p.stderr, p.stderr


def test_start_timeout_reaches_the_wait_for_the_first_link(tmp_path, capsys, monkeypatch):
    # the loop's first connect takes 12 s (a stand-in for a slow host): longer than the 10 s
    # the start once waited for the link and fresh samples whatever --start-timeout-s said
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.5
    exp = tmp_path / "exp.json"
    exp.write_text(json.dumps(doc))
    slow_bench(monkeypatch, link_delay_s=12)
    rc = main(["run", str(exp), "--data-dir", str(tmp_path / "data"), "--summary-json",
               "--start-timeout-s", "60"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert json.loads(cap.out)["status"] == "completed"
