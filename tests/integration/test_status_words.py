"""One status vocabulary: a run cancelled while it runs is ``stopped`` (reason ``stopped by
request``) in the history, in its ``summary.json`` and in ``brakebench logs query``; a queued
run cancelled before it ran is ``cancelled`` and has no log. Through the real
``brakebench serve`` on the emulator (lockstep), real Modbus over loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from support.serve_process import ServeProcess

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _wait(pred, timeout_s: float = 120.0, what: str = "condition"):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _logs_query(data: Path, sql: str) -> list[dict]:
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    p = subprocess.run([sys.executable, "-m", "brakebench", "logs", "query", sql,
                        "--data-dir", str(data), "--json"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_a_run_cancelled_while_running_is_stopped_in_history_summary_and_logs(tmp_path):
    doc = json.loads(EXAMPLE.read_text())
    doc["duration_s"] = 600.0  # still running when it is cancelled
    s = ServeProcess(tmp_path / "data", rig="emulator")
    try:
        c = s.c
        eid = c.post("/api/experiments", json={**doc, "name": "cancel-me"}).json()["id"]
        never = c.post("/api/experiments", json={**doc, "name": "never-ran"}).json()["id"]
        assert c.post(f"/api/experiments/{eid}/run").is_success
        _wait(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "running",
              what="running")
        _wait(lambda: (c.get(f"/api/experiments/{eid}").json().get("progress") or 0) > 0,
              what="progress")
        r = c.post(f"/api/experiments/{eid}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "stopping", r.text
        rec = _wait(lambda: (x := c.get(f"/api/experiments/{eid}").json())["status"]
                    != "running" and x, what="the end")
        assert c.post(f"/api/experiments/{never}/cancel").json()["status"] == "cancelled"
        hist = {e["id"]: e for e in c.get("/api/experiments?limit=10").json()}
    finally:
        s.stop()
    assert hist[eid]["status"] == rec["status"] == "stopped"
    assert hist[never]["status"] == "cancelled"
    logs = sorted((tmp_path / "data" / "logs").iterdir())
    assert len(logs) == 1  # the queued one never ran: no log
    summary = json.loads((logs[0] / "summary.json").read_text())
    assert summary["status"] == "stopped"
    assert hist[eid]["reason"] == summary["reason"] == "stopped by request"
    rows = _logs_query(tmp_path / "data", "SELECT experiment_id, status, reason FROM experiments")
    assert [(r["status"], r["reason"]) for r in rows] == [("stopped", "stopped by request")]
