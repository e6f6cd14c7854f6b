"""The page in real headless Chromium (Playwright): open it, take control, arm, place a wall,
run an experiment, see the drawing and the plots move, download the log.

Runs against the real bench process and the emulator in lockstep;
``BRAKEBENCH_BROWSER_RIG=fake`` swaps in the test fake of the bench client, for working on the
page alone. Skipped only if /usr/bin/chromium is absent.
"""

from __future__ import annotations

import pandas as pd
from support.browser import ARGS, CHROMIUM, MARKS, SHOT_DIR, click_in_history, rig_factory
from support.service import TOKEN, running_service

pytestmark = MARKS


def test_page_operates_the_bench(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=20_000)  # shared 2-core machines: generous, not a timing assert

    with running_service(tmp_path / "data", rig_factory()) as (base, app), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
            page.set_default_timeout(120_000)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/ui/#token={TOKEN}")
            expect(page.locator("#st-state")).not_to_have_text("…")
            assert "token" not in page.url  # the token left the address bar
            page.click("#btn-control")
            expect(page.locator("#st-control")).to_have_text("you control the rig")
            page.click("#btn-arm")
            expect(page.locator("#st-state")).to_have_text("armed")

            # place a wall at x = 0.30 m, y = 0 (the paper's wall): click in the drawing
            page.click("#btn-add-wall")
            box = page.locator("#scene").bounding_box()
            scale = box["width"] / 600
            page.mouse.click(box["x"] + (0.30 + 0.30) * 600 * scale,
                             box["y"] + (0.4667 - 0.0) * 600 * scale)
            expect(page.locator("#walls tbody tr")).to_have_count(1)
            walls = page.evaluate("bb.walls")
            assert abs(walls[0]["point_m"][0] - 0.30) < 0.005
            assert abs(walls[0]["point_m"][1]) < 0.005

            page.fill("#exp-form input[name=duration_s]", "1.5")
            page.fill("#exp-form input[name=name]", "browser_run")
            page.click("#btn-run-now")
            expect(page.locator("#exp-msg")).to_contain_text("queued")
            # the real bench streams frames while idle too: wait for the run itself, and take
            # the handle's place and the counters in the same step (the run lasts 1.5 s: read
            # later, one by one, they could all fall after it, the handle at rest)
            at0 = page.wait_for_function("""() => { const h = document.getElementById('handle');
                return bb.lastFrame && bb.lastFrame.state === 'running' && h
                  && { n: bb.framesReceived, draws: bb.plotDraws,
                       cx: h.getAttribute('cx'), cy: h.getAttribute('cy') }; }""",
                                         timeout=90_000).json_value()
            page.wait_for_function(f"bb.framesReceived > {at0['n'] + 60}", timeout=60_000)
            # drawn on the next animation frame: waited for, not a fixed time
            page.wait_for_function("""(a) => { const h = document.getElementById('handle');
                return h && (h.getAttribute('cx') !== a.cx || h.getAttribute('cy') !== a.cy); }""",
                                   arg=at0, timeout=30_000)  # the handle moved in the drawing
            page.wait_for_function(f"bb.plotDraws > {at0['draws']}", timeout=30_000)  # replotted
            expect(page.locator("#handle-path")).to_have_count(1)
            assert page.evaluate("bb.fme && bb.fme.forces.length") == 8
            # the instant's passive FME is drawn from the frames (ref_dir_rad, allowed_sign)
            inst = page.evaluate("""() => { const f = bb.lastFrame, s = bbFme.instantFme(f);
                return { dirs: f.ref_dir_rad, signs: f.allowed_sign, valid: s.valid,
                         refs: document.querySelectorAll('#layer-forces line.ref').length,
                         kind: s.fme.kind }; }""")
            assert inst["dirs"] is not None and len(inst["signs"]) == 4, inst
            assert inst["valid"] and inst["refs"] == 8 and inst["kind"] != "unknown", inst
            # the page's pseudo friction cone is the loop's: on every live frame with F_d and a
            # hand force (≥ ControlParams.hand_force_eps_n), F_h in it ⇔ the frame's pfc flag
            pfc = page.evaluate("""() => { let n = 0, bad = [], lit = 0;
                for (const f of bb.frames) {
                  if (!f.ref_dir_rad || !f.F_d || !f.F_h) continue;
                  if (Math.hypot(...f.F_d) === 0 || Math.hypot(...f.F_h) < 0.05) continue;
                  const s = bbFme.instantFme(f); n++; if (f.pfc) lit++;
                  if (s.fhInPfc !== f.pfc) bad.push(f.seq);
                } return { n, lit, bad }; }""")
            assert pfc["n"] > 10 and pfc["bad"] == [], pfc
            # the plots are not blank
            ink = page.evaluate("""() => { const c = document.getElementById('plot-fh');
                const d = c.getContext('2d').getImageData(40, 14, c.width - 46, c.height - 20).data;
                let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""")
            assert ink > 50
            if SHOT_DIR:
                page.screenshot(path=str(SHOT_DIR / "page_running.png"), full_page=True)
                page.locator("#scene-panel").screenshot(path=str(SHOT_DIR / "scene_running.png"))

            row = page.locator("#history tbody tr", has_text="browser_run")
            # log downloads carry the access token (the service may require it)
            log_auth: list[str | None] = []
            page.on("request", lambda r: log_auth.append(r.headers.get("authorization"))
                    if "/log." in r.url else None)
            expect(row).to_contain_text("completed", timeout=60000)
            in_row = f"#history tr[data-id='{row.get_attribute('data-id')}']"
            with page.expect_download() as dl:
                click_in_history(page, f"{in_row} a.dl-csv")
            path = tmp_path / "log.csv"
            dl.value.save_as(path)
            assert dl.value.suggested_filename.endswith(".csv"), dl.value.suggested_filename
            df = pd.read_csv(path)
            assert len(df) > 10 and "t_s" in df.columns
            with page.expect_download() as dl:
                click_in_history(page, f"{in_row} a.dl-parquet")
            dl.value.save_as(tmp_path / "log.parquet")
            assert len(pd.read_parquet(tmp_path / "log.parquet")) == len(df)
            assert len(log_auth) == 2 and all(a == f"Bearer {TOKEN}" for a in log_auth), log_auth
            assert "token" not in row.locator("a.dl-csv").get_attribute("href")
            if SHOT_DIR:
                page.screenshot(path=str(SHOT_DIR / "page_done.png"), full_page=True)
            assert errors == [], errors
        finally:
            browser.close()
