"""Start-up of the command line: ``brakebench --help`` and the command line's parser import none
of the heavy libraries (each command imports what it needs when it runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

HEAVY = ("scipy", "matplotlib", "numba", "pyarrow", "duckdb", "dask", "distributed", "pandas")

_PROBE = """
import json, sys
from brakebench.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
sys.stdout.flush()
print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})), file=sys.stderr)
"""


def _imported(argv: list[str]) -> set[str]:
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    p = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv)], env=env,
                       capture_output=True, text=True, timeout=120)
    return set(json.loads(p.stderr.strip().splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["logs", "query", "--help"], ["run", "--help"],
                                  ["sweep", "--help"], ["report", "--help"]])
def test_help_imports_no_heavy_library(argv):
    heavy = _imported(argv) & set(HEAVY)
    assert not heavy, f"brakebench {' '.join(argv)} imported {sorted(heavy)}"


def test_the_emulator_options_are_still_there_when_asked_for():
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    p = subprocess.run([sys.executable, "-m", "brakebench", "emulator", "--help"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "--plant-engine" in p.stdout and "--lockstep-period-us" in p.stdout
    p = subprocess.run([sys.executable, "-m", "brakebench", "emulator", "--mode", "nope"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--mode" in p.stderr and len(p.stderr.strip().splitlines()) == 1
