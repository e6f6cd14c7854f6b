"""HTTP load for ``brakebench timing --http-load RPS``: a FastAPI app under uvicorn, hammered.

``python -m brakebench.runtime.httpload --rps 300 --seconds 60`` serves a small FastAPI app (a
status endpoint returning a few hundred bytes of JSON, like the service's ``/api/bench``) on
127.0.0.1 and requests it ``rps`` times a second from an httpx client in the same process —
a busy web server in *another* interpreter than the control loop, as in production. Prints
one JSON line with the achieved request rate when done.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time

import httpx
import uvicorn
from fastapi import FastAPI


def _app() -> FastAPI:
    app = FastAPI()
    state = {"n": 0}

    @app.get("/api/bench")
    def bench() -> dict:
        state["n"] += 1
        return {"state": "idle", "fault": None, "n": state["n"],
                "loop": {"achieved_hz": 1000.0, "lateness_us": {"p50": 1, "p99": 2, "p999": 3}},
                "walls": [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0]}] * 4}

    return app


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rps", type=float, default=300.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(_app(), log_level="warning", access_log=False))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    while not server.started:
        time.sleep(0.01)
    print(json.dumps({"port": port}), flush=True)
    # several paced clients in parallel: one request's latency (e.g. a 40 ms delayed ACK on
    # loopback) must not cap the rate
    n_clients = 32
    counts = [0] * n_clients
    errors = [0] * n_clients
    t0 = time.perf_counter()

    def client_loop(j: int) -> None:
        period = n_clients / args.rps
        nxt = t0 + j * period / n_clients
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
            while time.perf_counter() - t0 < args.seconds:
                d = nxt - time.perf_counter()
                if d > 0:
                    time.sleep(d)
                nxt += period
                try:
                    client.get("/api/bench")
                    counts[j] += 1
                except httpx.HTTPError:
                    errors[j] += 1

    threads = [threading.Thread(target=client_loop, args=(j,), daemon=True)
               for j in range(n_clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    n = sum(counts)
    el = time.perf_counter() - t0
    server.should_exit = True
    t.join(5)
    print(json.dumps({"requests": n, "errors": sum(errors), "achieved_rps": n / el}), flush=True)


if __name__ == "__main__":
    main()
