"""Control leases that lapse: a lease nobody renews frees the lock; the page
renews its own and gives it back when its tab closes; the docs' curl and Python examples give
back what they take and work as pasted.

Real service with the real bench process (lockstep emulator) for the page; real ``brakebench
serve`` for the docs' examples. Every wait is on a condition, never on a fixed time.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from support.browser import ARGS, CHROMIUM
from support.serve_process import ServeProcess
from support.service import TOKEN, running_service, wait_for

ROOT = Path(__file__).resolve().parents[2]


def _lockstep(cfg):
    from dataclasses import replace

    from brakebench.service.app import spawn_bench
    return spawn_bench(replace(cfg, emulator_mode="lockstep"))


def _client(base: str) -> httpx.Client:
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)


def test_a_lease_nobody_renews_lapses_and_a_command_renews_it(tmp_path):
    with running_service(tmp_path / "data", _lockstep, cfg_kw={"lease_ttl_s": 3.0}) as (base, _):
        c = _client(base)
        r = c.post("/api/control", json={"client": "script"})
        assert r.status_code == 200 and r.json()["ttl_s"] == 3.0, r.text
        lease = r.json()["lease"]
        c.headers["X-Bench-Lease"] = lease
        other = _client(base)
        assert other.post("/api/control", json={"client": "other"}).status_code == 423
        # a command with the lease renews it, as asking again does (same lease back)
        assert c.post("/api/bench/arm").status_code == 200
        assert c.post("/api/bench/disarm").status_code == 200
        again = c.post("/api/control", json={"client": "script"}).json()
        assert again["lease"] == lease and again["expires_in_s"] > 0
        # nobody renews it: the lock frees itself, and the old lease is refused
        wait_for(lambda: not c.get("/api/control").json()["held"], 60, what="the lock lapsing")
        assert c.post("/api/bench/arm").status_code == 423
        r = other.post("/api/control", json={"client": "other"})
        assert r.status_code == 200, r.text  # no force needed: the lock was free
        other.close()
        c.close()


def _page(browser, base: str):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/ui/#token={TOKEN}")
    return page, errors


@pytest.mark.browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} not installed")
@pytest.mark.parametrize("ttl_s", [4.0, 600.0], ids=["renews", "releases-on-close"])
def test_the_page_renews_its_lease_and_releases_it_when_its_tab_closes(tmp_path, ttl_s):
    """ttl 4 s: the page keeps control over several lifetimes of its lease. ttl 600 s: closing
    the tab frees the lock long before the lease could lapse (the page's pagehide release)."""
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=30_000)
    ttl = {"lease_ttl_s": ttl_s}
    with running_service(tmp_path / "data", _lockstep, cfg_kw=ttl) as (base, _), \
            sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        api = _client(base)
        try:
            page, errors = _page(browser, base)
            expect(page.locator("#st-state")).not_to_have_text("…")
            page.click("#btn-control")
            expect(page.locator("#st-control")).to_have_text("you control the rig")
            me = page.evaluate("clientName()")
            if ttl_s < 10:
                # kept past several lifetimes of the lease: the page renews it (every ttl/4)
                page.wait_for_function("(bb.leaseRenewals || 0) >= 6", timeout=120_000)
                st = api.get("/api/control").json()
                assert st["held"] and st["client"] == me, st
                page.click("#btn-arm")  # and the lease still commands
                expect(page.locator("#st-state")).to_have_text("armed")
                assert errors == [], errors
                return
            # the tab closes: its pagehide gives the lock back (fetch keepalive)
            page.close(run_before_unload=True)
            wait_for(lambda: not api.get("/api/control").json()["held"], 60,
                     what="the lock after the tab closed")
            # a new tab takes control without a Take over (nobody holds it)
            page2, errors2 = _page(browser, base)
            expect(page2.locator("#btn-control")).to_have_text("Take control")
            page2.click("#btn-control")
            expect(page2.locator("#st-control")).to_have_text("you control the rig")
            assert errors == [] and errors2 == [], errors + errors2
        finally:
            api.close()
            browser.close()


def _block(md: Path, lang: str, contains: str) -> str:
    for m in re.finditer(rf"```{lang}\n(.*?)```", md.read_text(), re.S):
        if contains in m.group(1):
            return m.group(1)
    raise AssertionError(f"no {lang} block with {contains!r} in {md}")


def test_the_docs_curl_and_python_examples_give_back_the_lock(tmp_path):
    """docs/README.md's curl sequence, then docs/guide/experiments.md's Python batch, as pasted
    (only the address and the token file are this test's), against ``brakebench serve``."""
    serve = ServeProcess(tmp_path / "data")
    try:
        serve.c.delete("/api/control").raise_for_status()  # ServeProcess takes it: give it back
        token_file = tmp_path / "token"
        token_file.write_text(serve.token)
        work = tmp_path / "work"
        work.mkdir()
        (work / "examples").symlink_to(ROOT / "examples")
        (work / "data").mkdir()
        (work / "data" / "token").write_text(serve.token)
        sh = _block(ROOT / "docs" / "README.md", "sh", "X-Bench-Lease")
        sh = sh.replace("http://127.0.0.1:8000", serve.base)
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", sh], cwd=work, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr + out.stdout
        assert "completed" in out.stdout, out.stdout
        assert not serve.c.get("/api/control").json()["held"]  # the sequence gave it back
        py = _block(ROOT / "docs" / "guide" / "experiments.md", "python", "X-Bench-Lease")
        py = py.replace("http://127.0.0.1:8000", serve.base)
        out = subprocess.run([sys.executable, "-c", py], cwd=work, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        assert len(list(work.glob("*.parquet"))) == 3
        assert not serve.c.get("/api/control").json()["held"]
    finally:
        serve.stop()
