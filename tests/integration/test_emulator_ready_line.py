"""``--ready-json``: the emulator's first stdout line is its ready line, not the banner."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from brakebench.device import registers as R
from brakebench.emulator.ready import EmulatorReady
from pymodbus.client import ModbusTcpClient

ROOT = Path(__file__).resolve().parents[2]


def test_the_emulator_says_where_it_listens_and_what_it_runs_in_one_json_line():
    proc = subprocess.Popen(
        [sys.executable, "-m", "brakebench", "emulator", "--port", "0", "--mode", "lockstep",
         "--plant-engine", "python", "--ready-json"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        ready = EmulatorReady.from_line(proc.stdout.readline())
        assert (ready.host, ready.mode, ready.plant_engine) == ("127.0.0.1", "lockstep", "python")
        assert ready.profile is None and ready.devices == {}
        c = ModbusTcpClient(ready.host, port=ready.port, timeout=5, retries=0)
        assert c.connect()
        try:
            s = R.DEFAULT_MAP["map_version"]
            rr = c.read_holding_registers(s.address, count=s.words, device_id=s.unit_id)
            assert not rr.isError(), rr
            assert R.decode_value(s, rr.registers) == R.MAP_VERSION
        finally:
            c.close()
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()
