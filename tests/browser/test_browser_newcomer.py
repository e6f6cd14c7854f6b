"""The page as a newcomer uses it, in real headless Chromium (Playwright), against the real bench
process with the emulator in lockstep: drag a wall and find it moved on the server, empty a
stiffness field, double-click Take control, run with Space on a button, press the e-stop key,
read the loop's health and CPU cost in the status bar and the fault panel; and a page with a
wrong token, and one without a token.

Every wait is on a condition in the page or on the server, never on a fixed time.
"""

from __future__ import annotations

import os
import time

import httpx
import pytest
from support.browser import ARGS, CHROMIUM, SHOT_DIR
from support.service import TOKEN, running_service, wait_for

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not os.path.exists(CHROMIUM) and not os.environ.get("CI"),
                                 reason=f"{CHROMIUM} not installed (apt-get install chromium)")]

VIEW_X0, VIEW_Y1, PX_PER_M = -0.30, 0.4667, 600  # web/app.js VIEW


def _lockstep(cfg):
    from dataclasses import replace

    from brakebench.service.app import spawn_bench
    # lockstep: the plant waits for the loop, so a loaded machine cannot fault the link
    return spawn_bench(replace(cfg, emulator_mode="lockstep"))


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with running_service(tmp_path_factory.mktemp("data"), _lockstep) as (base, app):
        yield base, app


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def _screen(page, x_m: float, y_m: float) -> tuple[float, float]:
    box = page.locator("#scene").bounding_box()
    k = box["width"] / 600 * PX_PER_M
    return box["x"] + (x_m - VIEW_X0) * k, box["y"] + (VIEW_Y1 - y_m) * k


def _api(base: str):
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)


class Watched:
    """A page with its uncaught errors (exceptions and promise rejections), 404s and requests."""

    def __init__(self, browser, base: str, fragment: str = f"#token={TOKEN}"):
        self.page = browser.new_page(viewport={"width": 1400, "height": 1000})
        self.page.set_default_timeout(30_000)
        self.errors: list[str] = []
        self.missing: list[str] = []
        self.requests: list[tuple[str, str]] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("response", lambda r: self.missing.append(r.url) if r.status == 404 else None)
        self.page.on("request", lambda r: self.requests.append((r.method, r.url)))
        self.page.goto(f"{base}/ui/{fragment}")

    def count(self, method: str, suffix: str = "") -> int:
        return sum(1 for m, u in self.requests if m == method and u.split("?")[0].endswith(suffix))

    def take_control(self) -> None:
        from playwright.sync_api import expect

        page = self.page
        expect(page.locator("#btn-control")).not_to_have_text("Release")
        expect(page.locator("#st-control")).not_to_have_text("watching")  # first answer in
        page.once("dialog", lambda d: d.accept())  # "Take over?" when another page holds it
        page.click("#btn-control")
        expect(page.locator("#st-control")).to_have_text("you control the rig")


@pytest.fixture
def watched(service, browser):
    from playwright.sync_api import expect

    expect.set_options(timeout=30_000)  # shared machines: generous, and a condition, not a time
    pages: list[Watched] = []

    def make(fragment: str = f"#token={TOKEN}") -> Watched:
        w = Watched(browser, service[0], fragment)
        pages.append(w)
        return w
    yield make
    for w in pages:
        w.page.close()


def _idle(api) -> None:
    """The bench back in idle between tests (a reset after an e-stop, a disarm)."""
    st = api.get("/api/bench").json()
    lease = api.post("/api/control", json={"client": "test", "force": True}).json()["lease"]
    h = {"X-Bench-Lease": lease}
    if st["state"] == "faulted":
        api.post("/api/bench/reset-fault", headers=h)
    elif st["state"] == "armed":
        api.post("/api/bench/disarm", headers=h)
    wait_for(lambda: api.get("/api/bench").json()["state"] == "idle", timeout_s=60)


def _wall(api, point=(0.30, 0.0)) -> dict:
    lease = api.post("/api/control", json={"client": "test", "force": True}).json()["lease"]
    h = {"X-Bench-Lease": lease}
    for w in api.get("/api/walls").json():
        api.delete(f"/api/walls/{w['id']}", headers=h)
    return api.post("/api/walls", headers=h, json={"point_m": list(point), "normal": [-1.0, 0.0],
                                                   "stiffness_n_per_m": 1e4}).json()


def _drag_wall(page, wall, to_m=(0.33, 0.05)) -> dict:
    """Drag the wall's dot to to_m with the mouse; what the page showed, for a failure's message
    (the element under the pointer at the press, whether the page held the rig, the drawing's
    place before and after, the toast)."""
    page.wait_for_function("bb.status !== null")  # the fault panel, if any, is in place
    x, y = _screen(page, *wall["point_m"])
    page.mouse.move(x, y)
    seen = page.evaluate("""([x, y]) => { const e = document.elementFromPoint(x, y);
        return { under: e ? `${e.tagName}.${e.getAttribute("class")}` : null, mine: bb.mine,
                 scene_top: document.getElementById("scene").getBoundingClientRect().top,
                 control: document.getElementById("st-control").textContent }; }""", [x, y])
    page.mouse.down()
    seen["dragging"] = page.evaluate("bb.dragging")
    page.mouse.move(*_screen(page, *to_m), steps=12)
    page.mouse.up()
    seen["scene_top_after"] = page.evaluate(
        "document.getElementById('scene').getBoundingClientRect().top")
    seen["toast"] = page.locator("#toast").inner_text()
    return seen


def test_double_click_take_control_and_buttons_by_state(service, watched):
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        _idle(api)
        lease = api.post("/api/control", json={"client": "test", "force": True}).json()["lease"]
        api.delete("/api/control", headers={"X-Bench-Lease": lease})  # nobody holds the lock
    w = watched()
    page = w.page
    expect(page.locator("#btn-control")).to_have_text("Take control")
    expect(page.locator("#st-state")).to_have_text("idle")
    assert not [u for u in w.missing if "favicon" in u], w.missing  # the icon is served
    page.dblclick("#btn-control")
    expect(page.locator("#st-control")).to_have_text("you control the rig")
    expect(page.locator("#btn-control")).to_have_text("Release")
    assert w.count("POST", "/api/control") == 1  # one press, one request
    # what does not apply is disabled: nothing to disarm, reset or stop while idle
    for sel in ("#btn-disarm", "#btn-reset", "#btn-stop-exp", "#btn-queue-stop"):
        expect(page.locator(sel)).to_be_disabled()
    page.click("#btn-arm")  # the lease the page holds works: no 423 from its own double click
    expect(page.locator("#st-state")).to_have_text("armed")
    expect(page.locator("#btn-disarm")).to_be_enabled()
    page.click("#btn-disarm")
    expect(page.locator("#st-state")).to_have_text("idle")
    assert w.errors == [], w.errors


def test_drag_a_wall_moves_it_on_the_server(service, watched):
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        wall = _wall(api)
        w = watched()
        page = w.page
        w.take_control()
        expect(page.locator("#walls tbody tr")).to_have_count(1)
        seen = _drag_wall(page, wall)
        moved = wait_for(lambda: (x := api.get(f"/api/walls/{wall['id']}").json())
                         ["point_m"] != wall["point_m"] and x, timeout_s=30, what=seen)
        # the wall is the line through its point: the point moved onto the line through the drop
        # (along the line it may sit anywhere the last pointer event left it)
        n = wall["normal"]
        off = (moved["point_m"][0] - 0.33) * n[0] + (moved["point_m"][1] - 0.05) * n[1]
        assert abs(off) < 0.003 * (n[0] ** 2 + n[1] ** 2) ** 0.5, moved
        assert moved["normal"] == wall["normal"]
        # the bench runs the moved wall, and the page's drag has ended (refreshes resume)
        wait_for(lambda: abs(api.get("/api/bench").json()["walls"][0]["point_m"][0] - 0.33)
                 < 0.003, timeout_s=30)
        page.wait_for_function("bb.dragging === false")
        expect(page.locator("#walls tbody tr td").nth(1)).to_contain_text("330")
        assert w.errors == [], w.errors


def test_status_text_never_moves_the_drawing(service, watched):
    """The status bar keeps one line whatever it says (long health reasons, a throttle note, an
    experiment's name): a wrapping bar moved the drawing down under the pointer between the aim
    and the press, and a drag then missed the wall's dot. (The fault panel, below the bar,
    appears with a fault: that move is meant.)"""
    w = watched()
    page = w.page
    page.wait_for_function("bb.status !== null")
    seen = page.evaluate("""() => {
        const r = (id) => document.getElementById(id).getBoundingClientRect();
        const box = () => ({ bar: r("statusbar").height, scene: r("scene").top });
        const s = bb.status, before = box(), out = { before };
        const long = { ...s, state: "armed", faults: [], fault: null,
            loop: { ...(s.loop || {}), health: "failing", health_reasons: [
                "28.0 % of deadlines skipped", "lateness p99 1500 µs (> 200 µs)",
                "no link to the rig", "compute p99 900 µs", "overruns 12.5 %"] },
            realtime: { throttled: true,
                        throttle_note: "RT throttling: the loop thread waited ".repeat(3) },
            experiment: { id: "a-very-long-experiment-name-".repeat(4), progress: 0.5 } };
        showStatus(long);
        out.long = box();
        showStatus({ ...long, state: "faulted",
                     fault: "amplifier fault bits 0x1 (watchdog) ".repeat(4) });
        out.faulted = box();
        out.health = document.getElementById("st-health").textContent;
        showStatus(s);
        return out; }""")
    assert seen["long"] == seen["before"], seen
    assert seen["faulted"]["bar"] == seen["before"]["bar"], seen
    assert "overruns 12.5 %" in seen["health"]  # all of it still there (cut only on screen)
    assert w.errors == [], w.errors


def test_a_stale_control_answer_does_not_drop_the_lease_just_taken(service, watched):
    """The page polls GET /api/control. An answer to a poll sent before *Take over* (the rig
    held by another client then) that arrives after the page took the lease must not drop
    it: the page then said "controlled by test" and refused a drag ("Press Take control
    first") though the service had given it the lease."""
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        wall = _wall(api)  # "test" holds the rig
        w = watched()
        page = w.page
        expect(page.locator("#st-control")).to_have_text("controlled by test")
        # hold back the answer to the next poll of GET /api/control (fetched now, delivered
        # when the test says)
        page.evaluate("""() => {
            const orig = window.fetch;
            let release;
            const gate = new Promise((r) => { release = r; });
            window.__release = release;
            window.__held = 0;
            window.fetch = (url, opts) => {
                const get = !opts || !opts.method || opts.method === "GET";
                if (window.__held === 0 && get && String(url).endsWith("/api/control")) {
                    window.__held = 1;
                    return orig(url, opts).then((r) => {
                        window.__held = 2;
                        return gate.then(() => r);
                    });
                }
                return orig(url, opts);
            };
        }""")
        page.wait_for_function("window.__held === 2")  # the poll's answer: held by "test"
        page.once("dialog", lambda d: d.accept())
        page.click("#btn-control")
        expect(page.locator("#st-control")).to_have_text("you control the rig")
        # the stale answer arrives now; the poller asks again only once it has handled it
        with page.expect_request(lambda r: r.method == "GET" and r.url.endswith("/api/control"),
                                 timeout=60_000):
            page.evaluate("window.__release()")
        expect(page.locator("#st-control")).to_have_text("you control the rig")
        assert page.evaluate("bb.lease") is not None
        seen = _drag_wall(page, wall)
        wait_for(lambda: api.get(f"/api/walls/{wall['id']}").json()["point_m"]
                 != wall["point_m"], timeout_s=30, what=seen)
        assert w.errors == [], w.errors


def test_empty_or_zero_stiffness_is_refused_in_the_page(service, watched):
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        wall = _wall(api)
        w = watched()
        page = w.page
        w.take_control()
        k = page.locator("#walls input.stiffness")
        expect(k).to_have_value("10000")
        for bad in ("", "0"):
            n_patch = w.count("PATCH")
            k.fill(bad)
            k.press("Tab")
            expect(page.locator("#toast")).to_contain_text("above 0")
            expect(k).to_have_value("10000")
            assert w.count("PATCH") == n_patch  # nothing sent
        assert api.get(f"/api/walls/{wall['id']}").json()["stiffness_n_per_m"] == 1e4
        k.fill("20000")
        k.press("Tab")
        wait_for(lambda: api.get(f"/api/walls/{wall['id']}").json()["stiffness_n_per_m"] == 2e4)
        assert w.errors == [], w.errors


def test_the_page_takes_its_stiffness_limit_from_the_api_and_none_before(service, watched):
    """The limit is /api/info's (control/model/limits.py, lowered by a design or profile); the
    page has no copy of it: without it the stiffness field and the wall button refuse."""
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        kmax = api.get("/api/info").json()["limits"]["wall_stiffness_max_n_per_m"]
        wall = _wall(api)
        w = watched()
        page = w.page
        w.take_control()
        k = page.locator("#walls input.stiffness")
        expect(k).to_have_value("10000")
        expect(k).to_have_attribute("max", f"{kmax:.0f}")
        n_patch = w.count("PATCH")
        k.fill(f"{2 * kmax:.0f}")
        k.press("Tab")
        expect(page.locator("#toast")).to_contain_text("at most 1e+8 N/m")
        expect(k).to_have_value("10000")
        # the limits not (yet) loaded: nothing is taken, and the page says why
        page.evaluate("bb.info = {...bb.info, limits: undefined}; drawWalls();")
        k.fill("20000")
        k.press("Tab")
        expect(page.locator("#toast")).to_contain_text("still loading")
        expect(k).to_have_value("10000")
        page.click("#btn-add-wall")
        expect(page.locator("#toast")).to_contain_text("still loading")
        assert page.evaluate("bb.placing") is False
        assert w.count("PATCH") == n_patch  # nothing sent
        assert api.get(f"/api/walls/{wall['id']}").json()["stiffness_n_per_m"] == 1e4
        assert w.errors == [], w.errors


def test_space_runs_one_experiment_and_validating_shows(service, watched):
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        _idle(api)
        _wall(api)
        before = len(api.get("/api/experiments").json())
        w = watched()
        page = w.page
        w.take_control()
        page.fill("#exp-form input[name=duration_s]", "1")
        page.fill("#exp-form input[name=name]", "space_run")
        page.click("#btn-form-json")
        # Space on the focused "Queue and run now" runs one experiment; Space again, once it
        # has completed, starts none (the press leaves the button)
        page.focus("#btn-run-now")
        page.keyboard.press("Space")
        expect(page.locator("#exp-msg")).to_contain_text("queued")
        row = page.locator("#history tbody tr", has_text="space_run")
        expect(row).to_contain_text("completed", timeout=90_000)
        page.keyboard.press("Space")
        page.evaluate("() => api('GET', '/api/info')")  # answered after anything Space sent
        assert w.count("POST", "/api/experiments") == 1
        # a pending validation says so at once (read in the same step as the click)
        shown = page.evaluate("""() => { document.getElementById('btn-validate').click();
            return document.getElementById('exp-msg').textContent; }""")
        assert shown == "validating…", shown
        expect(page.locator("#exp-msg")).to_have_text("valid")
        assert w.count("POST", "/api/experiments") == 1
        names = [e["name"] for e in api.get("/api/experiments").json()]
        assert len(names) == before + 1 and names[0] == "space_run", names
        expect(row.locator("td.ctl")).to_contain_text("coercive")  # History: the controller
        expect(row).to_contain_text("of 1.0 s")  # and the duration asked for
        assert w.errors == [], w.errors


def test_status_bar_shows_health_and_cpu_of_service_bench_and_emulator(service, watched):
    base, app = service
    w = watched()
    page = w.page
    page.wait_for_function("document.getElementById('st-cpu').textContent !== '–'")
    with _api(base) as api:
        st = api.get("/api/bench").json()
    assert {"service", "bench", "emulator"} <= set(st["cost"]["cpu_pct"]), st["cost"]
    # One evaluation reads the status and what the bar shows of it: a status poll (every ~2 s)
    # lands between two separate reads, and a loaded host's health changes from poll to poll.
    seen = page.evaluate(
        """() => ({health: bb.status.loop.health, reasons: bb.status.loop.health_reasons,
                   loop: document.getElementById('st-loop').className,
                   badge: document.getElementById('st-health').className,
                   text: document.getElementById('st-health').textContent})"""
    )
    health = seen["health"]
    assert health in ("ok", "degraded", "failing"), seen
    assert seen["loop"] == f"loop health-{health}", seen
    assert seen["badge"] == f"health health-{health}", seen
    assert seen["text"].startswith(health), seen
    assert "service" in page.get_attribute("#st-cpu-wrap", "title")
    if SHOT_DIR:
        page.screenshot(path=str(SHOT_DIR / "newcomer_status.png"))
    assert w.errors == [], w.errors


def test_a_refused_click_is_a_toast_in_the_users_words(service, watched):
    """A click the server refuses (423: a stale lease) ends as a toast saying what to do, not
    as an uncaught promise rejection; taking over again recovers."""
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        _idle(api)
    w = watched()
    page = w.page
    w.take_control()
    expect(page.locator("#btn-arm")).to_be_enabled()
    page.evaluate("bb.lease = 'stale-lease'")
    page.click("#btn-arm")
    expect(page.locator("#toast")).to_contain_text("Take")
    assert "/api/" not in page.locator("#toast").inner_text()
    expect(page.locator("#btn-control")).to_have_text("Take over")
    w.take_control()
    assert w.errors == [], w.errors


def test_escape_is_the_estop_key(service, watched):
    from playwright.sync_api import expect

    base, app = service
    with _api(base) as api:
        _idle(api)
        w = watched()
        page = w.page
        w.take_control()
        page.locator("#exp-json").click()  # from inside a text field too
        page.keyboard.press("Escape")
        expect(page.locator("#st-state")).to_have_text("faulted")
        assert "e-stop" in api.get("/api/bench").json()["fault"]
        # the fault panel names it; what a faulted bench would refuse is disabled
        expect(page.locator("#fault-panel")).to_be_visible()
        expect(page.locator("#fault-now")).to_contain_text("e-stop")
        expect(page.locator("#fault-list li").first).to_contain_text("e-stop")
        for sel in ("#btn-queue-start", "#btn-run-now", "#btn-arm"):
            expect(page.locator(sel)).to_be_disabled()
        if SHOT_DIR:
            page.screenshot(path=str(SHOT_DIR / "newcomer_faulted.png"), full_page=True)
        page.click("#btn-reset")
        expect(page.locator("#st-state")).to_have_text("idle")
        assert w.errors == [], w.errors


def test_wrong_token_says_so_and_stops_retrying(service, browser):
    from playwright.sync_api import expect

    base, app = service
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    sockets: list[str] = []
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("websocket", lambda ws: sockets.append(ws.url))
    try:
        page.goto(f"{base}/ui/#token=wrong-token-123")
        expect(page.locator("#telemetry-info")).to_contain_text("invalid token", timeout=30_000)
        # the page keeps polling the open status (every 2 s without telemetry): after three more
        # polls it has still opened no second WebSocket
        for _ in range(3):
            page.wait_for_event("request", lambda r: r.url.endswith("/api/bench"), timeout=60_000)
        assert len(sockets) == 1, sockets
        # no made-up pose: the drawing says there is none
        assert page.locator("#handle").count() == 0
        expect(page.locator("#no-pose")).to_contain_text("invalid token")
        expect(page.locator("#token")).to_have_class("bad")
        if SHOT_DIR:
            page.screenshot(path=str(SHOT_DIR / "wrong_token.png"))
        assert errors == [], errors
    finally:
        page.close()


def test_without_a_token_no_pose_and_the_status_bar_never_mixes_health(service, browser):
    from playwright.sync_api import expect

    base, app = service
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"{base}/ui/")
        expect(page.locator("#st-state")).not_to_have_text("…")
        expect(page.locator("#no-pose")).to_contain_text("enter the access token")
        assert page.locator("#handle").count() == 0
        # a failing, throttled, idle, faulted bench as the status bar and fault panel show it
        # (set and read in one synchronous step: no poll can come between)
        shown = page.evaluate("""() => { showStatus({
            state: "faulted", fault: "WATCHDOG: rig watchdog expired",
            reset_blocker: "no link to the rig: last reply 900 ms ago",
            faults: [[1765880000.0, "idle", "link lost while idle: timeout", "warning"],
                     [1765880000.5, "idle", "WATCHDOG: rig watchdog expired", "fault"]],
            loop: { achieved_hz: 199.6, rate_hz: 1000, rate_hz_now: 200, overruns: 3,
                    lateness_us: { p50: 10, p99: 1500, p999: 2000 }, health: "failing",
                    health_reasons: ["28.0 % of deadlines skipped", "no link to the rig"] },
            cost: { cpu_pct: { service: 3.5, bench: 20.0, emulator: 6.5 }, total_cpu_pct: 30.0 },
            realtime: { throttled: true, throttle_note: "RT throttling: the loop thread waited" },
            rig: { kind: "emulator" } });
            const t = (id) => document.getElementById(id).textContent;
            const c = (id) => getComputedStyle(document.getElementById(id)).color;
            return { rate: t("st-rate"), note: t("st-rate-note"), health: t("st-health"),
                     cls: document.getElementById("st-loop").className, cpu: t("st-cpu"),
                     thr: t("st-throttle"), blocker: t("fault-blocker"), now: t("fault-now"),
                     list: [...document.querySelectorAll("#fault-list > li")]
                       .map(li => li.textContent),
                     rateColor: c("st-rate"), lateColor: c("st-late"),
                     cpuTitle: document.getElementById("st-cpu-wrap").title }; }""")
        assert shown["rate"] == "200" and "idle" in shown["note"], shown
        assert shown["cls"] == "loop health-failing"
        assert shown["health"] == "failing: 28.0 % of deadlines skipped; no link to the rig"
        assert shown["rateColor"] == shown["lateColor"] != "rgb(255, 255, 255)", shown
        assert shown["cpu"] == "30" and "service 3.5" in shown["cpuTitle"]
        assert shown["thr"].startswith("RT throttling")
        assert "no link to the rig" in shown["blocker"] and "WATCHDOG" in shown["now"]
        assert len(shown["list"]) == 1 and "WATCHDOG" in shown["list"][0]
        assert "link lost while idle: timeout" in shown["list"][0]  # its cause, under it
        if SHOT_DIR:
            page.screenshot(path=str(SHOT_DIR / "status_failing.png"))
        # the drawing: no "-0" on an axis; the handle's trail starts afresh per experiment;
        # the reference-force labels are drawn above the links
        drawing = page.evaluate("""() => {
            const labels = [...document.querySelectorAll('#layer-grid text')]
              .map(t => t.textContent);
            bb.pathPts = [[0.3, 0], [0.31, 0]];
            showStatus({ ...bb.status, state: "running",
                         experiment: { id: "e-next", progress: 0 } });
            const layers = [...document.querySelectorAll('#scene > g')].map(g => g.id);
            return { labels, trail: bb.pathPts.length, layers }; }""")
        assert "-0" not in drawing["labels"] and "0" in drawing["labels"], drawing["labels"]
        assert drawing["trail"] == 0
        assert drawing["layers"].index("layer-forces") > drawing["layers"].index("layer-mech")
        assert errors == [], errors
    finally:
        page.close()


def test_polling_keeps_one_request_in_flight_while_the_service_hangs(service, watched):
    """While the service does not answer /api/queue, the page waits for that answer before it
    asks again (and backs off), instead of piling up a request every second."""
    w = watched()
    page = w.page
    page.wait_for_function("bb.started === true")  # the pollers run
    hung: list = []
    page.route("**/api/queue", lambda route: hung.append(route))  # never answered
    try:
        # other polls go on meanwhile: three more rounds of /api/control (every 2 s)
        for _ in range(3):
            page.wait_for_event("request", lambda r: r.url.endswith("/api/control"),
                                timeout=60_000)
        assert len(hung) == 1, len(hung)
        # count the page's next /api/queue requests from here on (in the page: none is missed)
        page.evaluate("""() => { const f = window.fetch; window.queueAsks = 0;
            window.fetch = (u, o) => { if (String(u).endsWith('/api/queue')) window.queueAsks++;
                                       return f(u, o); }; }""")
    finally:
        for r in hung:
            r.abort()
        page.unroute("**/api/queue")
    # a failed poll is retried later, not dropped (the next one goes to the service again)
    page.wait_for_function("window.queueAsks > 0", timeout=60_000)
    assert w.errors == [], w.errors


def test_polls_leave_the_history_queue_and_walls_alone_while_nothing_changes(service, watched):
    """The page polls the queue and History every second and the walls every two. A poll whose
    answer did not change rebuilds nothing: a rebuilt row takes away the link or button under a
    press (the click is lost) and the stiffness field being typed in (the focus is lost)."""
    base, app = service
    with _api(base) as api:
        _idle(api)
        lease = api.post("/api/control", json={"client": "test", "force": True}).json()["lease"]
        h = {"X-Bench-Lease": lease}
        api.post("/api/queue/stop", headers=h)
        _wall(api)
        done = api.post("/api/experiments", headers=h, json={"name": "kept_done",
                                                             "duration_s": 0.5}).json()["id"]
        api.post(f"/api/experiments/{done}/cancel", headers=h).raise_for_status()  # History
        api.post("/api/experiments", headers=h, json={"name": "kept_queued", "duration_s": 0.5})
    w = watched()
    page = w.page
    w.take_control()  # the stiffness fields are enabled only for the page that holds the rig
    page.wait_for_function("""() => document.querySelector('#history tbody tr') &&
        document.querySelector('#queue li') && document.querySelector('#walls tbody tr')""")
    page.evaluate("""() => document.querySelectorAll(
        '#history tbody tr, #queue li, #walls tbody tr')
        .forEach((e) => { e.dataset.kept = '1'; })""")
    builds = page.evaluate("[bb.historyBuilds, bb.queueBuilds]")
    n = (w.count("GET", "/api/experiments"), w.count("GET", "/api/queue"),
         w.count("GET", "/api/walls"))
    page.locator("#walls input.stiffness").first.focus()
    assert page.evaluate("document.activeElement.className") == "stiffness"
    # three more polls of each list answered (a poll asks again once it has handled the last);
    # the page's waits deliver its request events, a plain sleep would not
    t_end = time.monotonic() + 60
    while not (w.count("GET", "/api/experiments") >= n[0] + 4
               and w.count("GET", "/api/queue") >= n[1] + 4
               and w.count("GET", "/api/walls") >= n[2] + 4):
        assert time.monotonic() < t_end, f"the polls stopped: {w.requests[-6:]}"
        page.wait_for_timeout(100)
    seen = page.evaluate("""() => ({
        builds: [bb.historyBuilds, bb.queueBuilds],
        fresh: [...document.querySelectorAll('#history tbody tr, #queue li, #walls tbody tr')]
          .filter((e) => e.dataset.kept !== '1').map((e) => e.outerHTML.slice(0, 80)),
        focused: document.activeElement && document.activeElement.className })""")
    assert seen["builds"] == builds, seen
    assert seen["fresh"] == [], seen
    assert seen["focused"] == "stiffness", seen
    # a change is still shown: the queued experiment cancelled leaves the queue for History
    with _api(base) as api:
        lease = api.post("/api/control", json={"client": "test", "force": True}).json()["lease"]
        for e in api.get("/api/queue").json()["items"]:
            api.post(f"/api/experiments/{e['id']}/cancel", headers={"X-Bench-Lease": lease})
    page.wait_for_function("""() => !document.querySelector('#queue li') &&
        [...document.querySelectorAll('#history tbody tr')].length >= 2""")
    assert w.errors == [], w.errors
