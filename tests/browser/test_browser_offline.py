"""The page while the service is down: within a few seconds it says offline,
greys the status bar's values (the last known ones) and disables every control that needs the
service; when the service answers again, the page comes back by itself.

Real ``brakebench serve`` (a subprocess) and real headless Chromium. A hung service is a
SIGSTOPped one; a stopped service is one ended by Ctrl-C. Waits are on conditions in the page.
"""

from __future__ import annotations

import os
import signal

import pytest
from support.browser import ARGS, CHROMIUM
from support.serve_process import ServeProcess

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} not installed")]

CONTROLS = ("#btn-control", "#btn-arm", "#btn-disarm", "#btn-reset", "#btn-queue-start",
            "#btn-add-wall", "#btn-add-shape", "#btn-queue-add", "#btn-run-now", "#btn-validate")

OFFLINE = """(controls) => {
    const st = document.getElementById('st-state');
    if (st.textContent !== 'offline' || !document.body.classList.contains('offline')) return null;
    return { enabled: controls.filter((s) => !document.querySelector(s).disabled),
             estop: document.getElementById('btn-estop').disabled,
             rate: getComputedStyle(document.getElementById('st-rate')).color,
             control: getComputedStyle(document.getElementById('st-control')).color,
             title: st.title, note: document.getElementById('st-offline').textContent }; }"""


def test_the_page_goes_offline_when_the_service_hangs_or_stops_and_comes_back(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=30_000)
    serve = ServeProcess(tmp_path / "data")
    try:
        serve.c.delete("/api/control").raise_for_status()  # ServeProcess takes it: give it back
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(f"{serve.base}/ui/#token={serve.token}")
                expect(page.locator("#st-state")).to_have_text("idle")
                page.click("#btn-control")
                expect(page.locator("#st-control")).to_have_text("you control the rig")
                expect(page.locator("#btn-arm")).to_be_enabled()
                live = page.evaluate("getComputedStyle(document.getElementById('st-rate')).color")

                # hung: nothing answers, the WebSocket stays open and silent
                os.kill(serve.p.pid, signal.SIGSTOP)
                try:
                    seen = page.wait_for_function(OFFLINE, arg=list(CONTROLS),
                                                  timeout=20_000).json_value()
                finally:
                    os.kill(serve.p.pid, signal.SIGCONT)
                assert seen["enabled"] == [], seen
                assert seen["estop"] is False, seen  # the e-stop is always pressable
                assert seen["rate"] != live and seen["control"] != live, (seen, live)
                assert seen["title"] == "last known: idle" and "not answering" in seen["note"]
                # it answers again: back by itself, the controls as the bench allows
                expect(page.locator("#st-state")).to_have_text("idle")
                expect(page.locator("#btn-arm")).to_be_enabled()
                assert not page.evaluate("document.body.classList.contains('offline')")

                # stopped
                serve.stop()
                seen = page.wait_for_function(OFFLINE, arg=list(CONTROLS),
                                              timeout=20_000).json_value()
                assert seen["enabled"] == [] and seen["estop"] is False, seen
                assert errors == [], errors
            finally:
                browser.close()
    finally:
        serve.stop()
