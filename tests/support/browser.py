"""Helpers for the browser tests: the Chromium binary and its flags, the markers every page test
carries, the bench factory (real lockstep bench, or the fake), a click that survives History's
rebuilds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from support.fakebench import FakeBench

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
SHOT_DIR = Path(os.environ.get("BRAKEBENCH_SCREENSHOTS", "")) if os.environ.get(
    "BRAKEBENCH_SCREENSHOTS") else None

MARKS = [pytest.mark.browser,
         pytest.mark.skipif(not os.path.exists(CHROMIUM) and not os.environ.get("CI"),
                           reason=f"{CHROMIUM} not installed (apt-get install chromium)")]


def rig_factory():
    if os.environ.get("BRAKEBENCH_BROWSER_RIG", "real") == "real":
        from brakebench.service.app import spawn_bench

        def real(cfg):
            from dataclasses import replace
            # lockstep: the plant waits for the loop, so a loaded CI machine cannot fault the link
            return spawn_bench(replace(cfg, emulator_mode="lockstep"))
        return real
    return lambda cfg: FakeBench(cfg.data_dir, speed=1.0)


def click_in_history(page, sel: str) -> None:
    """Click ``sel`` (an element in History) as a person does; again if no click reached it.
    The page rebuilds History every second (web/app.js refreshHistory): a rebuild between the
    press and the release takes the pressed element away, and Chromium then sends no click."""
    page.evaluate("""(sel) => { window.__want = sel; window.__hit = false;
        if (!window.__hitSeen) { window.__hitSeen = true; document.addEventListener("click",
            (e) => { if (e.target.closest(window.__want)) window.__hit = true; }, true); } }""",
                  sel)
    for _ in range(10):
        page.click(sel)
        if page.evaluate("window.__hit"):
            return
    raise AssertionError(f"no click reached {sel}")
