"""The page's instantaneous passive FME (web/fme.js ``bbFme.instantFme``: frame → shapes), run
in real headless Chromium on known inputs and checked against the paper's rules and against the
loop's own pseudo-friction-cone test; then drawn by the page and looked at.

The pure function needs no service (the script alone is loaded into a blank page); the drawing
test serves the page with the test fake of the bench and draws a synthetic frame.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from brakebench.control.passive import ControlParams, in_pseudo_friction_cone
from scipy.optimize import nnls
from support.fakebench import FakeBench
from support.service import running_service

from brakebench import web

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
SHOT_DIR = Path(os.environ["BRAKEBENCH_SCREENSHOTS"]) if os.environ.get(
    "BRAKEBENCH_SCREENSHOTS") else None

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not os.path.exists(CHROMIUM) and not os.environ.get("CI"),
                                 reason=f"{CHROMIUM} not installed (apt-get install chromium)")]

TWO_PI = 2 * math.pi


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture()
def fme(browser):
    """A blank page with web/fme.js loaded; call ``fme(js_expression_of_bbFme, arg)``."""
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.add_script_tag(path=str(web.directory() / "fme.js"))
    yield lambda expr, arg=None: page.evaluate(expr, arg)
    page.close()
    assert errors == [], errors


def frame(dirs, signs, fd=(0.0, 0.0), fh=(0.0, 0.0), pfc=False):
    return {"ref_dir_rad": list(dirs), "allowed_sign": list(signs), "F_d": list(fd),
            "F_h": list(fh), "F_disp": [0.0, 0.0], "pfc": pfc}


def slip_signs(dirs, v):
    """Eq. (1a) for a handle moving at v: brake i turns at ω_i = W_iᵀ v, may only oppose it."""
    return [-1 if math.cos(a) * v[0] + math.sin(a) * v[1] > 0 else 1 for a in dirs]


def in_sector(ang, start, size):
    return (ang - start) % TWO_PI <= size + 1e-9


def test_all_four_slipping_spans_three_adjacent_regions(fme):
    # the paper's Fig. 8 case: four directions, all brakes slipping with the handle moving at v
    rng = np.random.default_rng(5)
    cases = []
    for _ in range(120):
        dirs = rng.uniform(-math.pi, math.pi, 4)
        v = rng.normal(size=2)
        cases.append(frame(dirs, slip_signs(dirs, v)))
        cases[-1]["v"] = v.tolist()
    out = fme("cs => cs.map(c => bbFme.instantFme(c))", cases)
    for c, o in zip(cases, out, strict=True):
        assert o["valid"] and o["fme"]["kind"] == "cone"
        assert len(o["regions"]) == 8
        assert len(o["fmeRegions"]) == 3
        # adjacent: consecutive region indices (mod 8)
        first = o["fmeRegions"][0]
        idx = sorted((j - first) % 8 for j in o["fmeRegions"])
        assert idx in ([0, 1, 2], [0, 6, 7], [0, 1, 7]), o["fmeRegions"]
        # every available force opposes the motion: the cone lies in F·v ≤ 0
        avail = [r for r in o["refs"] if r["available"]]
        assert len(avail) == 4
        for r in avail:
            assert math.cos(r["angle_rad"]) * c["v"][0] + math.sin(r["angle_rad"]) * c["v"][1] < 0
        assert o["fme"]["size_rad"] < math.pi
    # one worked example, by hand: W_i at 0°, 50°, 100°, 150°, moving along −y
    dirs = [math.radians(a) for a in (0, 50, 100, 150)]
    o = fme("c => bbFme.instantFme(c)", frame(dirs, slip_signs(dirs, (0.0, -1.0))))
    # ω_i = W_i·v = −sin: brakes 2, 3, 4 turn negative → + allowed; brake 1 (0°) does not turn
    # with sin 0 = 0 → treated as ≤ 0 → + allowed too: R1+, R2+, R3+, R4+ (0°..150°)
    assert [r["label"] for r in o["refs"] if r["available"]] == ["R1+", "R2+", "R3+", "R4+"]
    assert math.isclose(o["fme"]["start_rad"], 0.0, abs_tol=1e-9)
    assert math.isclose(o["fme"]["size_rad"], math.radians(150), abs_tol=1e-9)
    assert [(o["regions"][j]["from"], o["regions"][j]["to"]) for j in o["fmeRegions"]] == [
        ("R1+", "R2+"), ("R2+", "R3+"), ("R3+", "R4+")]


def test_spanned_cone_matches_nonnegative_combinations(fme):
    # brute force: d is in the cone of the available forces ⇔ NNLS reaches d with no residual
    rng = np.random.default_rng(11)
    cases = []
    for _ in range(100):
        dirs = rng.uniform(-math.pi, math.pi, 4)
        signs = rng.integers(-1, 2, 4).tolist()
        cases.append(frame(dirs, signs))
    # the edge cases by construction: a sticking, unpushed brake (both ±W_i) with the others on
    # one side (a half-plane) or on both sides (everything); one brake only (a line); none
    cases.append(frame([0.0, 0.5, 1.0, 2.0], [0, 1, 1, 1]))
    cases.append(frame([0.0, 0.5, 1.0, 2.0], [0, 1, -1, 1]))
    cases.append(frame([0.3, 0.5, 1.0, 2.0], [0, 1, 1, 1]))
    out = fme("cs => cs.map(c => bbFme.instantFme(c))", cases)
    kinds = [o["fme"]["kind"] for o in out]
    assert kinds[-3:] == ["halfplane", "plane", "halfplane"]
    assert {"cone", "plane"} <= set(kinds)
    for c, o in zip(cases, out, strict=True):
        vecs = []
        for a, s in zip(c["ref_dir_rad"], c["allowed_sign"], strict=True):
            for sign in (1, -1):
                if s in (0, sign):
                    vecs.append([sign * math.cos(a), sign * math.sin(a)])
        A = np.array(vecs).T
        k = o["fme"]["kind"]
        for ang in rng.uniform(0, TWO_PI, 24):
            d = np.array([math.cos(ang), math.sin(ang)])
            reach = nnls(A, d)[1] < 1e-7
            if k == "plane":
                js = True
            elif k in ("cone", "halfplane"):
                js = in_sector(ang, o["fme"]["start_rad"], o["fme"]["size_rad"])
            else:
                js = False
            assert js == reach, (c, o["fme"], ang)
        # the regions flagged as FME are exactly those inside the cone
        for r in o["regions"]:
            mid = r["start_rad"] + r["size_rad"] / 2
            d = np.array([math.cos(mid), math.sin(mid)])
            assert r.get("inFme") == (nnls(A, d)[1] < 1e-7)


def test_pseudo_friction_cone_agrees_with_the_loop(fme):
    # the region opposite F_d's, and F_h in it exactly when control.passive says so
    rng = np.random.default_rng(3)
    p = ControlParams()
    cases, want = [], []
    for _ in range(250):
        dirs = rng.uniform(-math.pi, math.pi, 4)
        fd = rng.normal(size=2) * 10
        fh = rng.normal(size=2)
        fh *= rng.uniform(0.2, 30) / np.linalg.norm(fh)
        wx, wy = np.cos(dirs).tolist(), np.sin(dirs).tolist()
        want.append(in_pseudo_friction_cone(wx, wy, fd[0], fd[1], fh[0], fh[1], p))
        cases.append(frame(dirs, [0, 0, 0, 0], fd, fh, pfc=want[-1]))
    out = fme("cs => cs.map(c => bbFme.instantFme(c))", cases)
    assert 10 < sum(want) < 240  # both outcomes are exercised
    for c, o, w in zip(cases, out, want, strict=True):
        assert o["fhInPfc"] == w
        assert o["pfc"] == w  # the frame's flag is passed through for the highlight
        fdr, pfr = o["regions"][o["fdRegion"]], o["regions"][o["pfcRegion"]]
        ad = math.atan2(c["F_d"][1], c["F_d"][0])
        assert in_sector(ad, fdr["start_rad"], fdr["size_rad"])
        # opposite: the same sector turned by π
        assert math.isclose((pfr["start_rad"] - fdr["start_rad"]) % TWO_PI, math.pi, abs_tol=1e-9)
        assert math.isclose(pfr["size_rad"], fdr["size_rad"], abs_tol=1e-9)


def test_singular_pose_and_missing_fields(fme):
    o = fme("c => bbFme.instantFme(c)", {"ref_dir_rad": None, "allowed_sign": [1, 1, 1, 1],
                                          "F_d": [1, 0], "F_h": [0, 2], "F_disp": [0, 0]})
    assert not o["valid"] and o["refs"] == [] and o["fdRegion"] is None
    assert o["arrows"]["F_d"] == [1, 0] and o["arrows"]["F_h"] == [0, 2]
    assert fme("() => bbFme.instantFme(null).valid") is False
    # signs unknown (no telemetry yet): reference forces only, no FME claimed
    o = fme("c => bbFme.instantFme(c)", {"ref_dir_rad": [0, 1, 2, 3]})
    assert o["valid"] and o["fme"]["kind"] == "unknown" and o["fmeRegions"] == []
    assert all(r["available"] is None for r in o["refs"])
    # F_d = 0: no region, no cone
    o = fme("c => bbFme.instantFme(c)", frame([0, 1, 2, 3], [1, 1, 1, 1], fd=(0, 0), fh=(1, 0)))
    assert o["fdRegion"] is None and o["pfcRegion"] is None and not o["fhInPfc"]


def test_page_draws_the_instant(tmp_path, browser):
    """The page draws a known frame: eight reference forces (the four unavailable dashed), the
    FME of three regions, F_d's region, the pseudo friction cone lit when pfc, the arrows."""
    with running_service(tmp_path / "data", lambda cfg: FakeBench(cfg.data_dir)) as (base, _):
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        try:
            page.goto(f"{base}/ui/")  # no token: no telemetry replaces the synthetic frame
            # without telemetry the page draws no pose of its own, only the frames it is given
            page.wait_for_function("bb.info !== null && bb.fme !== null && bb.fme.theta_rad"
                                   " && document.getElementById('no-pose') !== null")
            # the synthetic frame at the pose the page shows, drawn as the page draws frames
            page.evaluate("window.show = f => {"
                          " bb.lastFrame = { ...f, theta_rad: bb.fme.theta_rad }; drawAll(); }")
            dirs = [math.radians(a) for a in (10, 60, 105, 160)]
            v = (0.3, -1.0)
            fd = (0.0, 12.0)
            # F_d at 90° lies in R2+–R3+ (60°..105°); the cone opposite is 240°..285°
            fh = (math.cos(math.radians(260)) * 6, math.sin(math.radians(260)) * 6)
            f = frame(dirs, slip_signs(dirs, v), fd, fh, pfc=True)
            f["F_disp"] = [1.0, 9.0]
            drawn = page.evaluate("""f => { show(f);
                const q = (s) => document.querySelectorAll('#layer-forces ' + s);
                return { refOn: q('line.ref:not(.off)').length, refOff: q('line.ref.off').length,
                         labels: [...q('text.ref-label')].map(t => t.textContent),
                         fme: q('#fme-area').length, fdRegion: q('#fd-region').length,
                         pfc: document.getElementById('pfc-area').getAttribute('class'),
                         fd: q('line.fd').length, fh: q('line.fh').length,
                         fdisp: q('line.fdisp').length,
                         info: document.getElementById('fme-info').textContent }; }""", f)
            assert drawn["refOn"] == 4 and drawn["refOff"] == 4
            assert sorted(drawn["labels"]) == sorted(
                ["R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-"])
            assert drawn["fme"] == 1 and drawn["fdRegion"] == 1
            assert drawn["pfc"] == "pfc on"
            assert drawn["fd"] == drawn["fh"] == drawn["fdisp"] == 1
            assert "3 regions" in drawn["info"] and "F_d in R2+–R3+" in drawn["info"]
            assert "pseudo friction cone" in drawn["info"]
            if SHOT_DIR:
                page.locator("#scene-panel").screenshot(path=str(SHOT_DIR / "fme_pfc.png"))
            # not in the cone: drawn, not lit; a whole-plane FME (all brakes sticking): a disc
            f.update(pfc=False, allowed_sign=[0, 0, 0, 0])
            drawn = page.evaluate("""f => { show(f);
                const a = document.getElementById('fme-area');
                return [document.getElementById('pfc-area').getAttribute('class'), a.tagName,
                        document.querySelectorAll('#layer-forces line.ref.off').length]; }""", f)
            assert drawn == ["pfc", "circle", 0]
            if SHOT_DIR:
                page.locator("#scene-panel").screenshot(path=str(SHOT_DIR / "fme_stick.png"))
            # a singular pose: only the arrows
            f["ref_dir_rad"] = None
            n = page.evaluate("""f => { show(f);
                return [document.querySelectorAll('#layer-forces line.ref').length,
                        document.querySelectorAll('#layer-forces line.fd').length]; }""", f)
            assert n == [0, 1]
        finally:
            page.close()
    assert errors == [], errors
