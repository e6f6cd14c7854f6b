"""Live plots that hold, and the running document's scene drawn: the plots
span a steady 10 s on the page's own clock, which never jumps back when plant time ``t_s``
starts again at 0 with an experiment; an experiment that brings its own wall has that wall
drawn while it runs.

Real service, real bench process and lockstep emulator, real headless Chromium; waits are on
conditions in the page.
"""

from __future__ import annotations

import os

import pytest
from support.browser import ARGS, CHROMIUM
from support.service import TOKEN, controller, running_service, wait_for

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} not installed")]

WALL_X_M = 0.33
DOC = {"name": "own_wall", "duration_s": 3.0,
       "walls": [{"point_m": [WALL_X_M, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e4}],
       "hand": {"start_m": [0.39, 0.0], "segments": [
           {"kind": "circle", "center_m": [0.35, 0.0], "radius_m": 0.04, "speed_m_per_s": 0.1,
            "turns": 1.0}]}}

CLOCK = """() => { const f = bb.frames; let back = 0, tsBack = 0;
    for (let i = 1; i < f.length; i++) { if (f[i].tc < f[i - 1].tc) back++;
                                        if (f[i].t_s < f[i - 1].t_s) tsBack++; }
    return { n: f.length, back, tsBack, window: bb.plotWindow,
             age: f.length ? f[f.length - 1].tc - f[0].tc : 0 }; }"""


def _lockstep(cfg):
    from dataclasses import replace

    from brakebench.service.app import spawn_bench
    return spawn_bench(replace(cfg, emulator_mode="lockstep"))


def _run(c, doc: dict) -> dict:
    r = c.post("/api/experiments", json=doc)
    r.raise_for_status()
    eid = r.json()["id"]
    c.post(f"/api/experiments/{eid}/run").raise_for_status()
    return wait_for(lambda: (lambda e: e if e["status"] not in ("queued", "running") else None)(
        c.get(f"/api/experiments/{eid}").json()), 180)


def test_plots_keep_a_10_s_window_and_the_runs_own_wall_is_drawn(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=30_000)
    with running_service(tmp_path / "data", _lockstep) as (base, _), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/ui/#token={TOKEN}")
            page.wait_for_function("bb.frames.length > 1", timeout=60_000)
            assert page.evaluate("bb.walls.length") == 0  # the scene has no wall
            c = controller(base)
            # a first run leaves the plant's t_s at its end; the next run starts it at 0 again
            first = _run(c, {**DOC, "name": "first", "duration_s": 1.0, "walls": []})
            assert first["status"] == "completed", first
            page.wait_for_function("bb.lastFrame && bb.lastFrame.state === 'idle'"
                                   " && bb.lastFrame.t_s > 0.5", timeout=60_000)
            # and some seconds of them on the page's clock, to be seen before the next run
            page.wait_for_function("bb.frames[bb.frames.length - 1].tc - bb.frames[0].tc > 3",
                                   timeout=60_000)
            r = c.post("/api/experiments", json=DOC)
            r.raise_for_status()
            eid = r.json()["id"]
            c.post(f"/api/experiments/{eid}/run").raise_for_status()
            # while it runs: its wall drawn where the document puts it
            wall = page.wait_for_function("""() => {
                const l = document.querySelector('#layer-runscene line.run-wall');
                return bb.status && bb.status.experiment && bb.lastFrame
                  && bb.lastFrame.state === 'running' && l
                  && [Number(l.getAttribute('x1')), Number(l.getAttribute('x2'))]; }""",
                                          timeout=120_000).json_value()
            x_px = (WALL_X_M + 0.30) * 600  # web/app.js VIEW: 600 px per metre from x = -0.30
            assert abs(wall[0] - x_px) < 1 and abs(wall[1] - x_px) < 1, wall
            # the run's frames (t_s from 0 again) follow the idle ones on the page's clock
            during = page.wait_for_function(f"""() => {{ const c = ({CLOCK})();
                return c.tsBack > 0 && bb.lastFrame.state === 'running' && c; }}""",
                                            timeout=60_000).json_value()
            assert during["back"] == 0, during  # the clock never jumps back
            assert during["window"]["span"] == 10, during
            assert during["age"] > 2, during  # the idle frames before the run still shown
            rec = wait_for(lambda: (lambda e: e if e["status"] not in ("queued", "running")
                                    else None)(c.get(f"/api/experiments/{eid}").json()), 180)
            assert rec["status"] == "completed", rec
            expect(page.locator("#layer-runscene line.run-wall")).to_have_count(0)
            # after it: still the last 10 s, the run among them, the clock still forward
            after = page.wait_for_function(f"""() => {{ const c = ({CLOCK})();
                return c.age > 9.5 && c; }}""", timeout=60_000).json_value()
            assert after["back"] == 0 and after["window"]["span"] == 10, after
            assert after["age"] <= 10.5, after  # the window, not the whole history
            assert errors == [], errors
        finally:
            browser.close()
