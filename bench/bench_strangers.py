"""The armed loop's rate beside strangers on the emulator's Modbus port.

    .venv/bin/python bench/bench_strangers.py [--seconds 10] [--holders 63] [--cases ...]

Starts the bench (``BenchClient``, realtime emulator at ``fifo`` as ``serve`` starts it; the
loop at SCHED_FIFO where permitted), arms it and, for each case, measures over ``--seconds``
the loop's achieved rate (cycles counted by the loop / wall time), its overruns, its state at
the end, and how many replies the strangers got per second:

* ``quiet`` — nobody else;
* ``pipeline`` — one client pipelining 200 reads of the input image at a time, without end;
* ``holders+pipeline`` — ``--holders`` idle connections as well (the slots they take).

Prints one Markdown row per case.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import struct
import sys
import tempfile
import threading
import time

from brakebench.device import registers as R
from brakebench.runtime.client import BenchClient

(RSPAN,) = R.DEFAULT_MAP.input_spans()
REPLY = 9 + 2 * RSPAN.count


def _fc3(tid: int) -> bytes:
    return struct.pack(">HHHBBHH", tid & 0xFFFF, 0, 6, RSPAN.unit_id, 3, RSPAN.address,
                       RSPAN.count)


def pipeline(port: int, stop: threading.Event, answered: list[int]) -> None:
    blob = b"".join(_fc3(i) for i in range(200))
    while not stop.is_set():
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port),
                                                                    timeout=10) as s:
            while not stop.is_set():
                s.sendall(blob)
                got = 0
                while got < 200 * REPLY:
                    k = len(s.recv(65536))
                    if not k:
                        raise ConnectionResetError
                    got += k
                answered[0] += got // REPLY


def measure(bench: BenchClient, seconds: float) -> dict:
    s0, t0 = bench.status(), time.monotonic()
    time.sleep(seconds)
    s1, t1 = bench.status(), time.monotonic()
    return {"hz": (s1["loop"]["cycles"] - s0["loop"]["cycles"]) / (t1 - t0),
            "overruns": s1["loop"]["overruns"] - s0["loop"]["overruns"],
            "state": s1["state"], "fault": s1["fault"]}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--holders", type=int, default=63)
    ap.add_argument("--cases", default="quiet,pipeline,holders+pipeline")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f}", file=sys.stderr)
    rows = []
    with tempfile.TemporaryDirectory() as d, BenchClient.spawn(
            rig="emulator", emulator_mode="realtime", data_dir=d,
            emulator_priority="fifo") as bench:
        t_end = time.monotonic() + 60
        while not bench.status()["rig"]["link_ok"]:
            if time.monotonic() > t_end:
                raise SystemExit("no link to the emulator")
            time.sleep(0.05)
        port = int(bench.status()["rig"]["url"].rsplit(":", 1)[1])
        for case in args.cases.split(","):
            if bench.status()["state"] != "armed":
                with contextlib.suppress(Exception):
                    bench.reset_fault()
                t_end = time.monotonic() + 30
                while True:
                    try:
                        bench.arm()
                        break
                    except Exception:  # noqa: BLE001 - not ready yet
                        if time.monotonic() > t_end:
                            raise
                        time.sleep(0.05)
            stop, answered, threads, holders = threading.Event(), [0], [], []
            if "holders" in case:
                for _ in range(args.holders):
                    with contextlib.suppress(OSError):
                        holders.append(socket.create_connection(("127.0.0.1", port)))
            if "pipeline" in case:
                threads.append(threading.Thread(target=pipeline, args=(port, stop, answered),
                                                daemon=True))
            for t in threads:
                t.start()
            time.sleep(0.5)
            a0 = answered[0]
            m = measure(bench, args.seconds)
            m["stranger_replies_per_s"] = (answered[0] - a0) / args.seconds
            stop.set()
            for t in threads:
                t.join(30)
            for h in holders:
                h.close()
            rows.append((case, m))
    print("| case | loop Hz | overruns | state at end | stranger replies/s |")
    print("|---|---|---|---|---|")
    for case, m in rows:
        state = m["state"] + (f" ({m['fault']})" if m["fault"] else "")
        print(f"| {case} | {m['hz']:.1f} | {m['overruns']} | {state} | "
              f"{m['stranger_replies_per_s']:.0f} |")
    print(f"load average at end: {os.getloadavg()[0]:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
