"""``brakebench serve`` as a subprocess for the HTTP tests: the
real command on a free port with a temporary data directory, its printed lines kept."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

TOKEN = "serve-test-token-0123456789"


class ServeProcess:
    """``serve --rig fake``; ``env_token``: the token comes from ``BRAKEBENCH_TOKEN``."""

    def __init__(self, data: Path, env_token: bool = True, rig: str = "fake"):
        env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1", "BRAKEBENCH_SERVICE_NICE": "0"}
        env.pop("BRAKEBENCH_TOKEN", None)
        if env_token:
            env["BRAKEBENCH_TOKEN"] = TOKEN
        self.err_path = data.parent / f"{data.name}.serve.err"
        self._err = open(self.err_path, "w+")  # noqa: SIM115 - closed in stop()
        self.p = subprocess.Popen(
            [sys.executable, "-m", "brakebench", "serve", "--port", "0", "--data-dir", str(data),
             "--rig", rig, "--emulator-mode", "lockstep"],
            stdout=subprocess.PIPE, stderr=self._err, text=True, start_new_session=True,
            env=env)
        self.data_dir = data
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        t_end = time.monotonic() + 180
        while not any("Ctrl-C" in ln for ln in self.lines):
            if self.p.poll() is not None or time.monotonic() > t_end:
                self.stop()
                raise AssertionError(f"serve did not start: {self.lines}; {self.stderr()}")
            time.sleep(0.05)
        m = next(re.search(r"(http://[^/]+)/ui/#token=(\S+)", ln) for ln in self.lines
                 if "/ui/#token=" in ln)
        self.base, self.token = m.group(1), m.group(2)
        self.host = self.base.split("//", 1)[1]
        self.auth = {"Authorization": f"Bearer {self.token}"}
        self.c = httpx.Client(base_url=self.base, headers=self.auth, timeout=60)
        lease = self.c.post("/api/control", json={"client": "t", "force": True})
        lease.raise_for_status()
        self.c.headers["X-Bench-Lease"] = lease.json()["lease"]

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text()[-2000:]

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)  # Ctrl-C: the lifespan closes the bench
            try:
                self.p.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)  # its own session: it and its children
                self.p.wait()
        if hasattr(self, "c"):
            self.c.close()
        self._reader.join(10)
        if self.p.stdout is not None:
            self.p.stdout.close()
        self._err.close()
