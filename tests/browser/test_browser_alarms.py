"""The fault panel as an alarm list: a planned emulator restart is not a
fault; faults are kept ahead of events, each entry with its severity; the count says what the
list shows; the panel never moves the drawing.

Real service, real bench process and emulator; the page in real headless Chromium. Every wait
is on a condition, never on a fixed time.
"""

from __future__ import annotations

import os
import signal
import time

import httpx
import pytest
from support.browser import ARGS, CHROMIUM
from support.service import TOKEN, controller, running_service, wait_for

HAND_RUN = {"name": "restart", "duration_s": 0.3, "hand": {"start_m": [0.39, 0.0], "segments": [
    {"kind": "circle", "center_m": [0.35, 0.0], "radius_m": 0.04, "speed_m_per_s": 0.1,
     "turns": 0.1}]}}


def _lockstep(cfg):
    from dataclasses import replace

    from brakebench.service.app import spawn_bench
    return spawn_bench(replace(cfg, emulator_mode="lockstep"))


def _realtime(cfg):
    from brakebench.service.app import spawn_bench
    return spawn_bench(cfg)


def _run(c: httpx.Client, doc: dict) -> dict:
    """Queue ``doc``, run it now, wait until it ends; the record."""
    r = c.post("/api/experiments", json=doc)
    r.raise_for_status()
    eid = r.json()["id"]
    c.post(f"/api/experiments/{eid}/run").raise_for_status()
    return wait_for(lambda: (lambda e: e if e["status"] not in ("queued", "running") else None)(
        c.get(f"/api/experiments/{eid}").json()), 180, what=f"the end of {eid}")


def test_a_planned_emulator_restart_logs_information_not_faults(tmp_path):
    """On the wall clock: an experiment with a hand script restarts the emulator on purpose;
    while it does, the old emulator stalls (SIGSTOP), so the idle loop loses its link and keeps
    reconnecting. Those link events are information, with the bench's note of the restart;
    nothing of it is a fault, and the run completes. The same stall outside a restart is a
    warning."""
    with running_service(tmp_path / "data", _realtime) as (base, _):
        c = controller(base)
        bench = lambda: c.get("/api/bench").json()  # noqa: E731
        st = wait_for(lambda: (s := bench())["rig"]["link_ok"] and s, 60)
        pid0 = st["rig"]["emulator_pid"]
        t_run = time.time()
        r = c.post("/api/experiments", json=HAND_RUN)
        r.raise_for_status()
        eid = r.json()["id"]
        c.post(f"/api/experiments/{eid}/run").raise_for_status()
        wait_for(lambda: bench()["rig"].get("planned_interruption"), 60)
        os.kill(pid0, signal.SIGSTOP)
        try:
            wait_for(lambda: bench()["rig"].get("emulator_pid") != pid0, 120)
        finally:
            os.kill(pid0, signal.SIGCONT)  # the retired emulator may now end
        rec = wait_for(lambda: (lambda e: e if e["status"] not in ("queued", "running") else None)(
            c.get(f"/api/experiments/{eid}").json()), 180)
        assert rec["status"] == "completed", rec
        faults = bench()["faults"]
        assert all(len(f) == 4 and f[3] in ("fault", "warning", "info") for f in faults), faults
        assert [f for f in faults if f[3] == "fault"] == [], faults
        note = [f for f in faults if "restarted for the experiment's scene" in f[2]]
        assert len(note) == 1 and note[0][3] == "info", faults
        link = [f for f in faults if f[0] >= t_run and f is not note[0]]
        assert link and all(f[3] == "info" for f in link), faults
        assert bench()["rig"]["planned_interruption"] is None
        # the same stall, unplanned: a warning
        pid1 = bench()["rig"]["emulator_pid"]
        t1 = time.time()
        os.kill(pid1, signal.SIGSTOP)
        try:
            seen = wait_for(lambda: [f for f in bench()["faults"]
                                     if f[0] >= t1 and "link lost while idle" in f[2]], 60)
        finally:
            os.kill(pid1, signal.SIGCONT)
        assert all(f[3] == "warning" for f in seen), seen


@pytest.mark.browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} not installed")
def test_the_alarm_list_keeps_the_estop_ahead_of_many_events_and_the_drawing_stays(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=30_000)
    with running_service(tmp_path / "data", _lockstep) as (base, _), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/ui/#token={TOKEN}")
            expect(page.locator("#st-state")).not_to_have_text("…")
            page.wait_for_function("bb.started === true")
            y0 = page.locator("#scene").bounding_box()["y"]
            # the panel is there from the start, with nothing in it
            expect(page.locator("#fault-panel")).to_be_visible()
            expect(page.locator("#fault-count")).to_have_text("(0 faults · 0 events)")
            c = controller(base)
            c.post("/api/bench/estop").raise_for_status()
            expect(page.locator("#fault-list > li")).to_have_count(1)
            assert page.locator("#scene").bounding_box()["y"] == y0  # nothing pushed down
            wait_for(lambda: c.post("/api/bench/reset-fault").status_code == 200, 60)
            # more runs than the bench used to keep entries: each restarts the emulator
            for i in range(12):
                rec = _run(c, {**HAND_RUN, "name": f"restart_{i}"})
                assert rec["status"] == "completed", rec
            faults = c.get("/api/bench").json()["faults"]
            assert [f[3] for f in faults if "e-stop" in f[2]] == ["fault"], faults
            assert all(f[3] != "fault" for f in faults if "e-stop" not in f[2]), faults
            infos = [f for f in faults if f[3] == "info" and "(planned)" in f[2]]
            assert len(infos) == 10, faults  # the last ten events besides the kept fault
            shown = page.wait_for_function("""(n) => {
                const q = (s) => [...document.querySelectorAll(s)];
                const top = (id) => document.getElementById(id).getBoundingClientRect().top;
                const planned = q('#event-list > li')
                  .filter((li) => li.textContent.includes('(planned)'));
                if (planned.length < n) return null;
                return { faults: q('#fault-list > li').map((li) => [li.className, li.textContent]),
                         events: q('#event-list > li').map((li) => li.className),
                         causes: q('#fault-list li.cause').length,
                         count: document.getElementById('fault-count').textContent,
                         firstBlock: top('fault-list') < top('event-list') }; }""",
                                         arg=len(infos), timeout=60_000).json_value()
            assert len(shown["faults"]) == 1, shown
            cls, text = shown["faults"][0]
            assert "sev-fault" in cls and "e-stop" in text, shown
            assert shown["firstBlock"], shown  # faults ahead of the events
            assert all("sev-info" in e or "sev-warning" in e for e in shown["events"]), shown
            n_events = len(shown["events"]) + shown["causes"]
            assert shown["count"] == f"(1 fault · {n_events} events)", shown
            assert n_events == len(faults) - 1, (shown, faults)  # every entry, shown once
            assert page.locator("#scene").bounding_box()["y"] == y0
            assert errors == [], errors
        finally:
            browser.close()
