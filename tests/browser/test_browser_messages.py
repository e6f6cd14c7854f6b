"""What the page says, in real headless Chromium against a real ``brakebench serve``: no
success toast for a no-op (a full circle's end dragged on, Start queue with nothing queued), a
field named once and as the service spells it, the body named when the document is not an
object, buttons disabled until the first status, a malformed file a local parse error, an
emptied duration left out of the document (never sent as 0).
"""

from __future__ import annotations

import math
import os

import pytest
from support.browser import ARGS, CHROMIUM
from support.serve_process import ServeProcess

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} not installed")]

BUTTONS = ("btn-control", "btn-arm", "btn-disarm", "btn-reset", "btn-stop-exp", "btn-add-wall",
           "btn-add-shape", "btn-queue-start", "btn-queue-stop", "btn-replay", "btn-validate",
           "btn-queue-add", "btn-run-now")


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = ServeProcess(tmp_path_factory.mktemp("msg") / "data")
    s.c.delete("/api/control").raise_for_status()  # the page takes it
    yield s
    s.stop()


@pytest.fixture()
def browser():
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=30_000)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def _open(browser, serve, control=True):
    from playwright.sync_api import expect

    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.errors = []
    page.sent = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.on("request", lambda r: page.sent.append(f"{r.method} {r.url.split('/', 3)[-1]}"))
    page.goto(f"{serve.base}/ui/#token={serve.token}")
    expect(page.locator("#st-state")).to_have_text("idle")
    page.wait_for_function("window.bb && window.bb.started === true")
    if control:
        page.click("#btn-control")
        expect(page.locator("#st-control")).to_have_text("you control the rig")
    return page


def test_buttons_start_disabled_until_the_first_status(serve, browser):
    page = browser.new_page()
    page.route("**/*.js", lambda route: route.abort())  # the HTML alone: no status arrives
    page.goto(f"{serve.base}/ui/")
    enabled = page.evaluate(
        "(ids) => ids.filter((id) => !document.getElementById(id).disabled)", list(BUTTONS))
    assert enabled == []
    assert page.evaluate("document.getElementById('btn-estop').disabled") is False
    page.close()


def test_no_success_toast_for_a_no_op(serve, browser):
    from playwright.sync_api import expect

    page = _open(browser, serve)
    try:
        # Start queue with nothing queued: it says so
        page.click("#btn-queue-start")
        expect(page.locator("#toast")).to_contain_text("the queue is empty")
        assert "started" not in page.locator("#toast").inner_text().replace("nothing started", "")
        page.click("#btn-queue-stop")
        expect(page.locator("#queue-state")).to_have_text("(stopped)")

        # a full circle's end dragged on: unchanged, nothing sent, no "changed"
        sid = page.evaluate("(doc) => api('POST', '/api/scene/shapes', doc).then((r) => r.id)", {
            "kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 1e5,
            "path": {"kind": "arc", "center_m": [0.32, 0.05], "radius_m": 0.03,
                     "start_rad": 0, "end_rad": 2 * math.pi}})
        page.evaluate("() => loadShapes()")
        n_sent = len(page.sent)
        page.wait_for_function("(id) => (window.bb.shapes || []).some((s) => s.id === id)", arg=sid)
        page.evaluate("() => { const t = document.getElementById('toast'); t.textContent = ''; }")
        end = page.locator(f'circle.grip-end[data-shape="{sid}"]')
        end.scroll_into_view_if_needed()
        box = end.bounding_box()
        k = page.locator("#scene").bounding_box()["width"] / 600
        x0, y0 = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(x0, y0)
        page.mouse.down()
        for i in range(1, 9):  # counter-clockwise on along the circle, about 0.5 rad
            a = 0.5 * i / 8
            r = 0.03 * 600 * k  # the radius in page pixels
            page.mouse.move(x0 - r * (1 - math.cos(a)), y0 - r * math.sin(a))
        page.mouse.up()
        expect(page.locator("#toast")).to_contain_text("unchanged")
        assert "changed" not in page.locator("#toast").inner_text().replace("unchanged", "")
        assert not any(s.startswith("PATCH") for s in page.sent[n_sent:]), page.sent[n_sent:]
        p = serve.c.get("/api/scene/shapes").json()
        path = next(s for s in p if s["id"] == sid)["path"]
        assert path["end_rad"] - path["start_rad"] == pytest.approx(2 * math.pi)
        page.evaluate("(id) => api('DELETE', `/api/scene/shapes/${id}`)", sid)
        assert page.errors == []
    finally:
        page.close()


def test_field_names_once_and_as_spelt_and_the_body_named(serve, browser):
    from playwright.sync_api import expect

    page = _open(browser, serve)
    try:
        msg = page.locator("#exp-msg")
        page.fill("#exp-json", '{"name": "   "}')
        page.click("#btn-validate")
        expect(msg).to_have_text("name: must not be blank")  # once, not "… (name)"

        page.fill("#exp-json", "[]")
        page.click("#btn-validate")
        expect(msg).to_contain_text("body: ")
        assert "()" not in msg.inner_text()

        # a toast keeps the field as the service spells it: center_m, not Center_m
        page.select_option("#shape-form select[name=kind]", "circle-outside")
        page.fill("#shape-form input[name=x_mm]", "5000")
        page.click("#btn-add-shape")
        expect(page.locator("#toast")).to_contain_text("center_m:")
        assert "Center_m" not in page.locator("#toast").inner_text()
        assert page.errors == []
    finally:
        page.close()


def test_a_malformed_file_is_a_local_parse_error(serve, browser):
    from playwright.sync_api import expect

    page = _open(browser, serve, control=False)
    try:
        page.set_input_files("#exp-file", files=[{
            "name": "bad.json", "mimeType": "application/json", "buffer": b'{"name": "x",,}'}])
        expect(page.locator("#exp-msg")).to_have_text("loaded bad.json")
        n = len(page.sent)
        page.click("#btn-validate")
        msg = page.locator("#exp-msg")
        expect(msg).to_contain_text("not valid JSON")
        assert "does not answer" not in msg.inner_text()
        assert "nothing was sent" in msg.inner_text()
        assert not any("experiments/validate" in s for s in page.sent[n:]), page.sent[n:]
    finally:
        page.close()


def test_an_emptied_duration_is_left_out_not_zero(serve, browser):
    from playwright.sync_api import expect

    page = _open(browser, serve, control=False)
    try:
        page.select_option("#exp-form select[name=hand]", "none")
        page.uncheck("#exp-form input[name=scene_walls]")
        page.fill("#exp-form input[name=duration_s]", "")
        page.click("#btn-form-json")
        doc = page.evaluate("JSON.parse(document.getElementById('exp-json').value)")
        assert "duration_s" not in doc, doc
        page.click("#btn-validate")
        expect(page.locator("#exp-msg")).to_contain_text("duration_s: missing")
    finally:
        page.close()
