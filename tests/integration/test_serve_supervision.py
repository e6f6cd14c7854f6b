"""`brakebench serve` itself, as a subprocess: a killed bench process is replaced, partial-header
connections cannot starve the e-stop, experiments leak no descriptors, and a data directory
serves one service at a time.

Every service here is the real command (`python -m brakebench serve`, lockstep emulator) on a
free port with a temporary data directory; the tests wait on conditions, never on time.
"""

from __future__ import annotations

import copy
import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import pytest
from support.service import wait_for

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
WALL = {"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e4}


def _doc(hold_s: float | None = None) -> dict:
    """The §8 run; with ``hold_s`` the hand then presses into the wall that long (brakes on)."""
    doc = json.loads(EXAMPLE.read_text())
    if hold_s is not None:
        doc = copy.deepcopy(doc)
        doc["hand"]["segments"] = doc["hand"]["segments"][:2] + [
            {"kind": "hold", "duration_s": hold_s, "press_n": [3.0, 0.0]}]
    return doc


class Serve:
    """``brakebench serve`` in a subprocess (its own session); ``nofile``: its RLIMIT_NOFILE."""

    def __init__(self, data: Path, nofile: tuple[int, int] | None = None):
        self.data = data
        self.err = open(data.parent / f"{data.name}.serve.err", "w+")  # noqa: SIM115 - in stop()

        def limits() -> None:
            if nofile is not None:
                resource.setrlimit(resource.RLIMIT_NOFILE, nofile)

        self.p = subprocess.Popen(
            [sys.executable, "-m", "brakebench", "serve", "--port", "0", "--data-dir", str(data),
             "--emulator-mode", "lockstep"],
            stdout=subprocess.PIPE, stderr=self.err, text=True, start_new_session=True,
            preexec_fn=limits, env={**os.environ, "BRAKEBENCH_NO_REALTIME": "1"})
        line = _readline(self.p, 180)
        m = re.search(r"(http://[^/]+)/ui/#token=(\S+)", line)
        if not m:
            self.stop()
            raise AssertionError(f"serve did not print its URL: {line!r}; {self.stderr()}")
        self.base, self.token = m.group(1), m.group(2)
        self.auth = {"Authorization": f"Bearer {self.token}"}
        self.c = httpx.Client(base_url=self.base, headers=self.auth, timeout=60)
        lease = self.c.post("/api/control", json={"client": "t", "force": True})
        lease.raise_for_status()
        self.c.headers["X-Bench-Lease"] = lease.json()["lease"]

    def bench(self) -> dict:
        return self.c.get("/api/bench").json()

    def run(self, doc: dict) -> str:
        eid = self.c.post("/api/experiments", json=doc).json()["id"]
        assert self.c.post(f"/api/experiments/{eid}/run").status_code == 200
        return eid

    def record(self, eid: str) -> dict:
        return self.c.get(f"/api/experiments/{eid}").json()

    def finished(self, eid: str, timeout_s: float = 180) -> dict:
        return wait_for(lambda: (r := self.record(eid))["status"] not in ("queued", "running")
                        and r, timeout_s, 0.2)

    def stderr(self) -> str:
        self.err.flush()
        self.err.seek(0)
        return self.err.read()

    def stop(self) -> None:
        if getattr(self, "c", None) is not None:
            self.c.close()
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(30)
        self.p.stdout.close()
        self.err.close()

    def __enter__(self) -> Serve:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _readline(p: subprocess.Popen, timeout_s: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(p.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0] if out else ""


def _stat(pid: int) -> list[bytes] | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()
    except OSError:
        return None


def _alive(pid: int) -> bool:
    st = _stat(pid)
    return st is not None and st[0] != b"Z"


def _benches(serve_pid: int) -> list[int]:
    """The live bench processes that are children of the service (from /proc)."""
    found = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        st = _stat(int(d))
        if st is None or int(st[1]) != serve_pid or st[0] == b"Z":
            continue
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except OSError:
            continue
        if b"brakebench.runtime.benchproc" in cmd:
            found.append(int(d))
    return found


def _fds(pid: int) -> list[str]:
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            pass
    return out


# -- item 1: a killed bench process is replaced ---------------------------------------------------

def test_serve_replaces_a_killed_bench_process(tmp_path):
    with Serve(tmp_path / "data") as s:
        wait_for(lambda: s.bench()["state"] == "idle", 120, 0.2)
        assert s.finished(s.run(_doc()))["status"] == "completed"
        (old,) = _benches(s.p.pid)
        old_nice = int(_stat(old)[16])
        os.kill(old, signal.SIGKILL)

        def replaced():
            new = [b for b in _benches(s.p.pid) if b != old]
            st = s.bench()
            return (len(new) == 1 and st["state"] == "idle" and st["rig"].get("link_ok")
                    and (new[0], st))

        new, st = wait_for(replaced, 180, 0.2)
        assert _alive(new) and not _alive(old)
        sup = st["service_supervisor"]
        assert sup["bench_pid"] == new and sup["bench_restarts"] == 1 and not sup["gave_up"]
        assert any(f"restarted (pid {new})" in e[1] for e in sup["events"]), sup["events"]
        assert any(f"pid {old}, code -9" in e[1] for e in sup["events"]), sup["events"]
        # telemetry goes on from the new bench's first frame (its frames count from 0 again:
        # the ring's seq steps back once, where the new bench's frames begin)
        def new_frames():
            fr = s.c.get("/api/telemetry/recent?n=2000").json()["frames"]
            seqs = [f["seq"] for f in fr]
            return any(b < a for a, b in zip(seqs, seqs[1:], strict=False))

        wait_for(new_frames, 60, 0.2)
        # the new bench runs at the first one's priority, not at the service's nice 10
        assert int(_stat(new)[16]) == old_nice
        # and it works: walls are accepted, an experiment runs to its end
        assert s.c.post("/api/walls", json=WALL).status_code == 201
        assert s.finished(s.run(_doc()))["status"] == "completed"
        assert s.bench()["service_supervisor"]["bench_restarts"] == 1  # no restart loop
        assert _benches(s.p.pid) == [new]


# -- item 4: partial-header connections cannot starve the e-stop ------------------------------

def test_estop_gets_through_more_partial_header_connections_than_descriptors(tmp_path):
    limit = 256  # soft = hard: the service cannot raise it, its connection cap must hold
    with Serve(tmp_path / "data", nofile=(limit, limit)) as s:
        wait_for(lambda: s.bench()["state"] == "idle", 120, 0.2)
        eid = s.run(_doc(hold_s=600))

        def braking():
            fr = s.c.get("/api/telemetry/recent?n=20").json()["frames"]
            return fr and fr[-1]["state"] == "running" and max(fr[-1]["current_a"]) > 0.1

        wait_for(braking, 120, 0.2)
        s.c.close()  # the test's own keep-alive connection is not needed while flooding
        port = int(s.base.rsplit(":", 1)[1])
        flood: list[socket.socket] = []
        try:
            for _ in range(limit + 150):
                k = socket.create_connection(("127.0.0.1", port), timeout=10)
                k.sendall(b"GET /api/bench HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
                flood.append(k)

            def headroom() -> bool:  # the service has taken in the flood (not an assertion)
                return len(_fds(s.p.pid)) < limit - 16

            try:
                wait_for(headroom, 20, 0.1)
            except AssertionError:
                pass
            with httpx.Client(timeout=60) as h:
                r = h.post(s.base + "/api/bench/estop", headers=s.auth)
            assert r.status_code == 200, r.text
            assert r.json()["state"] == "faulted"
            # the first connections of the flood are dropped: a partial header has a deadline
            for k in flood[:20]:
                k.settimeout(120)
                try:
                    assert k.recv(1024) == b""
                except ConnectionResetError:
                    pass
        finally:
            for k in flood:
                k.close()
        c = httpx.Client(base_url=s.base, headers=s.auth, timeout=60)
        st = c.get("/api/bench").json()
        assert st["state"] == "faulted" and "e-stop" in (st["fault"] or "").lower(), st

        def released():
            fr = c.get("/api/telemetry/recent?n=50").json()["frames"]
            faulted = [f for f in fr if f["state"] == "faulted"]
            return faulted and all(max(f["current_a"]) == 0 for f in faulted[-5:]) and faulted

        wait_for(released, 60, 0.2)
        rec = wait_for(lambda: (x := c.get(f"/api/experiments/{eid}").json())["status"]
                       != "running" and x, 60, 0.2)
        assert rec["status"] == "faulted", rec
        c.close()


# -- item 5: no descriptor per experiment; the descriptor limit is raised at start ------------

def test_experiments_leak_no_descriptors_and_serve_raises_its_fd_limit(tmp_path):
    hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    want = 4096 if hard == resource.RLIM_INFINITY else min(hard, 4096)
    if want <= 512:
        pytest.skip(f"the hard open-file limit ({hard}) leaves nothing to raise")
    with Serve(tmp_path / "data", nofile=(256, want)) as s:
        soft = next(line.split()[3] for line in Path(f"/proc/{s.p.pid}/limits").read_text()
                    .splitlines() if line.startswith("Max open files"))
        assert int(soft) == want  # raised from 256 toward the hard limit
        wait_for(lambda: s.bench()["state"] == "idle", 120, 0.2)
        doc = _doc()
        doc["hand"]["segments"] = doc["hand"]["segments"][:2]  # short runs
        assert s.finished(s.run(doc))["status"] == "completed"
        before = len(_fds(s.p.pid))
        runs = 6
        for _ in range(runs):
            assert s.finished(s.run(doc))["status"] == "completed"
        fds = _fds(s.p.pid)
        assert not [f for f in fds if ".write-probe-" in f], fds
        assert len(fds) - before < runs - 1, (before, fds)


# -- item 8: one service per data directory ---------------------------------------------------

def test_a_second_serve_on_the_same_data_dir_is_refused_and_touches_nothing(tmp_path):
    data = tmp_path / "data"
    with Serve(data) as first:
        wait_for(lambda: first.bench()["state"] == "idle", 120, 0.2)
        eid = first.run(_doc(hold_s=600))
        wait_for(lambda: first.record(eid)["status"] == "running", 60, 0.2)
        second = subprocess.Popen([sys.executable, "-m", "brakebench", "serve", "--port", "0",
                                   "--data-dir", str(data), "--emulator-mode", "lockstep"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  start_new_session=True,
                                  env={**os.environ, "BRAKEBENCH_NO_REALTIME": "1"})
        try:
            out = _readline(second, 180)  # "" once it has exited
            if out:  # it serves: what did it do to the first one's run?
                seen = first.record(eid)["status"]
                second.send_signal(signal.SIGTERM)
                raise AssertionError(f"a second serve started ({out.strip()}); the first "
                                     f"service's running experiment is now {seen!r}")
            rc, err = second.wait(60), second.stderr.read()
        finally:
            if second.poll() is None:
                os.killpg(second.pid, signal.SIGKILL)
            second.wait(60)
            second.stdout.close()
            second.stderr.close()
        assert rc != 0
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert str(data.resolve()) in lines[0] and f"pid {first.p.pid}" in lines[0], lines[0]
        assert "Traceback" not in err
        # the first service's run was left alone, and it still answers for it
        assert first.record(eid)["status"] == "running"
        assert first.bench()["state"] == "running"
        assert first.c.post("/api/experiments/current/stop").status_code == 200
        assert first.finished(eid)["status"] == "stopped"
    # the lock went with the first service: the directory serves again, the record as it was
    with Serve(data) as again:
        assert again.record(eid)["status"] == "stopped"


# -- the pieces, in process (fast) ------------------------------------------------------------

class _DeadClient:
    """A bench client whose process is gone (what the supervisor watches: alive, pid, close)."""

    def __init__(self, pid: int):
        self.pid, self.closed = pid, False

    def alive(self) -> bool:
        return False

    def close(self) -> None:
        self.closed = True


class _Scene:
    def push(self) -> None:
        pass


@pytest.mark.parametrize("same", [True, False], ids=["the-dead-client-again", "a-dead-new-one"])
def test_supervisor_counts_a_start_that_is_not_running_as_failed(monkeypatch, same):
    from brakebench.service import supervisor
    from brakebench.service.bench import BenchGateway

    monkeypatch.setattr(supervisor, "POLL_S", 0.01)
    monkeypatch.setattr(supervisor, "BACKOFF_S", 0.001)
    dead = _DeadClient(1)
    made: list[_DeadClient] = []

    def spawn():
        if same:
            return dead
        made.append(_DeadClient(100 + len(made)))
        return made[-1]

    gw = BenchGateway(dead)
    sup = supervisor.BenchSupervisor(gw, spawn, _Scene())
    sup.start()
    try:
        wait_for(lambda: sup.gave_up, 30, 0.01)
    finally:
        sup.stop()
    assert sup.restarts == 0 and gw.client is dead and not dead.closed
    texts = [e[1] for e in sup.events]
    assert any("is not running" in t for t in texts), texts
    assert "gave up after 5 failed restarts" in texts[-1], texts
    assert all(c.closed for c in made)


def test_supervisor_counts_a_bench_that_dies_right_after_its_start(monkeypatch):
    from brakebench.service import supervisor
    from brakebench.service.bench import BenchGateway

    monkeypatch.setattr(supervisor, "POLL_S", 0.01)
    monkeypatch.setattr(supervisor, "BACKOFF_S", 0.001)

    class Brief(_DeadClient):  # runs for two polls, then dies
        def __init__(self, pid):
            super().__init__(pid)
            self.polls = 0

        def alive(self) -> bool:
            self.polls += 1
            return self.polls <= 2

    gw = BenchGateway(_DeadClient(1))
    sup = supervisor.BenchSupervisor(gw, lambda: Brief(100 + sup.restarts), _Scene())
    sup.start()
    try:
        wait_for(lambda: sup.gave_up, 30, 0.01)
    finally:
        sup.stop()
    assert sup.restarts == 5  # each started, each died within STABLE_S: five failed starts


def _guarded_server(**limits):
    """A minimal ASGI app under uvicorn with :func:`guarded_protocol`; yields the port."""
    import uvicorn
    from brakebench.service.connguard import guarded_protocol

    async def app(scope, receive, send):
        if scope["type"] != "http":
            return
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off",
                                           http=guarded_protocol(**limits)))
    server.install_signal_handlers = lambda: None
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    wait_for(lambda: server.started, 20, 0.01)
    return server, th, sock


def _closed_by_peer(k: socket.socket) -> bool:
    k.setblocking(False)
    try:
        return k.recv(1024) == b""
    except BlockingIOError:
        return False
    except ConnectionResetError:
        return True


PARTIAL = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n"


def test_partial_headers_are_dropped_after_the_deadline_even_after_a_request():
    server, th, sock = _guarded_server(max_connections=64, header_timeout_s=0.5)
    port = sock.getsockname()[1]
    try:
        fresh = socket.create_connection(("127.0.0.1", port), timeout=10)
        fresh.sendall(PARTIAL)
        # a kept-alive connection that starts its next request and stops: uvicorn's own
        # keep-alive timer is cancelled by that first byte
        kept = socket.create_connection(("127.0.0.1", port), timeout=10)
        kept.sendall(PARTIAL + b"\r\n")
        assert kept.recv(4096).startswith(b"HTTP/1.1 200")
        kept.sendall(PARTIAL)
        wait_for(lambda: _closed_by_peer(fresh) and _closed_by_peer(kept), 60, 0.05)
        fresh.close()
        kept.close()
    finally:
        server.should_exit = True
        th.join(20)
        sock.close()


def test_at_the_cap_the_longest_waiting_connection_makes_room():
    cap = 8
    server, th, sock = _guarded_server(max_connections=cap, header_timeout_s=600)
    port = sock.getsockname()[1]
    flood = []
    try:
        for _ in range(cap + 6):
            k = socket.create_connection(("127.0.0.1", port), timeout=10)
            k.sendall(PARTIAL)
            flood.append(k)
        with httpx.Client(timeout=30) as h:
            assert h.get(f"http://127.0.0.1:{port}/").text == "ok"
        # the oldest made room; the newest still wait (their deadline is far away)
        wait_for(lambda: all(_closed_by_peer(k) for k in flood[:6]), 30, 0.05)
        assert not any(_closed_by_peer(k) for k in flood[-3:])
    finally:
        for k in flood:
            k.close()
        server.should_exit = True
        th.join(20)
        sock.close()


def test_a_killed_service_takes_its_bench_down_and_lets_the_data_dir_go(tmp_path):
    """docs/control.md, "When the service cannot be reached": the bench watches its channel to
    the service; a service killed during a run takes the bench (brakes released) and its
    emulator down, and its lock on the data directory goes with it."""
    data = tmp_path / "data"
    s = Serve(data)
    try:
        wait_for(lambda: s.bench()["state"] == "idle", 120, 0.2)
        eid = s.run(_doc(hold_s=600))
        wait_for(lambda: s.record(eid)["status"] == "running", 60, 0.2)
        (bench,) = _benches(s.p.pid)
        emulator = s.bench()["rig"]["emulator_pid"]
        os.kill(s.p.pid, signal.SIGKILL)  # the service alone: the bench must notice
        s.p.wait(30)
        wait_for(lambda: not _alive(bench) and not _alive(emulator), 60, 0.1)
    finally:
        s.stop()
    with Serve(data) as again:  # no stale lock
        rec = again.record(eid)
        assert rec["status"] == "interrupted", rec
