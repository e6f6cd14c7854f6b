"""API tests: httpx against the real app served by uvicorn, with the test fake of the bench
client (the real bench process is exercised in test_service_real.py)."""

from __future__ import annotations

import asyncio
import json
import os
import stat

import httpx
import pandas as pd
import pytest
import websockets
from support.fakebench import FakeBench
from support.service import TOKEN, controller, running_service, wait_for

WALL = {"point_m": [0.3, 0.0], "normal": [-2.0, 0.0], "stiffness_n_per_m": 1e4}


@pytest.fixture
def svc(tmp_path):
    benches = []

    def factory(cfg):
        b = FakeBench(cfg.data_dir, speed=4.0)
        benches.append(b)
        return b

    with running_service(tmp_path, factory) as (base, app):
        yield base, app, benches[0]
    assert benches[0].closed  # lifespan closed the client: brakes released, children gone


def test_status_is_open_and_token_guards_changes(svc):
    base, app, bench = svc
    r = httpx.get(base + "/api/bench")
    assert r.status_code == 200 and r.json()["state"] == "idle"
    for headers in ({}, {"Authorization": "Bearer wrong-token-xyz"}, {"X-Bench-Token": ""}):
        r = httpx.post(base + "/api/bench/arm", headers=headers)
        assert r.status_code == 401, r.text
        r = httpx.post(base + "/api/walls", json=WALL, headers=headers)
        assert r.status_code == 401
        r = httpx.post(base + "/api/bench/estop", headers=headers)
        assert r.status_code == 401
    assert bench.state == "idle" and "estop" not in bench.calls
    assert httpx.get(base + "/api/walls").json() == []


def test_one_controller_at_a_time(svc):
    base, app, bench = svc
    h = {"Authorization": f"Bearer {TOKEN}"}
    # with the token but without the lock: watch only
    assert httpx.post(base + "/api/bench/arm", headers=h).status_code == 423
    a = httpx.post(base + "/api/control", json={"client": "alice"}, headers=h).json()
    r = httpx.post(base + "/api/control", json={"client": "bob"}, headers=h)
    assert r.status_code == 423 and "alice" in r.json()["detail"]
    assert httpx.get(base + "/api/control").json()["client"] == "alice"
    bob_try = httpx.post(base + "/api/bench/arm", headers={**h, "X-Bench-Lease": "nope"})
    assert bob_try.status_code == 423 and bench.state == "idle"
    r = httpx.post(base + "/api/bench/arm", headers={**h, "X-Bench-Lease": a["lease"]})
    assert r.status_code == 200 and r.json()["state"] == "armed"
    # bob takes over explicitly; alice's lease is dead
    b = httpx.post(base + "/api/control", json={"client": "bob", "force": True}, headers=h).json()
    assert httpx.post(base + "/api/bench/disarm",
                      headers={**h, "X-Bench-Lease": a["lease"]}).status_code == 423
    assert httpx.post(base + "/api/bench/disarm",
                      headers={**h, "X-Bench-Lease": b["lease"]}).status_code == 200
    # the e-stop needs the token only
    assert httpx.post(base + "/api/bench/estop", headers=h).json()["state"] == "faulted"
    httpx.delete(base + "/api/control", headers={**h, "X-Bench-Lease": b["lease"]})
    assert httpx.get(base + "/api/control").json()["held"] is False


def test_arm_disarm_reset_and_refusal(svc):
    base, app, bench = svc
    c = controller(base)
    assert c.post("/api/bench/arm").json()["state"] == "armed"
    assert c.post("/api/bench/estop").json()["state"] == "faulted"
    r = c.post("/api/bench/arm")
    assert r.status_code == 409 and "faulted" in r.json()["detail"]
    assert c.post("/api/bench/reset-fault").json()["state"] == "idle"
    assert c.get("/api/bench/loop").json()["achieved_hz"] == 1000.0
    assert c.get("/api/bench/rig").json()["connected"] is True


def test_walls_crud_and_validation(svc):
    base, app, bench = svc
    c = controller(base)
    r = c.post("/api/walls", json=WALL)
    assert r.status_code == 201
    w = r.json()
    assert w["normal"] == [-1.0, 0.0]  # normalised
    assert bench.walls == [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0],
                            "stiffness_n_per_m": 1e4, "damping_ns_per_m": 0.0}]
    r = c.patch(f"/api/walls/{w['id']}", json={"point_m": [0.32, 0.01], "stiffness_n_per_m": 5e3})
    assert r.status_code == 200 and r.json()["point_m"] == [0.32, 0.01]
    assert bench.walls[0]["stiffness_n_per_m"] == 5e3
    bad = [
        ({**WALL, "normal": [0.0, 0.0]}, "normal"),
        ({**WALL, "point_m": [5.0, 0.0]}, "point_m"),
        ({**WALL, "point_m": [0.0, 0.0]}, "point_m"),  # the base: not reachable
        ({**WALL, "stiffness_n_per_m": -1}, "stiffness_n_per_m"),
        ({**WALL, "stiffness_n_per_m": 2e8}, "stiffness_n_per_m"),
        ({**WALL, "colour": "red"}, "colour"),
        ({"point_m": [0.3]}, "point_m"),
    ]
    for doc, field in bad:
        r = c.post("/api/walls", json=doc)
        assert r.status_code == 422, (doc, r.text)
        assert field in json.dumps(r.json()), (field, r.text)
    r = c.post("/api/walls", content=b'{"point_m": [NaN, 0], "normal": [1, 0], '
               b'"stiffness_n_per_m": 1}', headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = c.patch(f"/api/walls/{w['id']}", json={"normal": [0, 0]})
    assert r.status_code == 422 and bench.walls[0]["normal"] == [-1.0, 0.0]  # nothing changed
    assert c.patch("/api/walls/nope", json={}).status_code == 404
    assert c.delete(f"/api/walls/{w['id']}").status_code == 204
    assert bench.walls == [] and c.get("/api/walls").json() == []


def test_profile_stiffness_limit(tmp_path):
    prof = tmp_path / "profile.json"
    prof.write_text(json.dumps({"wall_stiffness_max_n_per_m": 1000.0}))
    from brakebench.service.app import scene_limits
    from brakebench.service.config import ServiceConfig
    from brakebench.service.validation import check_wall
    lim = scene_limits(ServiceConfig(data_dir=tmp_path, profile=str(prof)))
    assert lim.wall_stiffness_max_n_per_m == 1000.0
    check_wall({**WALL, "stiffness_n_per_m": 1000.0}, lim)  # at the limit: fine
    with pytest.raises(ValueError, match=r"stiffness_n_per_m: must be in \(0, 1000\] N/m "
                                         r"\(wall_stiffness_max_n_per_m of profile"):
        check_wall({**WALL, "stiffness_n_per_m": 1000.001}, lim)
    # the key the service once read, and the bench refused: refused here too, at start
    prof.write_text(json.dumps({"limits": {"wall_stiffness_max_n_per_m": 1000.0}}))
    with pytest.raises(ValueError, match="limits: unknown field"):
        scene_limits(ServiceConfig(data_dir=tmp_path, profile=str(prof)))


DOC = {"name": "short", "controller": "coercive", "duration_s": 0.4}


def test_bad_experiment_documents_are_422_with_the_field(svc):
    base, app, bench = svc
    c = controller(base)
    bad = [
        ({**DOC, "duration_s": -1}, "duration_s"),
        ({**DOC, "controller": "magic"}, "controller"),
        ({**DOC, "control_rate_hz": 1e9}, "control_rate_hz"),
        ({**DOC, "walls": [{**WALL, "stiffness_n_per_m": 5e8}]}, "walls[0].stiffness_n_per_m"),
        ({**DOC, "walls": [{**WALL, "point_m": [0.9, 0.0]}]}, "walls[0].point_m"),
        ({**DOC, "design": "/etc/passwd"}, "design"),
        ({**DOC, "hand": {"start_m": [0.3, "x"]}}, "hand.start_m"),
        ({**DOC, "bogus": 1}, "bogus"),
    ]
    for doc, field in bad:
        r = c.post("/api/experiments", json=doc)
        assert r.status_code == 422, (doc, r.text)
        assert r.json()["field"] == field, r.text
    assert c.post("/api/experiments", json=[1, 2]).status_code == 422
    assert c.post("/api/experiments", content=b"{not json",
                  headers={"content-type": "application/json"}).status_code == 422
    assert c.get("/api/queue").json()["items"] == []
    assert c.post("/api/experiments/validate", json=DOC).json() == {"ok": True}


def test_queue_reorder_cancel_remove_and_batch(svc, tmp_path):
    base, app, bench = svc
    c = controller(base)
    ids = [c.post("/api/experiments", json={**DOC, "name": f"e{i}"}).json()["id"]
           for i in range(4)]
    assert [e["id"] for e in c.get("/api/queue").json()["items"]] == ids
    c.post(f"/api/experiments/{ids[2]}/move", json={"to": 0})
    order = [e["id"] for e in c.get("/api/queue").json()["items"]]
    assert order == [ids[2], ids[0], ids[1], ids[3]]
    assert c.post(f"/api/experiments/{ids[1]}/cancel").json()["status"] == "cancelled"
    assert c.delete(f"/api/experiments/{ids[3]}").status_code == 204
    assert c.get(f"/api/experiments/{ids[3]}").status_code == 404
    assert c.post(f"/api/experiments/{ids[1]}/move", json={"to": 0}).status_code == 409
    assert c.post("/api/queue/start").json() == {"running": True}
    wait_for(lambda: all(c.get(f"/api/experiments/{i}").json()["status"] == "completed"
                         for i in (ids[2], ids[0])))
    hist = {e["id"]: e for e in c.get("/api/experiments").json()}
    assert hist[ids[1]]["status"] == "cancelled"
    s = hist[ids[0]]["summary"]
    assert s["status"] == "completed" and "max_gamma_deg" in s
    assert hist[ids[2]]["started_at"] < hist[ids[0]]["started_at"]  # reordered run order
    for eid in (ids[2], ids[0]):
        r = c.get(f"/api/experiments/{eid}/log.parquet")
        assert r.status_code == 200 and r.headers["x-brakebench-complete"] == "true"
        p = tmp_path / f"{eid}.parquet"
        p.write_bytes(r.content)
        assert len(pd.read_parquet(p)) > 3
        r = c.get(f"/api/experiments/{eid}/log.csv")
        (tmp_path / f"{eid}.csv").write_bytes(r.content)
        assert list(pd.read_csv(tmp_path / f"{eid}.csv").columns)[:2] == ["t_s", "x_m"]
        meta = c.get(f"/api/experiments/{eid}/log.meta.json").json()
        assert meta["document"]["name"] in ("e0", "e2") and meta["software_version"]
        assert meta["design"]["name"] == "after" and meta["complete"] is True
    assert c.get(f"/api/experiments/{ids[0]}/log.xlsx").status_code == 422


def test_scene_walls_fill_a_document_without_walls(svc):
    base, app, bench = svc
    c = controller(base)
    c.post("/api/walls", json=WALL)
    eid = c.post("/api/experiments", json=DOC).json()["id"]
    c.post(f"/api/experiments/{eid}/run")
    rec = wait_for(lambda: (r := c.get(f"/api/experiments/{eid}").json())["status"]
                   == "completed" and r)
    assert rec["run_doc"]["walls"][0]["normal"] == [-1.0, 0.0]
    assert "walls" not in rec["doc"]


def test_cancel_and_stop_running(svc):
    base, app, bench = svc
    c = controller(base)
    a = c.post("/api/experiments", json={**DOC, "duration_s": 60}).json()["id"]
    c.post(f"/api/experiments/{a}/run")
    wait_for(lambda: c.get(f"/api/experiments/{a}").json()["status"] == "running")
    r = c.post(f"/api/experiments/{a}/run")
    assert r.status_code == 409
    wait_for(lambda: (c.get(f"/api/experiments/{a}").json().get("progress") or 0) > 0)
    assert c.post(f"/api/experiments/{a}/cancel").json()["status"] == "stopping"
    rec = wait_for(lambda: (r := c.get(f"/api/experiments/{a}").json())["status"] != "running"
                   and r)
    assert rec["status"] == "stopped" and rec["summary"]["status"] == "stopped"
    b = c.post("/api/experiments", json={**DOC, "duration_s": 60}).json()["id"]
    c.post(f"/api/experiments/{b}/run")
    wait_for(lambda: c.get(f"/api/experiments/{b}").json()["status"] == "running")
    assert c.post("/api/experiments/current/stop").json()["id"] == b
    rec = wait_for(lambda: (r := c.get(f"/api/experiments/{b}").json())["status"] != "running"
                   and r)
    assert rec["status"] == "stopped"


def test_estop_during_run_faults_it_and_stops_the_queue(svc):
    base, app, bench = svc
    c = controller(base)
    a = c.post("/api/experiments", json={**DOC, "duration_s": 60}).json()["id"]
    b = c.post("/api/experiments", json=DOC).json()["id"]
    c.post("/api/queue/start")
    wait_for(lambda: c.get(f"/api/experiments/{a}").json()["status"] == "running")
    httpx.post(base + "/api/bench/estop", headers={"Authorization": f"Bearer {TOKEN}"})
    rec = wait_for(lambda: (r := c.get(f"/api/experiments/{a}").json())["status"] != "running"
                   and r)
    assert rec["status"] == "faulted" and rec["reason"] == "e-stop"
    q = c.get("/api/queue").json()
    assert q["running"] is False and [e["id"] for e in q["items"]] == [b]


def test_unwritable_data_dir_faults_the_experiment(svc, tmp_path):
    base, app, bench = svc
    c = controller(base)
    eid = c.post("/api/experiments", json=DOC).json()["id"]
    (tmp_path / "logs").write_text("a file where the log directory should be")
    c.post(f"/api/experiments/{eid}/run")
    rec = wait_for(lambda: (r := c.get(f"/api/experiments/{eid}").json())["status"]
                   not in ("queued", "running") and r)
    assert rec["status"] == "faulted" and "not writable" in rec["reason"]
    assert "start_experiment" not in bench.calls  # the brakes were never engaged
    assert c.get(f"/api/experiments/{eid}/log.csv").status_code == 404


def test_disk_full_faults_the_experiment(tmp_path):
    with running_service(tmp_path, lambda cfg: FakeBench(cfg.data_dir),
                         min_free_bytes=2**62) as (base, app):
        c = controller(base)
        eid = c.post("/api/experiments", json=DOC).json()["id"]
        c.post(f"/api/experiments/{eid}/run")
        rec = wait_for(lambda: (r := c.get(f"/api/experiments/{eid}").json())["status"]
                       not in ("queued", "running") and r)
        assert rec["status"] == "faulted" and rec["reason"].startswith("disk full")


def test_telemetry_websocket(svc):
    base, app, bench = svc
    c = controller(base)
    ws_url = base.replace("http", "ws") + "/api/telemetry"

    async def main():
        for q in ("?token=wrong-token", ""):
            with pytest.raises(websockets.exceptions.InvalidStatus) as e:
                async with websockets.connect(ws_url + q) as ws:
                    await ws.recv()
            assert e.value.response.status_code == 401
        async with websockets.connect(ws_url + f"?token={TOKEN}") as ws:
            eid = c.post("/api/experiments", json={**DOC, "duration_s": 2}).json()["id"]
            c.post(f"/api/experiments/{eid}/run")
            frames, msg_seqs, status_seen = [], [], False
            while len(frames) < 30:
                m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                msg_seqs.append(m["msg_seq"])
                if m["type"] == "status":
                    status_seen = True
                else:
                    frames.extend(m["frames"])
            return frames, msg_seqs, status_seen

    frames, msg_seqs, status_seen = asyncio.run(main())
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert msg_seqs == list(range(1, len(msg_seqs) + 1))  # per viewer, none dropped
    assert status_seen and {"p_m", "theta_rad", "F_h", "F_d", "gamma_deg"} <= set(frames[0])
    assert httpx.get(base + "/api/telemetry/recent?n=5").status_code == 401  # token, as the WS
    r = httpx.get(base + "/api/telemetry/recent?n=5",
                  headers={"Authorization": f"Bearer {TOKEN}"}).json()
    assert len(r["frames"]) == 5


def test_analysis_endpoints(svc):
    base, app, bench = svc
    r = httpx.get(base + "/api/analysis/fme", params={"x_m": 0.35, "y_m": 0.05,
                                                      "fd_x_n": -1, "fd_y_n": 0}).json()
    assert r["valid"] and len(r["forces"]) == 8
    assert abs(sum(g["beta_rad"] for g in r["regions"]) - 2 * 3.141592653589793) < 1e-9
    assert r["fd_region"] != r["pfc_region"]
    assert r["joints_m"]["P"] == pytest.approx([0.35, 0.05])
    r = httpx.get(base + "/api/analysis/fme", params={"x_m": 0.0, "y_m": 0.0}).json()
    assert not r["valid"] and "serial_singular" in r["flags"]  # the fold on the base axis
    for params in ({"x_m": "nan", "y_m": 0}, {"x_m": 3, "y_m": 0}, {"x_m": 0.3},
                   {"x_m": 0.3, "y_m": 0, "design": "../x"}):
        assert httpx.get(base + "/api/analysis/fme", params=params).status_code == 422, params
    # the heavy ones need the token (they run in the analysis worker)
    assert httpx.get(base + "/api/analysis/beta-map", params={"nx": 5, "ny": 4}
                     ).status_code == 401
    assert httpx.post(base + "/api/analysis/fme", json={"points_m": [[0.3, 0.1]]}
                      ).status_code == 401
    auth = {"Authorization": f"Bearer {TOKEN}"}
    m = httpx.get(base + "/api/analysis/beta-map", params={"nx": 5, "ny": 4}, headers=auth,
                  timeout=60).json()
    assert len(m["P_f_rad"]) == 20
    assert httpx.get(base + "/api/analysis/beta-map", headers=auth,
                     params={"nx": 400, "ny": 400}).json()["field"] == "nx"
    r = httpx.post(base + "/api/analysis/fme", json={"design": {"l_m": [0.3] * 5},
                                                     "points_m": [[0.3, 0.1], [0.35, 0]]},
                   headers=auth, timeout=60)
    assert r.status_code == 200 and len(r.json()) == 2
    r = httpx.post(base + "/api/analysis/fme", json={"design": {"l_m": [0.3] * 4},
                                                     "points_m": [[0.3, 0.1]]}, headers=auth)
    assert r.status_code == 422 and "l_m" in r.text


def test_token_file_is_private(tmp_path, monkeypatch):
    from brakebench.service.config import TOKEN_ENV, resolve_token
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    t = resolve_token(tmp_path / "d")
    f = tmp_path / "d" / "token"
    assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert resolve_token(tmp_path / "d") == t  # stable across restarts
    monkeypatch.setenv(TOKEN_ENV, "from-the-env-123")
    assert resolve_token(tmp_path / "d") == "from-the-env-123"
    with pytest.raises(ValueError, match="at least 8"):
        resolve_token(tmp_path / "d", "short")


def test_status_reads_do_not_pile_up_behind_a_slow_bench():
    import threading

    from brakebench.service.bench import BenchGateway

    gate = threading.Event()

    class Slow:
        n = 0

        def status(self):
            Slow.n += 1
            if Slow.n > 1:
                gate.wait(10)  # e.g. stuck behind a start_experiment that swaps the emulator
            return {"state": "idle", "n": Slow.n}

    gw = BenchGateway(Slow())
    assert gw.status()["n"] == 1
    assert gw.cached_status(10.0)["n"] == 1 and "stale_s" not in gw.cached_status(10.0)
    gw._status_t -= 1.0  # older than the readers accept
    assert gw.cached_status(0.1) is None  # nobody is asking the bench: the reader must
    th = threading.Thread(target=gw.status)
    th.start()
    wait_for(lambda: gw._refreshing)
    st = gw.cached_status(0.1)  # a refresh is waiting: the old copy, marked
    assert st["n"] == 1 and st["stale_s"] >= 1.0
    gate.set()
    th.join(10)
    assert gw.cached_status(0.1)["n"] == 2


def test_reads_do_not_wait_behind_a_command_where_the_client_has_a_read_channel():
    import threading

    from brakebench.service.bench import BenchGateway

    gate, inside = threading.Event(), threading.Event()

    class Client:
        def __init__(self, concurrent_reads):
            self.concurrent_reads = concurrent_reads

        def start_experiment(self, *a):
            inside.set()
            gate.wait(10)  # e.g. starting the experiment's emulator

        def status(self):
            return {"state": "idle"}

    for concurrent, answers in ((True, True), (False, False)):
        gate.clear()
        inside.clear()
        gw = BenchGateway(Client(concurrent))
        th = threading.Thread(target=gw.command, args=("start_experiment", "x", {}))
        th.start()
        assert inside.wait(10)
        reader = threading.Thread(target=gw.status)
        reader.start()
        # with a read channel the status comes while the command is held (10 s: a hang
        # guard); without one it waits behind the command until the gate opens
        reader.join(10 if answers else 0.2)
        assert (not reader.is_alive()) is answers
        gate.set()
        th.join(10)
        reader.join(10)


def test_log_downloads_need_the_token_as_header_or_query(svc):
    base, app, bench = svc
    c = controller(base)
    eid = c.post("/api/experiments", json=DOC).json()["id"]
    c.post(f"/api/experiments/{eid}/run")
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "completed")
    url = f"{base}/api/experiments/{eid}/log"
    for fmt in ("csv", "parquet", "arrow", "meta.json"):
        for how in ({}, {"params": {"token": "wrong-token-xyz"}},
                    {"headers": {"Authorization": "Bearer wrong-token-xyz"}},
                    {"headers": {"X-Bench-Token": TOKEN[:-1]}}, {"params": {"token": ""}},
                    # a wrong header is not rescued by a right query parameter
                    {"headers": {"Authorization": "Bearer nope-nope-nope"},
                     "params": {"token": TOKEN}}):
            r = httpx.get(f"{url}.{fmt}", **how)
            assert r.status_code == 401, (fmt, how, r.text)
            assert r.headers["www-authenticate"] == "Bearer" and eid not in r.text
            assert "t_s" not in r.text  # nothing of the log
        by_header = httpx.get(f"{url}.{fmt}", headers={"Authorization": f"Bearer {TOKEN}"})
        by_query = httpx.get(f"{url}.{fmt}", params={"token": TOKEN})
        by_x = httpx.get(f"{url}.{fmt}", headers={"X-Bench-Token": TOKEN})
        assert by_header.status_code == by_query.status_code == by_x.status_code == 200, fmt
        if fmt != "meta.json":  # the metadata carries the time it was read
            assert by_header.content == by_query.content == by_x.content
    # 401 comes first: an unknown id or format tells a stranger nothing
    assert httpx.get(f"{base}/api/experiments/nope/log.csv").status_code == 401
    assert httpx.get(f"{url}.xlsx").status_code == 401
    assert httpx.get(f"{url}.xlsx", params={"token": TOKEN}).json()["field"] == "fmt"
    # status stays open; the query token is for downloads only, not for changes
    assert httpx.get(f"{base}/api/experiments/{eid}").status_code == 200
    assert httpx.post(f"{base}/api/bench/estop", params={"token": TOKEN}).status_code == 401
    spec = httpx.get(base + "/openapi.json").json()
    op = spec["paths"]["/api/experiments/{eid}/log.{fmt}"]["get"]
    assert {"query": [], "bearer": [], "header": []}.items() <= {
        k: v for s in op["security"] for k, v in s.items()}.items()
    assert spec["components"]["securitySchemes"]["query"] == {
        "type": "apiKey", "in": "query", "name": "token",
        "description": spec["components"]["securitySchemes"]["query"]["description"]}
    assert "401" in op["responses"] and "?token=" in op["description"]


def test_taking_control_twice_is_idempotent_for_the_holder(svc):
    """A double click on "Take control" sends two POSTs: the second gets the holder's own
    lease back, never a 423 that locks the page out of itself; another client still gets 423."""
    base, app, bench = svc
    h = {"Authorization": f"Bearer {TOKEN}"}
    a = httpx.post(base + "/api/control", json={"client": "browser-ab12c"}, headers=h).json()
    again = httpx.post(base + "/api/control", json={"client": "browser-ab12c"}, headers=h)
    assert again.status_code == 200 and again.json()["lease"] == a["lease"]
    by_lease = httpx.post(base + "/api/control", json={"client": "renamed"},
                          headers={**h, "X-Bench-Lease": a["lease"]})
    assert by_lease.status_code == 200 and by_lease.json()["lease"] == a["lease"]
    other = httpx.post(base + "/api/control", json={"client": "bob"}, headers=h)
    assert other.status_code == 423 and "browser-ab12c" in other.json()["detail"]
    assert httpx.post(base + "/api/bench/arm",
                      headers={**h, "X-Bench-Lease": a["lease"]}).status_code == 200


@pytest.mark.parametrize("k", [0, 0.0, -1, None, "", "abc"])
def test_a_wall_of_zero_empty_or_text_stiffness_is_refused(svc, k):
    base, app, bench = svc
    c = controller(base)
    r = c.post("/api/walls", json={**WALL, "stiffness_n_per_m": k})
    assert r.status_code == 422 and r.json()["field"] == "stiffness_n_per_m", r.text
    w = c.post("/api/walls", json=WALL).json()
    r = c.patch(f"/api/walls/{w['id']}", json={"stiffness_n_per_m": k})
    if k is None:  # "no change" in a PATCH
        assert r.status_code == 200
    else:
        assert r.status_code == 422 and r.json()["field"] == "stiffness_n_per_m", r.text
    assert c.get(f"/api/walls/{w['id']}").json()["stiffness_n_per_m"] == WALL["stiffness_n_per_m"]
    doc = {**DOC, "walls": [{**WALL, "stiffness_n_per_m": 0}]}
    r = c.post("/api/experiments/validate", json=doc)
    assert r.status_code == 422 and "(0, " in r.text, r.text


def test_refused_actions_are_refused_not_acknowledged(svc):
    """Start queue on a faulted bench, run now on a faulted bench and stop with nothing
    running answer 409 with the reason, not a success the page would toast."""
    base, app, bench = svc
    c = controller(base)
    r = c.post("/api/experiments/current/stop")
    assert r.status_code == 409 and "no experiment is running" in r.text
    eid = c.post("/api/experiments", json=DOC).json()["id"]
    httpx.post(base + "/api/bench/estop", headers={"Authorization": f"Bearer {TOKEN}"})
    for path in ("/api/queue/start", f"/api/experiments/{eid}/run"):
        r = c.post(path)
        assert r.status_code == 409 and "reset the fault" in r.text, (path, r.text)
    assert c.get("/api/queue").json()["running"] is False
    assert c.get(f"/api/experiments/{eid}").json()["status"] == "queued"


def test_token_check_favicon_and_the_service_cpu(svc):
    base, app, bench = svc
    assert httpx.get(base + "/api/token").status_code == 401
    assert httpx.get(base + "/api/token",
                     headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert httpx.get(base + "/api/token",
                     headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 204
    r = httpx.get(base + "/favicon.ico", follow_redirects=True)
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg")
    # cost.cpu_pct.service: this process's CPU over a window (two samples at least 1 s apart)
    st = wait_for(lambda: (s := httpx.get(base + "/api/bench").json())["cost"]["cpu_pct"]
                  .get("service") is not None and s, timeout_s=30, every_s=0.2)
    svc_pct = st["cost"]["cpu_pct"]["service"]
    assert 0 <= svc_pct < 100 * (os.cpu_count() or 1)
    assert st["cost"]["total_cpu_pct"] == pytest.approx(
        sum(v for v in st["cost"]["cpu_pct"].values() if v is not None))


def test_csv_and_arrow_downloads_stream_from_the_parquet_and_write_nothing(svc, tmp_path):
    """A finished log is its Parquet alone: the ``.csv`` download is the CSV of its rows and the
    ``.arrow`` download an IPC stream of them with the metadata, both converted as they are
    sent; the log directory holds the same files before and after."""
    import io

    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    base, app, bench = svc
    c = controller(base)
    eid = c.post("/api/experiments", json={**DOC, "duration_s": 2.0}).json()["id"]
    c.post(f"/api/experiments/{eid}/run")
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "completed")
    log = tmp_path / "logs" / eid
    before = sorted(p.name for p in log.iterdir())
    assert "telemetry.csv" not in before and "telemetry.parquet" in before
    table = pq.read_table(log / "telemetry.parquet")
    ref = io.BytesIO()
    pacsv.write_csv(table, ref)
    r = c.get(f"/api/experiments/{eid}/log.csv")
    assert r.status_code == 200 and r.headers["x-brakebench-complete"] == "true"
    assert r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == f'attachment; filename="{eid}.csv"'
    assert r.content == ref.getvalue() and table.num_rows > 3
    r = c.get(f"/api/experiments/{eid}/log.arrow")
    assert r.status_code == 200 and r.headers["content-disposition"].endswith(f'{eid}.arrows"')
    back = pa.ipc.open_stream(r.content).read_all()
    assert back.equals(table) and json.loads(back.schema.metadata[b"brakebench"])["complete"]
    assert sorted(p.name for p in log.iterdir()) == before
