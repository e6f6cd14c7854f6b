"""The page in real headless Firefox, driven over WebDriver BiDi (Firefox's own remote agent,
``--remote-debugging-port``) with a plain websocket: no geckodriver, no Playwright build of
Firefox. Opens the page against the real bench process and the emulator in lockstep, collects
the page's console errors and uncaught exceptions, and checks that the SVG drew the mechanism,
the reference forces and the passive FME of the instant, and that telemetry arrives.

Firefox is Debian's ``firefox-esr`` (``.ci/run`` installs it). Skipped when it is absent, unless
``CI`` is set: then its absence fails the test.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
from support.browser import rig_factory
from support.service import TOKEN, running_service

FIREFOX = shutil.which("firefox-esr") or shutil.which("firefox")

pytestmark = [pytest.mark.browser]

# quiet, offline profile: no first-run pages, updates, telemetry or remote settings fetches
PREFS = {
    "browser.shell.checkDefaultBrowser": False,
    "browser.startup.homepage_override.mstone": "ignore",
    "app.update.disabledForTesting": True,
    "datareporting.policy.dataSubmissionEnabled": False,
    "toolkit.telemetry.reportingpolicy.firstRun": False,
    "services.settings.server": "data:,#remote-settings-off",
    "network.captive-portal-service.enabled": False,
    "network.connectivity-service.enabled": False,
    "extensions.update.enabled": False,
    "browser.safebrowsing.update.enabled": False,
}


class Bidi:
    """A WebDriver BiDi session over one websocket: commands by id, events kept."""

    def __init__(self, ws):
        self.ws = ws
        self.ids = itertools.count(1)
        self.events: list[dict] = []

    def cmd(self, method: str, params: dict | None = None, timeout_s: float = 60.0) -> dict:
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params or {}}))
        deadline = time.monotonic() + timeout_s
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == i:
                if msg.get("type") == "error":
                    raise RuntimeError(f"{method}: {msg.get('error')}: {msg.get('message')}")
                return msg["result"]
            if msg.get("type") == "event":
                self.events.append(msg)

    def evaluate(self, context: str, js: str):
        """``js`` evaluated (promises awaited) in the page; the value comes back via JSON."""
        r = self.cmd("script.evaluate", {
            "expression": f"(async () => JSON.stringify(await ({js})))()",
            "target": {"context": context}, "awaitPromise": True, "resultOwnership": "none"})
        if r.get("type") == "exception":
            raise RuntimeError(f"page exception: {r['exceptionDetails'].get('text')}")
        return json.loads(r["result"]["value"]) if r["result"].get("type") == "string" else None

    def wait_for(self, context: str, js: str, timeout_s: float = 90.0):
        """Poll ``js`` until truthy (a deadline, not a timing assert)."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = self.evaluate(context, js)
            if v:
                return v
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {js}")
            time.sleep(0.1)


def _launch(profile: Path) -> tuple[subprocess.Popen, str]:
    profile.mkdir()
    (profile / "user.js").write_text("".join(
        f"user_pref({json.dumps(k)}, {json.dumps(v)});\n" for k, v in PREFS.items()))
    env = dict(os.environ, HOME=str(profile), MOZ_HEADLESS="1")
    proc = subprocess.Popen([FIREFOX, "--headless", "--no-remote", "--profile", str(profile),
                             "--remote-debugging-port", "0", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    found: list[str] = []
    got = threading.Event()

    def read() -> None:  # keep draining stderr so Firefox never blocks on it
        for line in proc.stderr:
            if not found and "WebDriver BiDi listening on " in line:
                found.append(line.split("listening on ", 1)[1].strip())
                got.set()

    threading.Thread(target=read, daemon=True).start()
    if not got.wait(90):
        proc.kill()
        raise RuntimeError("firefox did not start its WebDriver BiDi server")
    return proc, found[0]


@pytest.mark.timeout(300)  # a cold Firefox start on a loaded 2-core machine; not a timing assert
def test_page_in_firefox(tmp_path):
    if FIREFOX is None:
        if os.environ.get("CI"):
            pytest.fail("firefox-esr is not installed, and CI is set (.ci/run installs it)")
        pytest.skip("firefox-esr not installed (apt-get install firefox-esr)")

    # Firefox first: its start-up (session.new waits for the browser's idle start-up tasks) is
    # the slow part, and should not compete with the bench process for the CPU
    proc, ws_url = _launch(tmp_path / "profile")
    try:
        from websockets.sync.client import connect

        with connect(ws_url + "/session", open_timeout=60, max_size=None) as ws:
            bidi = Bidi(ws)
            caps = bidi.cmd("session.new", {"capabilities": {}}, timeout_s=180)["capabilities"]
            assert caps["browserName"] == "firefox"
            try:
                with running_service(tmp_path / "data", rig_factory()) as (base, _app):
                    _drive(bidi, base)
            finally:
                bidi.cmd("browser.close", timeout_s=30)
    finally:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        proc.stderr.close()


def _drive(bidi: Bidi, base: str) -> None:
    bidi.cmd("session.subscribe", {"events": ["log.entryAdded"]})
    ctx = bidi.cmd("browsingContext.getTree")["contexts"][0]["context"]
    bidi.cmd("browsingContext.navigate", {"context": ctx, "wait": "complete",
                                          "url": f"{base}/ui/#token={TOKEN}"})
    # the mechanism is drawn, and the frames keep coming
    bidi.wait_for(ctx, "document.getElementById('handle') !== null"
                       " && document.querySelectorAll('#layer-mech line.link').length")
    n0 = bidi.wait_for(ctx, "bb.framesReceived")
    n1 = bidi.wait_for(ctx, f"bb.framesReceived > {n0 + 20} && bb.framesReceived")
    assert n1 > n0 + 20
    page = bidi.evaluate(ctx, """(() => { const f = bb.lastFrame, s = bbFme.instantFme(f);
        return { links: document.querySelectorAll('#layer-mech line.link').length,
                 refs: document.querySelectorAll('#layer-forces line.ref').length,
                 labels: document.querySelectorAll('#layer-forces text.ref-label').length,
                 valid: s.valid, dirs: f.ref_dir_rad, url: location.href,
                 plots: bb.plotDraws,
                 state: document.getElementById('st-state').textContent }; })()""")
    assert page["links"] == 4, page
    assert page["valid"] and page["dirs"] is not None, page
    assert page["refs"] == 8 and page["labels"] == 8, page
    assert page["plots"] > 0 and page["state"] not in ("…", ""), page
    assert "token" not in page["url"], page  # the token left the address bar
    # the pure FME function in Firefox's engine: the Fig. 8 case, all four slipping
    three = bidi.evaluate(ctx, """bbFme.instantFme({ ref_dir_rad: [0, 0.87, 1.75, 2.62],
        allowed_sign: [1, 1, 1, 1], F_d: [0, 1], F_h: [0, -1] }).fmeRegions.length""")
    assert three == 3
    errors = [e["params"] for e in bidi.events
              if e.get("method") == "log.entryAdded" and e["params"].get("level") == "error"]
    assert errors == [], errors
