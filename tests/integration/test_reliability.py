"""Reliability under attack, each case reproduced on the real stack: the service under
uvicorn, the bench process (``BenchClient``), the emulator process over loopback.
No timing asserts: every wait is on a condition."""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import sqlite3
import struct
import subprocess
import sys
import threading
from multiprocessing.connection import Client
from pathlib import Path

import httpx
import pytest
import websockets.sync.client as wsc
from brakebench.device import registers as R
from brakebench.emulator.server import spawn_emulator_process
from brakebench.runtime.client import BenchClient
from pymodbus.client import ModbusTcpClient
from support.service import TOKEN, controller, running_service, wait_for

MAP = R.DEFAULT_MAP
(WSPAN,) = MAP.command_spans()
(RSPAN,) = MAP.input_spans()
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _service(tmp_path, **cfg):
    from brakebench.service.app import spawn_bench

    return running_service(tmp_path, spawn_bench, cfg_kw={"rig": "emulator",
                                                          "emulator_mode": "realtime", **cfg})


def _foreign_command(c: ModbusTcpClient, hb: int, amps: float):
    _, words = R.pack_command(R.Command(True, hb, (amps, 0.0, 0.0, 0.0), False),
                              MAP)[WSPAN.unit_id]
    return c.readwrite_registers(read_address=RSPAN.address, read_count=RSPAN.count,
                                 write_address=WSPAN.address, values=words,
                                 device_id=WSPAN.unit_id)


# -- High 2: currents the bench did not command ------------------------------------------------

def test_second_master_writing_current_is_refused_and_the_bench_stays_safe(tmp_path):
    """The audit's attack: while the bench idles, another local client writes ENABLE + 2 A.
    The emulator refuses it (exception 06): no current flows, the bench stays idle."""
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False) as bench:
        wait_for(lambda: bench.status()["rig"]["link_ok"], 30)
        port = int(bench.status()["rig"]["url"].rsplit(":", 1)[1])
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=5, retries=0)
        assert c.connect()
        try:
            replies = [_foreign_command(c, 100 + i, 2.0) for i in range(200)]
        finally:
            c.close()
        assert all(r.isError() and r.exception_code == 6 for r in replies)
        st = bench.status()
        assert st["state"] == "idle", st["fault"]


def test_current_the_bench_did_not_command_latches_a_fault(tmp_path):
    """With the emulator's master rule off (a rig that cannot tell masters apart), the same
    attack must be caught by the bench's own current check: latched, with the brake named."""
    opts = {"allow_multiple_masters": True}
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False, emulator_options=opts) as bench:
        wait_for(lambda: bench.status()["rig"]["link_ok"], 30)
        port = int(bench.status()["rig"]["url"].rsplit(":", 1)[1])
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=5, retries=0)
        assert c.connect()
        stop = threading.Event()

        def attack():
            hb = 0
            while not stop.is_set():
                hb = (hb + 1) & 0xFFFF
                _foreign_command(c, hb, 2.0)

        t = threading.Thread(target=attack, daemon=True)
        t.start()
        try:
            st = wait_for(lambda: (s := bench.status())["state"] == "faulted" and s, 30)
        finally:
            stop.set()
            t.join(10)
            c.close()
        assert "on brake 1 while commanding 0" in st["fault"], st["fault"]
        assert st["fault"].startswith("current ")


def _allow_multiple_masters_is_an_emulator_option():
    from brakebench.emulator.process import _cli_args

    assert _cli_args({"single_master": False}) == ["--allow-multiple-masters"]


# -- Medium 4: connections, pipelining, a client that does not read ----------------------------

def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _fc3_frame(tid: int, count: int = 1) -> bytes:
    return struct.pack(">HHHBBHH", tid & 0xFFFF, 0, 6, RSPAN.unit_id, 3, RSPAN.address, count)


def test_emulator_survives_1100_connections_and_serves_others(tmp_path):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard < 1300:
        pytest.skip("needs 1300 file descriptors")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 1300), hard))
    with spawn_emulator_process(mode="realtime") as emu:
        socks = []
        try:
            for _ in range(1100):
                s = socket.create_connection(("127.0.0.1", emu.port), timeout=10)
                socks.append(s)
            assert emu.proc.poll() is None
            for s in socks[::50]:  # some of them; those over the cap are closed (or reset)
                try:
                    s.sendall(_fc3_frame(1))
                    s.recv(64)
                except OSError:
                    pass
        finally:
            for s in socks:
                s.close()
        assert emu.proc.poll() is None, "the emulator exited"
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=10, retries=0)
        wait_for(lambda: c.connect(), 20)
        try:
            rr = c.read_holding_registers(RSPAN.address, count=RSPAN.count,
                                          device_id=RSPAN.unit_id)
            assert not rr.isError()
        finally:
            c.close()


def test_pipelining_and_non_reading_clients_neither_starve_others_nor_grow_memory(tmp_path):
    """A client pipelines reads of the whole input image (each 59-byte reply to a 12-byte
    request) and never reads the replies. The emulator must stop reading it rather than queue
    its replies in memory, and go on serving another client."""
    with spawn_emulator_process(mode="realtime") as emu:
        rss0 = _rss_kib(emu.pid)
        hog = socket.create_connection(("127.0.0.1", emu.port))
        hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        blob = b"".join(_fc3_frame(i, RSPAN.count) for i in range(20000))  # 240 kB
        sent, blocked = [0], threading.Event()

        def flood():  # until the emulator stops taking requests, or 60 batches (14 MB) went
            hog.settimeout(2.0)
            try:
                while sent[0] < 60 * len(blob):
                    sent[0] += hog.send(blob)
            except TimeoutError:
                blocked.set()
            except OSError:
                pass

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        t.join(120)
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=10, retries=0)
        assert c.connect()
        try:
            for _ in range(50):  # served while the hog's backlog is still there
                assert not c.read_holding_registers(RSPAN.address, count=1,
                                                    device_id=RSPAN.unit_id).isError()
        finally:
            c.close()
        grew_mib = (_rss_kib(emu.pid) - rss0) / 1024
        hog.close()
        assert emu.proc.poll() is None
        assert grew_mib < 16, (f"emulator RSS grew {grew_mib:.1f} MiB after "
                               f"{sent[0] / 2**20:.1f} MiB of requests")
        assert blocked.is_set(), "the emulator read everything the client sent"


# -- Medium 8: an early connection on the bench channel ----------------------------------------

def test_bench_process_survives_wrong_key_and_early_close_connections(tmp_path):
    from brakebench.runtime.bench.config import BenchConfig
    from brakebench.runtime.bench.requests import Close, Status

    key = os.urandom(16)
    cfg = BenchConfig(rig="fake", data_dir=str(tmp_path), realtime=False, authkey=key.hex())
    proc = subprocess.Popen([sys.executable, "-m", "brakebench.runtime.benchproc"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        proc.stdin.write(cfg.to_json() + "\n")
        proc.stdin.flush()
        addr = tuple(json.loads(proc.stdout.readline())["address"])
        socket.create_connection(addr).close()  # connect and close
        with pytest.raises(Exception):  # noqa: B017 - AuthenticationError or EOFError
            Client(addr, authkey=b"wrong-key-000000")
        socket.create_connection(addr).close()
        assert proc.poll() is None, "the bench process exited"
        owner = Client(addr, authkey=key)
        owner.send(Status())
        kind, st = owner.recv()
        assert kind == "ok" and st["state"] in ("idle", "faulted")
        owner.send(Close())
        owner.recv()
        owner.close()
        proc.wait(20)
        err = proc.stderr.read()
        assert err.count("refused a connection") >= 2, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdin, proc.stdout, proc.stderr):
            f.close()


# -- Medium 3: dead processes are restarted ----------------------------------------------------

def test_killed_emulator_is_restarted_and_the_fault_resets(tmp_path):
    with _service(tmp_path) as (base, app):
        c = controller(base)
        st = wait_for(lambda: (s := c.get("/api/bench").json())["rig"].get("link_ok") and s, 30)
        pid = st["rig"]["emulator_pid"]
        r = wait_for(lambda: (x := c.post("/api/bench/arm")).status_code == 200 and x, 30, 0.2)
        assert r.json()["state"] == "armed"
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: c.get("/api/bench").json()["state"] == "faulted", 30)
        st = wait_for(lambda: (s := c.get("/api/bench").json())["supervisor"]
                      ["emulator_restarts"] >= 1 and s["rig"]["link_ok"] and s, 60)
        assert st["rig"]["emulator_pid"] != pid
        assert any("emulator process exited" in e[1] for e in st["supervisor"]["events"])
        r = wait_for(lambda: (x := c.post("/api/bench/reset-fault")).status_code == 200 and x,
                     30, 0.3)
        assert r.json()["state"] == "idle"


def test_killed_bench_process_is_restarted(tmp_path):
    with _service(tmp_path) as (base, app):
        c = controller(base)
        wait_for(lambda: c.get("/api/bench").json()["rig"].get("link_ok"), 30)
        old = app.state.bench.client.pid
        os.kill(old, signal.SIGKILL)
        st = wait_for(lambda: (s := c.get("/api/bench").json())["state"] == "idle"
                      and s.get("service_supervisor", {}).get("bench_restarts") and s, 90, 0.2)
        assert app.state.bench.client.pid != old
        assert any("bench process exited" in e[1] for e in st["service_supervisor"]["events"])
        r = wait_for(lambda: (x := c.post("/api/bench/arm")).status_code == 200 and x, 30, 0.2)
        assert r.json()["state"] == "armed"


# -- High 1: the disk fills during a run -------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 24 MiB tmpfs (root only): a disk that really fills."""
    d = tmp_path / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def test_disk_full_mid_run_faults_at_once_and_the_queue_stays_operable(small_disk):
    data = small_disk / "data"
    with _service(data, emulator_mode="lockstep") as (base, app):
        app.state.runner.min_free_bytes = 1 * 2**20
        c = controller(base)
        doc = json.loads(EXAMPLE.read_text())
        doc["duration_s"] = 20.0
        eid = c.post("/api/experiments", json=doc).json()["id"]
        assert c.post(f"/api/experiments/{eid}/run").status_code == 200
        wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "running", 60)
        wait_for(lambda: list((data / "logs" / eid).glob("telemetry-*.arrows")), 30)
        filler = small_disk / "filler"
        with open(filler, "wb") as f:  # fill the disk
            try:
                while True:
                    f.write(b"\0" * 2**20)
            except OSError:
                pass
        rec = wait_for(lambda: (x := c.get(f"/api/experiments/{eid}").json())["status"]
                       not in ("queued", "running") and x, 60)
        assert rec["status"] == "faulted" and rec["reason"].startswith("disk full ("), rec
        st = c.get("/api/bench").json()
        assert st["state"] == "faulted" and "disk full" in st["fault"]
        # the released brakes: every frame from the faulted loop commands zero (the service's
        # telemetry ring can trail the status by a poll: wait for a faulted frame in it)
        def faulted_frames():
            fr = httpx.get(base + "/api/telemetry/recent?n=50", headers=AUTH).json()["frames"]
            return [f for f in fr if f["state"] == "faulted"]

        frames = wait_for(faulted_frames, 30)
        assert all(max(f["current_a"]) == 0 for f in frames), frames[-1]
        # the partial log downloads while the disk is still full
        for fmt in ("csv", "parquet"):
            r = c.get(f"/api/experiments/{eid}/log.{fmt}")
            assert r.status_code == 200 and r.headers["x-brakebench-complete"] == "false", r.text
            assert len(r.content) > 100
        # the queue is operable: a new run is refused for lack of room, not "is running"
        filler.unlink()
        assert c.post("/api/bench/reset-fault").status_code == 200
        e2 = c.post("/api/experiments", json={**doc, "duration_s": 0.2}).json()["id"]
        assert c.post(f"/api/experiments/{e2}/run").status_code == 200
        rec2 = wait_for(lambda: (x := c.get(f"/api/experiments/{e2}").json())["status"]
                        not in ("queued", "running") and x, 60)
        assert rec2["status"] == "completed", rec2


# -- Medium 7: a store write that fails changes nothing ----------------------------------------

def test_wall_that_cannot_be_saved_is_not_applied(tmp_path):
    with _service(tmp_path, rig="fake") as (base, app):
        c = controller(base)
        store = app.state.store
        db = store._db  # noqa: SLF001 - SQLite's own limit: a database that is full
        pages = db.execute("PRAGMA page_count").fetchone()[0]
        db.execute(f"PRAGMA max_page_count = {pages + 2}")
        n = 0
        for size in (1500, 400, 100, 20):  # fill every page to the last bytes
            with pytest.raises(sqlite3.OperationalError, match="full"):
                for _ in range(1000):
                    n += 1
                    store.set_flag(f"pad{n}", "x" * size)
        wall = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e4}
        r = c.post("/api/walls", json=wall)
        assert r.status_code == 507 and "disk full" in r.json()["detail"], r.text
        saved = len(c.get("/api/walls").json())
        assert len(c.get("/api/bench").json()["walls"]) == saved  # the bench has only those


# -- Medium 6: Host header, WebSocket Origin, what is open --------------------------------------

def test_foreign_host_and_origin_are_refused(tmp_path):
    with _service(tmp_path, rig="fake") as (base, app):
        port = base.rsplit(":", 1)[1]
        for path in ("/api/bench", "/api/experiments", "/api/telemetry/recent"):
            r = httpx.get(base + path, headers={"Host": "evil.com", **AUTH})
            assert r.status_code == 400, (path, r.status_code)
        assert httpx.get(base + "/api/bench", headers={"Host": f"localhost:{port}"}
                         ).status_code == 200
        assert httpx.get(base + "/api/telemetry/recent").status_code == 401
        url = f"ws://127.0.0.1:{port}/api/telemetry?token={TOKEN}"
        with pytest.raises(Exception) as e:  # noqa: B017
            with wsc.connect(url, origin="http://evil.com") as ws:
                ws.recv(5)
        assert "403" in str(e.value)
        with wsc.connect(url, origin=f"http://127.0.0.1:{port}") as ws:
            assert json.loads(ws.recv(20))["type"] in ("status", "frames")


# -- Medium 5: analysis does not delay the e-stop ----------------------------------------------

def test_estop_answers_while_heavy_analysis_runs(tmp_path):
    with _service(tmp_path, rig="fake") as (base, app):
        pts = [[0.3 + 0.0001 * i, 0.05] for i in range(10000)]
        assert httpx.post(base + "/api/analysis/fme", json={"points_m": pts}).status_code == 401
        codes: list[int] = []

        def heavy():
            with httpx.Client(timeout=120) as h:
                codes.append(h.post(base + "/api/analysis/fme", json={"points_m": pts},
                                    headers=AUTH).status_code)

        ts = [threading.Thread(target=heavy) for _ in range(4)]
        for t in ts:
            t.start()
        wait_for(lambda: app.state.heavy.inflight >= 1 or codes, 30, 0.001)
        r = httpx.post(base + "/api/bench/estop", headers=AUTH, timeout=30)
        busy_at_estop = app.state.heavy.inflight >= 1
        for t in ts:
            t.join(180)
        assert r.status_code == 200 and r.json()["state"] == "faulted"
        assert busy_at_estop, "the analysis finished before the e-stop answered"
        assert 200 in codes and set(codes) <= {200, 429}, codes


# -- Low ---------------------------------------------------------------------------------------

def test_low_findings(tmp_path):
    with _service(tmp_path, rig="fake") as (base, app):
        c = controller(base)
        r = c.get("/api/walls/" + "x" * 60000)
        assert r.status_code == 404 and len(r.text) < 300
        for bad in (True, "1e5"):
            r = c.post("/api/walls", json={"point_m": [0.3, 0], "normal": [-1, 0],
                                           "stiffness_n_per_m": bad})
            assert r.status_code == 422 and r.json()["field"] == "stiffness_n_per_m", bad
        r = httpx.delete(base + "/api/control", headers=AUTH)
        assert r.status_code == 423 and c.get("/api/control").json()["held"] is True
        assert c.delete("/api/control").status_code == 204
        eid = httpx.post(base + "/api/experiments", headers={
            **AUTH, "X-Bench-Lease": controller(base).headers["X-Bench-Lease"]},
            json={"duration_s": 0.2}).json()["id"]
        c2 = controller(base, name="t2")
        c2.post(f"/api/experiments/{eid}/run")
        wait_for(lambda: c2.get(f"/api/experiments/{eid}").json()["status"] == "completed", 60)
    assert (tmp_path.stat().st_mode & 0o777) == 0o700
    for p in [tmp_path / "brakebench.sqlite3",
              *(tmp_path / "logs").rglob("*")]:
        want = 0o700 if p.is_dir() else 0o600
        assert (p.stat().st_mode & 0o777) == want, (p, oct(p.stat().st_mode))
