"""The bench's emulator child lives in its own session: a signal to the process group of
`brakebench serve` (a terminal's Ctrl-C, `kill -- -PGID`) reaches the service and the bench,
and the bench stops its emulator itself, so the supervisor never takes the shutdown for a
crash ("emulator process exited ...; restarting")."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx


def _children(pid: int) -> list[int]:
    kids = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat", "rb") as f:
                    if int(f.read().rsplit(b")", 1)[1].split()[1]) == pid:
                        kids.append(int(p))
            except OSError:
                continue
    return kids


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except OSError:
        return False


def test_a_signal_to_serves_group_stops_the_emulator_without_a_restart(tmp_path: Path) -> None:
    err = open(tmp_path / "serve.err", "w+")  # noqa: SIM115 - closed below
    p = subprocess.Popen([sys.executable, "-m", "brakebench", "serve", "--port", "0",
                          "--data-dir", str(tmp_path / "data")],
                         stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True)
    try:
        m = re.search(r"(http://[^/]+)/ui/#token=(\S+)", p.stdout.readline())
        assert m, "serve did not print its URL"
        c = httpx.Client(base_url=m.group(1), timeout=30,
                         headers={"Authorization": f"Bearer {m.group(2)}"})
        t_end = time.monotonic() + 120
        while not c.get("/api/bench").json()["rig"]["link_ok"]:
            assert time.monotonic() < t_end, "the bench did not come up"
            time.sleep(0.2)
        benches = [k for k in _children(p.pid) if _children(k)]
        assert len(benches) == 1
        (emulator,) = _children(benches[0])
        assert os.getsid(emulator) == emulator != os.getsid(p.pid)  # a session of its own
        c.close()
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(60)
        t_end = time.monotonic() + 30
        while _alive(emulator):
            assert time.monotonic() < t_end, "the emulator outlived the bench"
            time.sleep(0.1)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(30)
        p.stdout.close()
        err.seek(0)
        text = err.read()
        err.close()
    assert "restarting" not in text, text
