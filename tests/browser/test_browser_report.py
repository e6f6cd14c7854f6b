"""The page's History in real headless Chromium: a finished run's report (its images load) and
a replay started from the report panel, which appears in History linked to its source.

Runs against the real bench process and the emulator in lockstep (the scaffolding of
``test_browser_page.py``). Skipped only if /usr/bin/chromium is absent.
"""

from __future__ import annotations

import pytest
from support.browser import ARGS, CHROMIUM, click_in_history, rig_factory
from support.report import short_doc
from support.service import TOKEN, controller, running_service, wait_for

pytestmark = [pytest.mark.browser,
              # a run, a report of five figures and a replay: minutes beside four CPU hogs
              pytest.mark.timeout(900),
              pytest.mark.skipif(not __import__("os").path.exists(CHROMIUM) and
                                 not __import__("os").environ.get("CI"),
                                 reason=f"{CHROMIUM} not installed (apt-get install chromium)")]


def test_history_shows_a_report_and_replays(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=300_000)  # shared 2-core machines: generous, not a timing assert
    with running_service(tmp_path / "data", rig_factory()) as (base, _), sync_playwright() as pw:
        c = controller(base, name="script")
        eid = c.post("/api/experiments", json=short_doc(0.3)).json()["id"]
        c.post(f"/api/experiments/{eid}/run").raise_for_status()
        wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "completed",
                 timeout_s=120, every_s=0.2)
        c.delete("/api/control").raise_for_status()  # the page takes control to replay
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000},
                                    accept_downloads=True)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/ui/#token={TOKEN}")
            row = page.locator(f"#history tr[data-id='{eid}']")
            expect(row).to_be_visible()
            click_in_history(page, f"#history tr[data-id='{eid}'] button.report")
            imgs = page.locator("#report-figs img.report-fig")
            expect(imgs).to_have_count(5)
            page.wait_for_function(
                "() => [...document.querySelectorAll('#report-figs img.report-fig')]"
                ".every((i) => i.complete && i.naturalWidth > 0)", timeout=300_000)
            widths = page.eval_on_selector_all("#report-figs img.report-fig",
                                               "els => els.map((i) => i.naturalWidth)")
            assert len(widths) == 5 and min(widths) > 300
            assert all(src.startswith("blob:") for src in page.eval_on_selector_all(
                "#report-figs img", "els => els.map((i) => i.src)"))  # no token in a URL
            expect(page.locator("#report-msg")).to_contain_text("5 figures")
            with page.expect_download() as dl:
                page.locator("#report-figs a.dl-png").first.click()
            assert dl.value.suggested_filename == f"{eid}-path.png"
            # replay from the page: take control, pick before / force
            page.click("#btn-control")
            expect(page.locator("#st-control")).to_have_text("you control the rig")
            page.select_option("#replay-mode", "force")
            page.select_option("#replay-design", "before")
            page.click("#btn-replay")
            expect(page.locator("#report-msg")).to_contain_text("is running")
            linked = page.locator("#history td", has_text=f"replay (force) of {eid}")
            expect(linked).to_be_visible(timeout=600_000)
            rid = linked.locator("xpath=..").get_attribute("data-id")
            rec = c.get(f"/api/experiments/{rid}").json()
            assert rec["status"] == "completed"
            assert rec["summary"]["replay"]["of"] == eid
            assert rec["summary"]["replay"]["design"] == "before"
            assert not errors, errors
        finally:
            browser.close()
