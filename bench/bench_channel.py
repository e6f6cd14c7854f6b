"""The page during an experiment start: telemetry and status while the bench starts the
experiment's emulator.

    BRAKEBENCH_NO_REALTIME=1 .venv/bin/python bench/bench_channel.py [--repeat 3] [--poll-hz 100]

Runs the service in this process with its bench (as ``bench/bench_faults.py`` does, without
real-time priority), a WebSocket telemetry viewer and a ``GET /api/bench`` poll (``--poll-hz``,
default 100; 0: none),
then queues and runs the §8 experiment (``examples/wall_following.json``), whose hand script
makes the bench start an emulator for it. Prints per run: the seconds from ``POST …/run`` to
the bench reading ``running``, the longest gap between telemetry frames from 0.5 s before the
run to 1 s after it was running, and the longest ``GET /api/bench``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_faults import AUTH, Telemetry, serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def one(poll_hz: float) -> dict:
    doc = json.loads((ROOT / "examples" / "wall_following.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        base, app, server, th = serve(Path(tmp), realtime=False)
        try:
            c = httpx.Client(base_url=base, headers=AUTH, timeout=60)
            t_end = time.monotonic() + 60
            while not c.get("/api/bench").json()["rig"].get("link_ok"):
                if time.monotonic() > t_end:
                    raise SystemExit("the bench has no link to its emulator")
                time.sleep(0.05)
            lease = {"X-Bench-Lease": c.post("/api/control", json={
                "client": "bench_channel", "force": True}).json()["lease"]}
            eid = c.post("/api/experiments", json=doc, headers=lease).json()["id"]
            tel = Telemetry(base)
            tel.start()
            time.sleep(1.0)
            calls: list[float] = []
            done = threading.Event()

            def poll() -> None:
                with httpx.Client(base_url=base, headers=AUTH, timeout=60) as pc:
                    while poll_hz > 0 and not done.is_set():
                        t = time.monotonic()
                        pc.get("/api/bench")
                        calls.append(time.monotonic() - t)
                        time.sleep(1.0 / poll_hz)

            p = threading.Thread(target=poll)
            p.start()
            t0 = time.monotonic()
            r = c.post(f"/api/experiments/{eid}/run", headers=lease)
            running = None
            while time.monotonic() - t0 < 60:
                if c.get("/api/bench").json()["state"] == "running":
                    running = time.monotonic() - t0
                    break
                time.sleep(0.05)
            time.sleep(1.0)
            done.set()
            p.join()
            tel.stop = True
            a = [t for t in tel.arrivals if t >= t0 - 0.5]
            gap = max((b - x for x, b in zip(a, a[1:], strict=False)), default=None)
            return {"run_status": r.status_code, "running_after_s": running,
                    "telemetry_gap_s": gap, "status_max_s": max(calls) if calls else None,
                    "status_calls": len(calls)}
        finally:
            server.should_exit = True
            th.join(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--poll-hz", type=float, default=100.0)
    args = ap.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("| run | POST run | running after s | longest telemetry gap s | longest GET /api/bench "
          "s | status calls |")
    print("|---:|---:|---:|---:|---:|---:|")
    f = lambda v: "never" if v is None else f"{v:.2f}"  # noqa: E731
    for i in range(args.repeat):
        r = one(args.poll_hz)
        print(f"| {i + 1} | {r['run_status']} | {f(r['running_after_s'])} | "
              f"{f(r['telemetry_gap_s'])} | {f(r['status_max_s'])} | {r['status_calls']} |",
              flush=True)
    print(f"# end {time.strftime('%H:%M:%S', time.gmtime())} UTC, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
