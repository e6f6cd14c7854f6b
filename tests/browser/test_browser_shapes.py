"""The page's shapes in real headless Chromium: add a circle and a guide from the form, drag
them (the server's values follow), see them drawn, run an experiment on them and read its log;
move a polygon whole by its centre grip and an arc guide's ends by theirs.

Runs against the real bench process and the emulator in lockstep (as test_browser_page.py).
"""

from __future__ import annotations

import io
import math

import httpx
import pandas as pd
from support.browser import ARGS, CHROMIUM, MARKS, rig_factory
from support.service import TOKEN, running_service, wait_for

pytestmark = MARKS
H = {"Authorization": f"Bearer {TOKEN}"}


def _screen(page, x_m: float, y_m: float) -> tuple[float, float]:
    """Page pixels of a world point (the drawing's VIEW: 600 px per metre, to scale)."""
    box = page.locator("#scene").bounding_box()
    k = box["width"] / 600
    return box["x"] + (x_m + 0.30) * 600 * k, box["y"] + (0.4667 - y_m) * 600 * k


def _drag(page, a, b):
    page.mouse.move(*_screen(page, *a))
    page.mouse.down()
    for i in range(1, 9):
        t = i / 8
        page.mouse.move(*_screen(page, a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t))
    page.mouse.up()


def _add(page, kind, x_mm, y_mm, size_mm, stiffness, band_mm=None):
    page.select_option("#shape-form select[name=kind]", kind)
    page.fill("#shape-form input[name=x_mm]", str(x_mm))
    page.fill("#shape-form input[name=y_mm]", str(y_mm))
    page.fill("#shape-form input[name=size_mm]", str(size_mm))
    page.fill("#shape-form input[name=stiffness_n_per_m]", str(stiffness))
    if band_mm is not None:
        page.fill("#shape-form input[name=band_mm]", str(band_mm))
    page.click("#btn-add-shape")


def test_page_places_drags_and_runs_on_shapes(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=20_000)  # shared 2-core machines: generous, not a timing assert
    with running_service(tmp_path / "data", rig_factory()) as (base, app), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.set_default_timeout(30_000)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/ui/#token={TOKEN}")
            expect(page.locator("#st-state")).not_to_have_text("…")
            page.click("#btn-control")
            expect(page.locator("#st-control")).to_have_text("you control the rig")

            _add(page, "circle-outside", 320, 50, 20, 1e5)
            expect(page.locator("#shapes tbody tr")).to_have_count(1)
            _add(page, "guide-polyline", 300, 120, 30, 2e4, band_mm=2)
            expect(page.locator("#shapes tbody tr")).to_have_count(2)
            expect(page.locator("#layer-shapes circle.shape-body.obstacle")).to_have_count(1)
            expect(page.locator("#layer-shapes polyline.guide-band")).to_have_count(1)
            circle, guide = httpx.get(base + "/api/scene/shapes").json()
            assert circle["center_m"] == [0.32, 0.05] and guide["path"]["kind"] == "polyline"
            band_px = float(page.locator("#layer-shapes polyline.guide-band")
                            .get_attribute("stroke-width"))
            assert math.isclose(band_px, 2 * 0.002 * 600, rel_tol=1e-6)  # the band, to scale

            def shape(i):
                return httpx.get(base + "/api/scene/shapes").json()[i]

            # drag the circle's centre 10 mm right and up: the node stays, the server follows
            page.mouse.move(*_screen(page, 0.32, 0.05))
            page.mouse.down()
            grip = page.locator("#layer-shapehandles circle.grip-center").first.element_handle()
            for t in (0.25, 0.5, 0.75, 1.0):
                page.mouse.move(*_screen(page, 0.32 + 0.01 * t, 0.05 + 0.01 * t))
            # mid-drag: the grabbed node is still the one in the drawing, moved with the mouse
            # (the page handles the moves in its own time: wait for the last one to be drawn)
            wait_for(lambda: abs(float(grip.get_attribute("cx")) - (0.33 + 0.30) * 600) < 2.0,
                     timeout_s=20)
            assert grip.evaluate("n => n.isConnected")
            page.mouse.up()
            wait_for(lambda: math.dist(shape(0)["center_m"], (0.33, 0.06)) < 2e-3,
                     timeout_s=30)
            assert shape(0)["radius_m"] == 0.02
            # ... its radius grip out by 5 mm
            _drag(page, (0.33 + 0.02, 0.06), (0.33 + 0.025, 0.06))
            wait_for(lambda: abs(shape(0)["radius_m"] - 0.025) < 2e-3, timeout_s=30)
            # the guide's first point 10 mm down
            _drag(page, (0.27, 0.12), (0.27, 0.11))
            wait_for(lambda: math.dist(shape(1)["path"]["points_m"][0], (0.27, 0.11)) < 2e-3,
                     timeout_s=30)
            assert shape(1)["path"]["points_m"][1] == [0.3, 0.12]
            cx = float(page.locator("#layer-shapes circle.shape-body").get_attribute("cx"))
            assert abs(cx - (shape(0)["center_m"][0] + 0.30) * 600) < 1.0  # redrawn in place

            # run an experiment on the scene: the form's circle hand script, the scene's shapes
            page.select_option("#exp-form select[name=hand]", "circle")
            page.fill("#exp-form input[name=duration_s]", "1.5")
            page.fill("#exp-form input[name=name]", "browser_shapes")
            page.click("#btn-run-now")
            expect(page.locator("#exp-msg")).to_contain_text("queued")
            row = page.locator("#history tbody tr", has_text="browser_shapes")
            expect(row).to_contain_text("completed", timeout=90_000)
            items = httpx.get(base + "/api/experiments", headers=H).json()
            items = items["items"] if isinstance(items, dict) else items
            rec = next(e for e in items if e["name"] == "browser_shapes")
            assert [s["kind"] for s in rec["run_doc"]["shapes"]] == ["circle", "guide"]
            csv = httpx.get(f"{base}/api/experiments/{rec['id']}/log.csv", headers=H,
                            timeout=60)
            assert csv.status_code == 200
            df = pd.read_csv(io.StringIO(csv.text))
            assert len(df) > 1000 and {"fdx_n", "penetration_m"} <= set(df.columns)

            # a polygon moved whole by its centre grip: every vertex shifts, the shape kept
            # (the run's button scrolled the page: the drawing back into view for the mouse)
            page.locator("#scene").evaluate("n => n.scrollIntoView({block: 'start'})")
            _add(page, "polygon-outside", 240, 40, 15, 1e5)
            expect(page.locator("#shapes tbody tr")).to_have_count(3)
            poly0 = shape(2)["vertices_m"]
            c0 = (sum(v[0] for v in poly0) / 4, sum(v[1] for v in poly0) / 4)
            assert math.dist(c0, (0.24, 0.04)) < 1e-4
            _drag(page, c0, (c0[0] + 0.01, c0[1] - 0.005))
            wait_for(lambda: math.dist(shape(2)["vertices_m"][0],
                                       (poly0[0][0] + 0.01, poly0[0][1] - 0.005)) < 2e-3,
                     timeout_s=30)
            poly1 = shape(2)["vertices_m"]
            shift = (poly1[0][0] - poly0[0][0], poly1[0][1] - poly0[0][1])
            for a, b in zip(poly0, poly1, strict=True):
                assert math.isclose(b[0] - a[0], shift[0], abs_tol=1e-9)
                assert math.isclose(b[1] - a[1], shift[1], abs_tol=1e-9)
            # an arc guide (the form's: a full turn from 0 rad) with its end dragged a quarter
            # turn clockwise, then its start a eighth of a turn counter-clockwise
            _add(page, "guide-arc", 300, -80, 30, 2e4, band_mm=1)
            expect(page.locator("#shapes tbody tr")).to_have_count(4)
            arc = shape(3)["path"]
            assert (arc["start_rad"], arc["end_rad"]) == (0.0, 2 * math.pi)
            ctr, r = (0.30, -0.08), 0.03

            def on_arc(a):
                return ctr[0] + r * math.cos(a), ctr[1] + r * math.sin(a)

            _drag(page, on_arc(0.0), on_arc(-math.pi / 2))  # the end grip lies over the start
            wait_for(lambda: abs(shape(3)["path"]["end_rad"] - 1.5 * math.pi) < 0.05,
                     timeout_s=30)
            assert shape(3)["path"]["start_rad"] == 0.0
            _drag(page, on_arc(0.0), on_arc(math.pi / 4))
            wait_for(lambda: abs(shape(3)["path"]["start_rad"] - math.pi / 4) < 0.05,
                     timeout_s=30)
            arc = shape(3)["path"]
            assert abs(arc["end_rad"] - 1.5 * math.pi) < 0.05
            assert arc["radius_m"] == r and arc["center_m"] == list(ctr)
            assert errors == [], errors
        finally:
            browser.close()
