"""Reports and replays over the HTTP API, against the real bench process and the emulator in
lockstep: a run's report (token rules as for log downloads, drawn once then cached), and a
replay that becomes a new record linked to its source."""

from __future__ import annotations

import httpx
import pytest
from support.report import short_doc
from support.service import TOKEN, controller, running_service, wait_for

FIGURES = ["path", "forces", "gamma", "reference", "intervals"]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from brakebench.service.app import spawn_bench

    data = tmp_path_factory.mktemp("svc") / "data"
    with running_service(data, spawn_bench, cfg_kw={"rig": "emulator",
                                                    "emulator_mode": "lockstep"}) as (b, a):
        c = controller(b)
        doc = short_doc(0.3)
        eid = c.post("/api/experiments", json=doc).json()["id"]
        c.post(f"/api/experiments/{eid}/run").raise_for_status()
        wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] not in
                 ("queued", "running"), timeout_s=120, every_s=0.2)
        assert c.get(f"/api/experiments/{eid}").json()["status"] == "completed"
        yield b, a, c, eid


def test_report_needs_the_token(service):
    base, _, _, eid = service
    with httpx.Client(base_url=base, timeout=30) as anon:
        r = anon.get(f"/api/experiments/{eid}/report")
        assert r.status_code == 401
        assert anon.get(f"/api/experiments/{eid}/report/path.png").status_code == 401
        r = anon.get(f"/api/experiments/{eid}/report/path.png", params={"token": "wrong-1234"})
        assert r.status_code == 401


def test_report_of_a_finished_run_then_cached(service):
    base, _, c, eid = service
    r = c.get(f"/api/experiments/{eid}/report", timeout=120)
    assert r.status_code == 200, r.text
    body = r.json()
    assert [f["name"] for f in body["figures"]] == FIGURES
    with httpx.Client(base_url=base, timeout=30) as anon:  # a plain link: ?token=
        for f in body["figures"]:
            png = anon.get(f["url"], params={"token": TOKEN})
            assert png.status_code == 200 and png.headers["content-type"] == "image/png"
            assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 5000
            assert f"{eid}-{f['name']}.png" in png.headers["content-disposition"]
    again = c.get(f"/api/experiments/{eid}/report").json()
    assert again["cached"] is True and again["figures"] == body["figures"]


def test_report_errors(service):
    _, _, c, _ = service
    assert c.get("/api/experiments/no-such-id/report").status_code == 404
    queued = c.post("/api/experiments", json=short_doc(0.3)).json()["id"]
    try:
        r = c.get(f"/api/experiments/{queued}/report")
        assert r.status_code == 409 and "queued" in r.json()["detail"]
    finally:
        c.delete(f"/api/experiments/{queued}")
    _, _, c, eid = service
    r = c.get(f"/api/experiments/{eid}/report/nonsense.png")
    assert r.status_code == 422 and "name" in r.text


def test_replay_creates_a_linked_record(service):
    base, _, c, eid = service
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"},
                      timeout=30) as no_lease:
        assert no_lease.post(f"/api/experiments/{eid}/replay",
                             json={"mode": "force"}).status_code == 423
    r = c.post(f"/api/experiments/{eid}/replay", json={"mode": "telepathy"})
    assert r.status_code == 422 and "mode" in r.text
    r = c.post(f"/api/experiments/{eid}/replay", json={"mode": "force", "design": "before"})
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    assert r.json()["replay"]["of"] == eid
    rec = wait_for(lambda: (lambda x: x if x["status"] not in ("queued", "running") else None)(
        c.get(f"/api/experiments/{rid}").json()), timeout_s=180, every_s=0.2)
    assert rec["status"] == "completed", rec
    rep = rec["summary"]["replay"]
    assert (rep["of"], rep["mode"], rep["operator"], rep["design"]) == (
        eid, "force", "recorded", "before")
    assert rec["doc"]["hand"]["kind"] == "recorded_force" and rec["doc"]["hand"]["samples"] > 0
    assert rec["doc"]["design"] == "before"
    meta = c.get(f"/api/experiments/{rid}/log.meta.json").json()
    assert meta["complete"] is True
    assert c.get(f"/api/experiments/{rid}/log.parquet").status_code == 200
    assert c.get(f"/api/experiments/{rid}/report", timeout=120).status_code == 200
    hist = [e["id"] for e in c.get("/api/experiments").json()]
    assert rid in hist and eid in hist
