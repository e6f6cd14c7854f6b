"""The service against the real bench process (``brakebench.runtime.client.BenchClient``): a queued
batch of three experiments runs to completion and the logs open in pandas; e-stop; telemetry.

Runs with the bench process's stand-in rig (``rig="fake"``: the real loop, log writer and
channel, a motionless device) and, for the batch, with the emulator in lockstep.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pandas as pd
import pytest
from support.service import TOKEN, controller, running_service, wait_for

WALL = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e4}
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


@pytest.fixture(params=["fake"])
def real(request, tmp_path):
    """The service on the real bench process; ``rig`` fake (default) or emulator (lockstep)."""
    from brakebench.service.app import spawn_bench

    with running_service(tmp_path, spawn_bench, cfg_kw={"rig": request.param,
                                                        "emulator_mode": "lockstep"}) as (b, a):
        yield b, a


@pytest.mark.parametrize("real", ["fake", "emulator"], indirect=True)
def test_batch_of_three_runs_to_completion_and_logs_open_in_pandas(real, tmp_path):
    base, app = real
    c = controller(base)
    assert c.post("/api/walls", json=WALL).status_code == 201
    st = c.get("/api/bench").json()
    assert st["walls"][0]["normal"] == [-1.0, 0.0]  # the bench got the scene
    ids = [c.post("/api/experiments", json={"name": f"b{i}", "duration_s": 0.3 + 0.1 * i,
                                            "controller": ctrl}).json()["id"]
           for i, ctrl in enumerate(("coercive", "approximation", "passive"))]
    assert c.post("/api/queue/start").status_code == 200
    wait_for(lambda: all(c.get(f"/api/experiments/{i}").json()["status"] not in
                         ("queued", "running") for i in ids), timeout_s=60)
    for i, eid in enumerate(ids):
        rec = c.get(f"/api/experiments/{eid}").json()
        assert rec["status"] == "completed", rec
        s = rec["summary"]
        for key in ("max_gamma_deg", "stuck_s", "max_penetration_m", "achieved_rate_hz",
                    "overruns", "started_at", "ended_at"):
            assert key in s
        r = c.get(f"/api/experiments/{eid}/log.parquet")
        assert r.status_code == 200 and r.headers["x-brakebench-complete"] == "true"
        (tmp_path / "x.parquet").write_bytes(r.content)
        df = pd.read_parquet(tmp_path / "x.parquet")
        import pyarrow.parquet as pq
        md = json.loads(pq.read_schema(tmp_path / "x.parquet").metadata[b"brakebench"])
        assert md["document"]["name"] == f"b{i}" and md["software_version"]
        # every control cycle of the run is in the log (1 kHz), plus the few of its ending
        n = 1000 * (0.3 + 0.1 * i)
        assert n - 5 <= len(df) <= n + 50, len(df)
        assert {"t_s", "x_m", "fhx_n", "fdx_n", "gamma_rad"} <= set(df.columns)
        r = c.get(f"/api/experiments/{eid}/log.csv")
        (tmp_path / "x.csv").write_bytes(r.content)
        assert len(pd.read_csv(tmp_path / "x.csv")) == len(df)
        meta = c.get(f"/api/experiments/{eid}/log.meta.json").json()
        assert meta["complete"] is True and meta["document"]["name"] == f"b{i}"
    assert c.get("/api/queue").json()["items"] == []


def test_estop_and_bad_input_against_the_real_bench(real):
    base, app = real
    c = controller(base)
    assert c.post("/api/bench/arm").json()["state"] == "armed"
    eid = c.post("/api/experiments", json={"name": "long", "duration_s": 30}).json()["id"]
    c.post(f"/api/experiments/{eid}/run")
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "running")
    r = httpx.post(base + "/api/bench/estop", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200
    rec = wait_for(lambda: (x := c.get(f"/api/experiments/{eid}").json())["status"]
                   != "running" and x, timeout_s=30)
    assert rec["status"] == "faulted", rec
    assert c.get("/api/bench").json()["state"] == "faulted"
    assert c.post("/api/bench/arm").status_code == 409  # refused while faulted
    assert c.post("/api/bench/reset-fault").json()["state"] == "idle"
    # a document this bench cannot run is refused when queued, naming the field
    doc = json.loads(EXAMPLE.read_text()) if EXAMPLE.exists() else {"name": "x"}
    r = c.post("/api/experiments", json={**doc, "control_rate_hz": 500})
    assert r.status_code == 422 and r.json()["field"] == "control_rate_hz", r.text
    # the bench's own refusal at start reaches the history with its reason
    bad = c.post("/api/experiments", json=doc).json()["id"]
    (app.state.config.data_dir / "logs" / bad).mkdir(parents=True)  # "already has a log"
    c.post(f"/api/experiments/{bad}/run")
    rec = wait_for(lambda: (x := c.get(f"/api/experiments/{bad}").json())["status"]
                   not in ("queued", "running") and x)
    assert rec["status"] == "faulted" and "already has a log" in rec["reason"], rec


def test_telemetry_from_the_real_bench(real):
    base, app = real
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = wait_for(lambda: (x := httpx.get(base + "/api/telemetry/recent?n=50",
                                         headers=auth).json())["frames"] and x)
    f = r["frames"][-1]
    keys = {"seq", "t_s", "p_m", "theta_rad", "F_h", "F_d", "F_disp", "gamma_deg", "state"}
    assert keys <= set(f)
    seqs = [x["seq"] for x in r["frames"]]
    assert seqs == sorted(seqs)
