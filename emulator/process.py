"""The emulator in a child process (``python -m brakebench.emulator``), for tests and tools."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from typing import Any

from brakebench.device import registers as R

from .injection import injection_values
from .profilerig import parse_device_line
from .sharing import key_words

#: the environment variable that carries the master key to an emulator process (and to a
#: bench whose rig is ``modbus://``): not the command line, which every local user can read
KEY_ENV = "BRAKEBENCH_RIG_KEY"


def _cli_args(kw: dict[str, Any]) -> list[str]:
    args: list[str] = []
    for key, val in kw.items():
        if val is None:
            continue
        if key == "lockstep_watchdog":
            if val:
                args.append("--lockstep-watchdog")
            continue
        if key == "single_master":
            if not val:
                args.append("--allow-multiple-masters")
            continue
        if key in ("test_unit", "free_ports"):
            if val:
                args.append(f"--{key.replace('_', '-')}")
            continue
        if key == "master_key":
            raise ValueError("master_key: goes in the environment (BRAKEBENCH_RIG_KEY)")
        if key == "script" and isinstance(val, dict):
            raise ValueError("script: pass a file path to spawn_emulator_process")
        if key == "fidelity" and not isinstance(val, str):
            raise ValueError("fidelity: pass a level name to spawn_emulator_process")
        args += [f"--{key.replace('_', '-')}", str(val)]
    return args


class EmulatorProcess:
    """An emulator in a child process (``python -m brakebench.emulator``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, master_key: str | None = None,
                 **kw):
        cmd = [sys.executable, "-m", "brakebench.emulator", "--host", host, "--port", str(port),
               *_cli_args(kw)]
        env = dict(os.environ)  # with it, a BRAKEBENCH_RIG_KEY the devices here also take
        if master_key is not None:
            key_words(master_key)  # validates
            env[KEY_ENV] = master_key
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
        line = self.proc.stdout.readline()
        #: with ``profile``: {device name: (host, port)} from the lines before "listening on"
        self.devices: dict[str, tuple[str, int]] = {}
        if kw.get("profile"):
            while (dev := parse_device_line(line)) is not None:
                self.devices[dev[0]] = (dev[2], dev[3])
                line = self.proc.stdout.readline()
        if "listening on" not in line:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            self.stop()
            raise RuntimeError(f"emulator process did not start: {line.strip()} {err.strip()}")
        addr = line.split("listening on", 1)[1].split()[0]
        self.host, port_s = addr.rsplit(":", 1)
        self.port = int(port_s)
        self.pid = self.proc.pid

    def inject(self, **faults) -> None:
        """Fault injection through the test unit's registers (a plain pymodbus client)."""
        from pymodbus.client import ModbusTcpClient

        words = R.DEFAULT_MAP.encode(injection_values(faults))
        client = ModbusTcpClient(self.host, port=self.port, timeout=2, retries=0)
        try:
            client.connect()
            for (unit, addr), w in sorted(words.items()):
                rr = client.write_register(addr, w, device_id=unit)
                if rr.isError():
                    raise RuntimeError(f"inject: unit {unit} address {addr}: {rr}")
        finally:
            client.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_emulator_process(host: str = "127.0.0.1", port: int = 0, **kw) -> EmulatorProcess:
    return EmulatorProcess(host, port, **kw)

