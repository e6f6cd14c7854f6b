"""Faults and kills on the real stack: latch time, time until the measured currents read zero,
telemetry lost, recovery time.

    .venv/bin/python bench/bench_faults.py [--repeat N]

Runs what ``make run`` runs — the service (uvicorn, in a thread of this process), the bench
process (loop at SCHED_FIFO where permitted) and the realtime emulator (SCHED_FIFO 40 within a
CPU budget, as ``serve`` starts it) — with the §8 wall-following experiment
(``examples/wall_following.json``, lengthened) pressing the handle into the wall, so that
current flows when each fault is injected. Per fault or kill:

* latch: injection → the loop's fault entry (its wall-clock time, from the status);
* currents zero: injection → the first reply of the emulator (read over Modbus by a
  separate client, every ~1 ms; reads are open to any client) with all four measured
  currents at 0. A fault that stops the rig from answering (exception 04) or freezes its
  inputs (frozen sample counter) is cleared once the bench has latched, so this includes
  that; a killed emulator drives no current and answers nothing ("–");
* telemetry lost: the longest gap between telemetry frames arriving on the WebSocket around
  the fault, minus the 10 ms a frame normally takes;
* reset → idle: from sending the *Reset fault* that the bench accepted (once the cause was
  gone) to the bench reading idle;
* recovery: injection → the bench idle again, with the fault cleared and reset (kills: the
  supervisor's restart included).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import uvicorn
import websockets
from brakebench.device import registers as R
from brakebench.emulator.rig import injection_values  # imported before any timing starts
from brakebench.service.app import create_app
from brakebench.service.config import ServiceConfig
from pymodbus.client import ModbusTcpClient

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "bench-faults-token-0123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
(RSPAN,) = R.DEFAULT_MAP.input_spans()


def serve(data_dir: Path, realtime: bool = True):
    cfg = ServiceConfig(data_dir=data_dir, token=TOKEN, telemetry_poll_s=0.01)

    def factory(c: ServiceConfig):
        from brakebench.runtime.client import BenchClient

        # the faults are injected over Modbus: the emulator's test unit, off unless asked for
        if realtime:  # as spawn_bench starts it, with the test unit
            return BenchClient.spawn(rig=c.rig, design=c.design, profile=c.profile,
                                     emulator_mode=c.emulator_mode, data_dir=c.data_dir,
                                     rate_hz=c.rate_hz, emulator_priority="fifo",
                                     keep_awake=c.keep_awake, idle_rate_hz=c.idle_rate_hz,
                                     cycle_engine=c.cycle_engine,
                                     emulator_options={"test_unit": True})
        return BenchClient.spawn(rig=c.rig, design=c.design, emulator_mode=c.emulator_mode,
                                 data_dir=c.data_dir, rate_hz=c.rate_hz, realtime=False,
                                 emulator_priority="high", emulator_options={"test_unit": True})

    app = create_app(cfg, factory)
    sock = socket.socket()
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    server.install_signal_handlers = lambda: None
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    while not server.started:
        if not th.is_alive():
            raise SystemExit("the service did not start")
        time.sleep(0.02)
    return f"http://127.0.0.1:{sock.getsockname()[1]}", app, server, th


class Telemetry(threading.Thread):
    """Arrival times of telemetry frames (one WebSocket viewer)."""

    def __init__(self, base: str):
        super().__init__(daemon=True)
        self.url = base.replace("http", "ws") + f"/api/telemetry?token={TOKEN}"
        self.arrivals: list[float] = []
        self.stop = False

    def run(self) -> None:
        async def main():
            while not self.stop:
                try:
                    async with websockets.connect(self.url) as ws:
                        while not self.stop:
                            m = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
                            if m["type"] == "frames":
                                t = time.monotonic()
                                self.arrivals.extend(t for _ in m["frames"])
                except (OSError, TimeoutError, websockets.exceptions.WebSocketException):
                    await asyncio.sleep(0.05)

        asyncio.run(main())

    def lost_ms(self, t0: float, t1: float) -> float:
        # the frames from 0.1 s before the fault, then the first one after recovery: a feed
        # that stops at the fault and resumes only after recovery counts in full
        a = [t for t in self.arrivals if t0 - 0.1 <= t <= t1]
        after = [t for t in self.arrivals if t > t1][:1] or [t1]
        a = (a or [t0]) + after
        gap = max(b - x for x, b in zip(a, a[1:], strict=False))
        return max(0.0, gap * 1e3 - 10.0)


class CurrentWatch(threading.Thread):
    """Measured currents as the emulator reports them, polled by a second (read-only) client."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.samples: list[tuple[float, float]] = []  # (t, max measured current)
        self.stop = False
        self.error: str | None = None

    def run(self) -> None:
        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=0.2, retries=0)
        while not self.stop:
            try:
                if not c.connected and not c.connect():
                    time.sleep(0.01)
                    continue
                rr = c.read_holding_registers(RSPAN.address, count=RSPAN.count,
                                              device_id=RSPAN.unit_id)
                if rr.isError():
                    continue
                inp = R.unpack_inputs({RSPAN.unit_id: (RSPAN.address, rr.registers)},
                                      R.DEFAULT_MAP)
                self.samples.append((time.monotonic(), max(inp.current_a)))
            except Exception as exc:  # noqa: BLE001 - the emulator may be gone: keep trying
                self.error = f"{type(exc).__name__}: {exc}"
                c.close()
                time.sleep(0.01)
            time.sleep(0.001)
        c.close()

    def zero_after(self, t0: float) -> float | None:
        for t, cur in self.samples:
            if t >= t0 and cur == 0.0:
                return t
        return None


def emulator_port(c: httpx.Client) -> int:
    return int(c.get("/api/bench").json()["rig"]["url"].rsplit(":", 1)[1])


def inject(port: int, **faults) -> None:
    words = R.DEFAULT_MAP.encode(injection_values(faults))
    cl = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    cl.connect()
    try:
        for (unit, addr), w in sorted(words.items()):
            cl.write_register(addr, w, device_id=unit)
    finally:
        cl.close()


def wait(pred, timeout_s: float, every_s: float = 0.005):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(every_s)
    return None


FAULTS = [
    ("e-stop (HTTP)", "estop_http"),
    ("amplifier fault bit", {"amplifier_fault": True}),
    ("rig e-stop input", {"estop": True}),
    ("Modbus exception 04", {"exception_code": 4}),
    ("frozen sample counter", {"freeze_sample": True}),
    ("kill -9 emulator", "kill_emulator"),
    ("kill -9 bench process", "kill_bench"),
]
CLEAR = {"amplifier_fault": False, "estop": False, "exception_code": 0, "freeze_sample": False}


def one(base: str, app, c: httpx.Client, tel: Telemetry, doc: dict, name: str, how) -> dict:
    lease = c.post("/api/control", json={"client": "bench_faults", "force": True}).json()
    c.headers["X-Bench-Lease"] = lease["lease"]
    for attempt in range(8):  # a run that faults before current flows is started again
        r = c.post("/api/experiments", json=doc)
        if r.status_code != 201:
            raise SystemExit(f"queue: {r.status_code} {r.text}")
        eid = r.json()["id"]
        wait(lambda: c.post("/api/bench/reset-fault").status_code == 200
             or c.get("/api/bench").json()["state"] == "idle", 30, 0.1)
        r = c.post(f"/api/experiments/{eid}/run")
        if r.status_code != 200:
            raise SystemExit(f"run: {r.status_code} {r.text}")
        # the experiment brings its hand script: the bench starts an emulator for it
        wait(lambda: c.get("/api/bench").json()["state"] == "running"
             or c.get(f"/api/experiments/{eid}").json()["status"] not in ("queued", "running"),  # noqa: B023 - called at once
             60)
        port = emulator_port(c)
        watch = CurrentWatch(port)
        watch.start()
        ok = wait(lambda: any(cur > 0.05 for t, cur in watch.samples[-20:]), 30)  # noqa: B023 - called at once
        if ok and c.get("/api/bench").json()["state"] == "running":
            break
        watch.stop = True
        print(f"  attempt {attempt + 1}: no current flowed: "
              f"{c.get(f'/api/experiments/{eid}').json()['reason']}", file=sys.stderr)
        wait(lambda: c.get(f"/api/experiments/{eid}").json()["status"]  # noqa: B023 - called at once
             not in ("queued", "running"), 30)
    row = {"fault": name, "current_at_inject_a": max((x for _, x in watch.samples[-20:]),
                                                    default=0.0) if ok else 0.0}
    t_wall, t0 = time.time(), time.monotonic()
    if how == "estop_http":
        c.post("/api/bench/estop")
    elif how == "kill_emulator":
        os.kill(c.get("/api/bench").json()["rig"]["emulator_pid"], signal.SIGKILL)
    elif how == "kill_bench":
        os.kill(app.state.bench.client.pid, signal.SIGKILL)
    else:
        inject(port, **how)
    # latch: the loop's own fault entry (wall time); for a killed bench: its process is gone,
    # and the rig's watchdog releases the brakes
    latch = None
    if how != "kill_bench":
        st = wait(lambda: (s := c.get("/api/bench").json())["state"] == "faulted" and s, 10)
        if st:
            ts = [f[0] for f in st.get("faults", []) if f[0] >= t_wall - 0.01
                  and not str(f[2]).startswith(("emulator", "link lost", "reconnect"))]
            latch = (min(ts) - t_wall) * 1e3 if ts else None
    if isinstance(how, dict):  # the cause goes away once the bench has latched
        inject(port, **{k: CLEAR[k] for k in how})
    # a killed emulator drives no current (its process is gone): nothing to read
    zero = wait(lambda: watch.zero_after(t0), 1.0 if how in ("kill_emulator", "kill_bench")
                else 10)

    reset_sent: list[float] = []  # when the reset that the bench accepted was sent

    def recovered():
        s = c.get("/api/bench").json()
        if s.get("state") == "idle":
            return True
        if s.get("state") == "faulted":
            t_sent = time.monotonic()
            if c.post("/api/bench/reset-fault").status_code == 200:
                reset_sent.append(t_sent)
        return False

    rec = wait(recovered, 90, 0.02)
    t1 = time.monotonic()
    wait(lambda: tel.arrivals and tel.arrivals[-1] > t1, 5)  # the feed is back
    watch.stop = True
    row.update(latch_ms=latch,
               currents_zero_ms=(zero - t0) * 1e3 if zero else None,
               telemetry_lost_ms=tel.lost_ms(t0, t1),
               recovery_ms=(t1 - t0) * 1e3 if rec else None,
               reset_ms=(t1 - reset_sent[-1]) * 1e3 if rec and reset_sent else None)
    wait(lambda: c.get(f"/api/experiments/{eid}").json()["status"] not in ("queued", "running"),
         30)
    c.headers.pop("X-Bench-Lease", None)
    return row


LOAD = """
import sys, threading, time, httpx
base, token = sys.argv[1], sys.argv[2]
pts = [[0.3 + 0.00001 * i, 0.05] for i in range(10000)]
def loop():
    with httpx.Client(base_url=base, headers={"Authorization": "Bearer " + token},
                      timeout=120) as h:
        while True:
            r = h.post("/api/analysis/fme", json={"points_m": pts})
            print(r.status_code, flush=True)
            if r.status_code == 429:
                time.sleep(0.2)
for _ in range(8):
    threading.Thread(target=loop, daemon=True).start()
time.sleep(3600)
"""


def estop_under_analysis(base: str, c: httpx.Client, n: int = 20) -> dict:
    """HTTP e-stop round trips while 8 clients (in a process of their own, as the audit's)
    loop on 10⁴-point FME requests: the analysis worker computes one at a time, the others
    wait or get 429."""
    import subprocess

    load = subprocess.Popen([sys.executable, "-c", LOAD, base, TOKEN], stdout=subprocess.PIPE,
                            text=True)
    codes: list[str] = []
    threading.Thread(target=lambda: codes.extend(iter(load.stdout.readline, "")),
                     daemon=True).start()
    wait(lambda: any(x.startswith("200") for x in codes), 120, 0.05)
    rtt = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = c.post("/api/bench/estop")
        rtt.append((time.perf_counter() - t0) * 1e3)
        assert r.status_code == 200, r.text
        time.sleep(0.25)
    load.kill()
    load.wait()
    rtt.sort()
    return {"n": n, "p50": rtt[n // 2], "max": rtt[-1],
            "ok": sum(x.startswith("200") for x in codes),
            "busy": sum(x.startswith("429") for x in codes)}


def fmt(v, unit: str = "") -> str:
    return "–" if v is None else f"{v:.1f}{unit}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--only", default=None, help="run the faults whose name contains this")
    ap.add_argument("--no-realtime", action="store_true",
                    help="the loop without SCHED_FIFO (a smoke test of this script)")
    args = ap.parse_args()
    faults = [f for f in FAULTS if args.only is None or args.only in f[0]]
    doc = json.loads((ROOT / "examples" / "wall_following.json").read_text())
    doc["duration_s"] = 30.0
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as d:
        base, app, server, th = serve(Path(d), not args.no_realtime)
        c = httpx.Client(base_url=base, headers=AUTH, timeout=30)
        tel = Telemetry(base)
        tel.start()
        wait(lambda: c.get("/api/bench").json()["rig"].get("link_ok"), 30)
        print(f"# {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
        rows = []
        for _ in range(args.repeat):
            for name, how in faults:
                rows.append(one(base, app, c, tel, doc, name, how))
                print(f"  {name}: {rows[-1]}", file=sys.stderr, flush=True)
        print("| fault or kill | current at injection A | latch ms | measured currents zero ms "
              "| telemetry lost ms | recovery ms | reset → idle ms |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['fault']} | {r['current_at_inject_a']:.2f} | {fmt(r['latch_ms'])} | "
                  f"{fmt(r['currents_zero_ms'])} | {fmt(r['telemetry_lost_ms'])} | "
                  f"{fmt(r['recovery_ms'])} | {fmt(r['reset_ms'])} |")
        if args.only is None:
            e = estop_under_analysis(base, c)
            print()
            print("| HTTP e-stop round trip under 8 loops of 10⁴-point FME | n | p50 ms | max ms "
                  "| FME answered | FME 429 |")
            print("|---|---:|---:|---:|---:|---:|")
            print(f"| POST /api/bench/estop | {e['n']} | {e['p50']:.1f} | {e['max']:.1f} | "
                  f"{e['ok']} | {e['busy']} |")
        print(f"# end {time.strftime('%H:%M:%S', time.gmtime())} UTC, load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        tel.stop = True
        server.should_exit = True
        th.join(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
