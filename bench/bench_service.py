"""Service benchmark: API latency under 300 req/s while the loop runs, WebSocket delivery with
1 and 10 viewers, the loop's own figures meanwhile, and log size/throughput of 1 kHz telemetry.

    .venv/bin/python bench/bench_service.py [--seconds 10] [--rig emulator|fake] [--history 200]
                                            [--python OTHER_VENV/bin/python]

Starts ``brakebench serve`` (its own process; the bench process and the emulator are its
children) on a free loopback port with a scratch data dir holding a history of ``--history``
finished experiments with summaries, runs one long experiment so the loop is busy, and drives
the load from this process. Next to the latencies it gives the service process's CPU time per
request (from /proc, less its idle rate), which other load on a shared machine disturbs far less
than latency. ``--python`` runs the service with another checkout's interpreter (its own
``.venv/bin/python``, where that checkout is installed) with this script, for an A/B. Prints
Markdown tables. The machine is shared: read every figure as one sample of a noisy quantity.
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

ROOT = Path(__file__).resolve().parent.parent


def start_service(data: Path, rig: str, mode: str,
                  python: str = sys.executable) -> tuple[subprocess.Popen, str, str]:
    p = subprocess.Popen([python, "-m", "brakebench", "serve", "--port", "0",
                          "--data-dir", str(data), "--rig", rig, "--emulator-mode", mode],
                         stdout=subprocess.PIPE, text=True, cwd=data.parent, start_new_session=True)
    line = p.stdout.readline()
    m = re.search(r"(http://[^/]+)/ui/#token=(\S+)", line)
    if not m:
        p.kill()
        raise SystemExit(f"service did not start: {line!r}")
    return p, m.group(1), m.group(2)


HAND = {"start_m": [0.39, 0.0], "segments": [
    {"kind": "circle", "center_m": [0.35, 0.0], "radius_m": 0.04, "speed_m_per_s": 0.05,
     "turns": 2.0}]}


def seed_history(data: Path, n: int) -> None:
    """``n`` finished experiments with documents and summaries shaped like the loop's."""
    from brakebench.service.store import Store

    data.mkdir(parents=True, exist_ok=True)
    store = Store(data / "brakebench.sqlite3")
    wall = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e5,
            "damping_ns_per_m": 0.0}
    rng = np.random.default_rng(0)
    for i in range(n):
        doc = {"name": f"seeded-{i}", "controller": "coercive", "duration_s": 30.0,
               "hand": HAND, "walls": [wall], "seed": i}
        rec = store.add(doc, doc["name"])
        store.mark_running(rec["id"], doc)
        store.finish(rec["id"], "completed", "duration reached", {
            "id": rec["id"], "status": "completed", "reason": "duration reached",
            "started_at": time.time() - 60, "ended_at": time.time() - 30, "duration_s": 30.0,
            "controller": "coercive", "max_gamma_deg": float(rng.uniform(0, 40)),
            "stuck_s": float(rng.uniform(0, 2)), "max_penetration_m": float(rng.uniform(0, 0.002)),
            "distance_along_wall_m": float(rng.uniform(0, 0.2)), "achieved_rate_hz": 999.2,
            "wall_time_s": 30.1, "overruns": int(rng.integers(0, 50)), "cycles": 30000,
            "reference_forces_used": ["+W1", "-W2", "+W3", "-W4"],
            "log_path": f"data/logs/{rec['id']}", "mode": "realtime"})
    store.close()


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), or None."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def loop_figures(c: httpx.Client) -> dict:
    st = c.get("/api/bench").json()
    return {**st["loop"], "state": st["state"], "t": time.monotonic()}


def _us(v: float | None) -> str:
    return "–" if v is None else f"{v:.0f}"


def loop_row(name: str, before: dict, after: dict) -> str:
    """Achieved rate and overruns over the whole phase (cycle counters); lateness percentiles
    from the bench status (its last few seconds)."""
    lat = after.get("lateness_us") or {}
    cycles = after.get("cycles", 0) - before.get("cycles", 0)
    dt = after["t"] - before["t"]
    over = after.get("overruns", 0) - before.get("overruns", 0)
    return (f"| {name} | {after.get('state')} | {cycles / dt if dt > 0 else 0:.1f} | "
            f"{_us(lat.get('p50'))} | {_us(lat.get('p99'))} | {_us(lat.get('p999'))} | "
            f"{over} ({100 * over / max(1, cycles):.2f} %) | "
            f"{after.get('missed_cycles', 0) - before.get('missed_cycles', 0)} |")


def api_load(base: str, rate_hz: float, seconds: float, path: str,
             threads: int = 6) -> tuple[np.ndarray, int, float]:
    """Paced load: ``threads`` keep-alive connections share a schedule of one request every
    1/rate_hz s. Latency is measured from the *scheduled* send time, so a stalled server shows
    up in the figures (no coordinated omission). Returns latencies [ms], errors, achieved rate."""
    host, port = base.replace("http://", "").split(":")
    n = int(rate_hz * seconds)
    t_start = time.perf_counter() + 0.2
    lat: list[float] = []
    errors = 0
    lock = threading.Lock()
    next_i = [0]

    def worker() -> None:
        nonlocal errors
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        while True:
            with lock:
                i = next_i[0]
                next_i[0] += 1
            if i >= n:
                break
            t_sched = t_start + i / rate_hz
            delay = t_sched - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            try:
                conn.request("GET", path)
                r = conn.getresponse()
                r.read()
                ok = r.status == 200
            except (OSError, http.client.HTTPException):
                ok = False
                conn.close()
                conn = http.client.HTTPConnection(host, int(port), timeout=10)
            with lock:
                if ok:
                    lat.append((time.perf_counter() - t_sched) * 1e3)
                else:
                    errors += 1
        conn.close()

    ths = [threading.Thread(target=worker) for _ in range(threads)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    achieved = n / (time.perf_counter() - t_start)
    return np.array(lat), errors, achieved


async def ws_viewers(base: str, token: str, n: int, seconds: float) -> list[dict]:
    url = base.replace("http", "ws") + f"/api/telemetry?token={token}"

    async def viewer() -> dict:
        frames, msgs, seq_gaps, msg_gaps, last_seq, last_msg = 0, 0, 0, 0, None, None
        async with websockets.connect(url, max_size=2**24) as ws:
            t_end = time.monotonic() + seconds
            t0 = time.monotonic()
            while time.monotonic() < t_end:
                try:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except TimeoutError:
                    continue
                msgs += 1
                if last_msg is not None and m["msg_seq"] != last_msg + 1:
                    msg_gaps += 1
                last_msg = m["msg_seq"]
                if m["type"] == "frames":
                    for f in m["frames"]:
                        if last_seq is not None and f["seq"] != last_seq + 1:
                            seq_gaps += 1
                        last_seq = f["seq"]
                    frames += len(m["frames"])
            dt = time.monotonic() - t0
        return {"frames_per_s": frames / dt, "msgs_per_s": msgs / dt, "seq_gaps": seq_gaps,
                "msg_gaps": msg_gaps}

    return await asyncio.gather(*[viewer() for _ in range(n)])


def log_writer_throughput(rows: int = 60_000) -> dict:
    """LogWriter on its own: one minute of 1 kHz rows pushed as fast as possible."""
    from brakebench.control.loop import LOG_COLUMNS
    from brakebench.runtime.logwriter import LogWriter

    with tempfile.TemporaryDirectory() as d:
        w = LogWriter(d)
        w.begin("bench", {"columns": list(LOG_COLUMNS)})
        row = tuple(float(i) for i in range(len(LOG_COLUMNS)))
        t0 = time.perf_counter()
        for _ in range(rows):
            w.row(row)
        t_rows = time.perf_counter() - t0
        w.end({"status": "completed"})
        w.wait_idle(120)
        t_all = time.perf_counter() - t0
        w.close()
        sizes = {p.suffix: p.stat().st_size for p in (Path(d) / "logs" / "bench").iterdir()
                 if p.suffix in (".arrows", ".parquet", ".csv")}
    return {"rows": rows, "row_call_us": 1e6 * t_rows / rows, "rows_per_s_to_disk": rows / t_all,
            "seconds_incl_parquet_csv": t_all, "sizes": sizes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    ap.add_argument("--rig", default="emulator", help="emulator (default) or fake")
    ap.add_argument("--rate", type=float, default=300.0, help="API requests per second")
    ap.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"),
                    help="emulator mode (default realtime, as make run)")
    ap.add_argument("--history", type=int, default=200,
                    help="finished experiments (with summaries) in the history (default 200)")
    ap.add_argument("--python", default=sys.executable,
                    help="interpreter to run the service with (default: this one)")
    args = ap.parse_args()
    T = args.seconds
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        seed_history(data, args.history)
        proc, base, token = start_service(data, args.rig, args.mode, args.python)
        try:
            c = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"},
                             timeout=30)
            c.headers["X-Bench-Lease"] = c.post("/api/control", json={"client": "bench"}).json()[
                "lease"]
            c.post("/api/walls", json={"point_m": [0.3, 0.0], "normal": [-1, 0],
                                       "stiffness_n_per_m": 1e5})
            total = 7 * T + 10
            doc = {"name": "bench", "duration_s": total,
                   "hand": {**HAND, "segments": [{**HAND["segments"][0],
                                                  "turns": total * 0.05 / (2 * np.pi * 0.04)}]}}
            if args.rig != "emulator":
                doc.pop("hand")
            eid = c.post("/api/experiments", json=doc).json()["id"]
            if c.get("/api/bench").json()["state"] == "faulted":
                print("note: the bench was faulted at start "
                      f"({c.get('/api/bench').json()['fault']}); reset", file=sys.stderr)
                c.post("/api/bench/reset-fault")
            c.post(f"/api/experiments/{eid}/run").raise_for_status()
            t_wait = time.monotonic() + 30
            while (c.get(f"/api/experiments/{eid}").json()["status"] != "running"
                   or c.get("/api/bench").json()["state"] != "running"):
                if time.monotonic() > t_wait:
                    raise SystemExit("the experiment did not start: "
                                     + json.dumps(c.get("/api/queue").json()["note"])
                                     + " / " + json.dumps(c.get("/api/bench").json()["fault"]))
                time.sleep(0.1)
            time.sleep(2.0)  # let the loop settle
            rows = []
            b = loop_figures(c)
            cpu0, t0 = cpu_s(proc.pid), time.monotonic()
            time.sleep(T)
            cpu1 = cpu_s(proc.pid)
            idle_cpu = (cpu1 - cpu0) / (time.monotonic() - t0) if cpu0 is not None else None
            rows.append(loop_row("loop alone (experiment running)", b, loop_figures(c)))
            api = []
            for path in ("/api/bench", "/api/queue", "/api/experiments"):
                b = loop_figures(c)
                cpu0, t0 = cpu_s(proc.pid), time.monotonic()
                lat, errors, achieved = api_load(base, args.rate, T, path)
                cpu1, dt = cpu_s(proc.pid), time.monotonic() - t0
                per_req = (None if idle_cpu is None or not len(lat) else
                           1e3 * (cpu1 - cpu0 - idle_cpu * dt) / (len(lat) + errors))
                api.append((path, lat, errors, achieved, per_req))
                rows.append(loop_row(f"during {args.rate:.0f} req/s GET {path}", b,
                                     loop_figures(c)))
            ws = {}
            for n in (1, 10):
                b = loop_figures(c)
                ws[n] = asyncio.run(ws_viewers(base, token, n, T))
                rows.append(loop_row(f"during {n} WebSocket viewer(s)", b, loop_figures(c)))
            c.post("/api/experiments/current/stop")
            t_wait = time.monotonic() + 60
            while (rec := c.get(f"/api/experiments/{eid}").json())["status"] == "running":
                if time.monotonic() > t_wait:
                    break
                time.sleep(0.2)
            log_dir = data / "logs" / eid
            if not log_dir.is_dir():
                raise SystemExit(f"no log directory; the experiment record: {json.dumps(rec)}")
            sizes = {p.name: p.stat().st_size for p in log_dir.iterdir() if p.is_file()}
            n_rows = None
            pq_file = log_dir / "telemetry.parquet"
            if pq_file.exists():
                import pyarrow.parquet as pq
                n_rows = pq.read_metadata(pq_file).num_rows
            c.close()
        finally:
            proc.send_signal(signal.SIGTERM)  # the service closes the bench and its children
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)  # its own session: nothing else is hit
                proc.wait()
            proc.stdout.close()
    print(f"# bench_service — rig {args.rig} ({args.mode}), {T:g} s per phase, "
          f"{os.cpu_count()} CPUs, load average {load_start:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end (shared machine: noisy); "
          f"service from {args.python}, history {args.history}\n")
    print("## API latency (paced load from a separate process; from scheduled send time)\n")
    print("| endpoint | offered req/s | achieved req/s | p50 ms | p99 ms | max ms | errors | "
          "service CPU ms/req |")
    print("|---|---|---|---|---|---|---|---|")
    for path, lt, er, ac, per_req in api:
        lt = lt if len(lt) else np.array([np.nan])
        print(f"| GET {path} | {args.rate:.0f} | {ac:.0f} | {np.percentile(lt, 50):.2f} | "
              f"{np.percentile(lt, 99):.2f} | {lt.max():.1f} | {er} | "
              f"{'–' if per_req is None else f'{per_req:.2f}'} |")
    print("\n## WebSocket delivery (decimated telemetry)\n")
    print("| viewers | frames/s per viewer (min / mean) | messages/s | frame seq gaps | "
          "message gaps |")
    print("|---|---|---|---|---|")
    for n, vs in ws.items():
        fr = [v["frames_per_s"] for v in vs]
        print(f"| {n} | {min(fr):.1f} / {np.mean(fr):.1f} | "
              f"{np.mean([v['msgs_per_s'] for v in vs]):.1f} | "
              f"{sum(v['seq_gaps'] for v in vs)} | {sum(v['msg_gaps'] for v in vs)} |")
    print("\n## The loop meanwhile (rate and overruns over each phase; lateness from the bench "
          "status, its last 2 s)\n")
    print("| phase | state | achieved Hz | lateness p50 µs | p99 µs | p99.9 µs | overruns (%) | "
          "missed (+) |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print("\n## Log of the run\n")
    print(f"experiment {rec['status']}, {n_rows} rows logged")
    if n_rows:
        per_min = 60_000 / n_rows
        print("\n| file | bytes | MiB per minute of 1 kHz telemetry |")
        print("|---|---|---|")
        arrows = sum(v for k, v in sizes.items() if k.endswith(".arrows"))
        for name, v in [("Arrow IPC stream segments", arrows)] + [
                (k, v) for k, v in sorted(sizes.items()) if k.endswith((".parquet", ".csv"))]:
            print(f"| {name} | {v} | {v * per_min / 2**20:.2f} |")
    lw = log_writer_throughput()
    print("\n## LogWriter alone (60 000 rows = 1 min at 1 kHz, pushed as fast as possible)\n")
    print("| row() per call µs | rows/s to disk incl. Parquet+CSV | total s | Arrow MiB | "
          "Parquet MiB | CSV MiB |")
    print("|---|---|---|---|---|---|")
    s = lw["sizes"]
    print(f"| {lw['row_call_us']:.2f} | {lw['rows_per_s_to_disk']:.0f} | "
          f"{lw['seconds_incl_parquet_csv']:.2f} | {s.get('.arrows', 0) / 2**20:.2f} | "
          f"{s.get('.parquet', 0) / 2**20:.2f} | {s.get('.csv', 0) / 2**20:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
