"""The realtime emulator's CPU per request: one FC23 of the bench's cycle, from the server
connection's ``data_received`` to the reply handed to the transport, on the §8 scene with the
compiled plant, one request per millisecond of plant time.

Three request paths, each on its own rig with the same request sequence and clock:

* ``lane``: the server as it runs (the cycle's FC23 in one rig call, ``EmulatedRig.fc23_cycle``;
  the catch-up in one compiled call, ``kernels.plant.catch_up``);
* ``handle_pdu``: the lane off (``fc23_lane = None``): the generic ``handle_pdu`` path;
* ``handle_pdu, Python catch-up``: also the compiled catch-up off (``can_catch_up = False``):
  the catch-up loop in Python, a compiled call per batch of steps.

Each is timed back to back ("warm") and with a 0.8 ms sleep before each request ("after a
sleep": what a server answering one request per control period sees; Python that ran warm costs
about twice as much then). CPU is the thread's own (``time.thread_time``), per request. The
replies' SHA-1 must be the same on all three paths: they are the same computation.

    .venv/bin/python bench/bench_emulator_request.py [-n 3000]

Run on a quiet machine; the load average is printed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _requests(n: int) -> list[bytes]:
    from brakebench.device.fc23 import Fc23Link
    from brakebench.device.modbus import ModbusDevice
    from brakebench.device.protocol import BrakeCommand

    dev = ModbusDevice("127.0.0.1", 1)
    ((unit, (start, words)),) = dev._command_words(BrakeCommand((0.0,) * 4, 1, True)).items()
    sp = dev._in_spans[0]
    link = Fc23Link("x", 1, unit, sp.address, sp.count, start, len(words), 0.01)
    out = []
    for i in range(n):
        cur = (0.3 if (i // 500) % 2 else 0.0, 0.2, 0.0, 0.0)
        ((_, (_, w)),) = dev._command_words(BrakeCommand(cur, (i + 1) & 0xFFFF, True)).items()
        out.append(link.request_frame(i & 0xFFFF, w))
    return out


def _run(path: str, reqs: list[bytes], warmup: int, sleep_s: float) -> tuple[np.ndarray, str]:
    from brakebench.emulator.modbus_tcp import Arbiter, ListTransport, ModbusServerProtocol
    from brakebench.emulator.server import build_rig

    doc = json.loads((ROOT / "examples" / "wall_following.json").read_text())
    doc["hand"]["segments"].append({"kind": "hold", "duration_s": 100})
    t0 = 1000.0
    rig = build_rig(script=doc, mode="realtime", now_s=t0, plant_engine="compiled")
    if path != "lane":
        rig.fc23_lane = None
    if path == "python catch-up":
        rig.plant.can_catch_up = False
    clock = [t0]
    proto = ModbusServerProtocol(rig, set(), lambda: clock[0], None, Arbiter(rig))
    proto.connection_made(ListTransport())
    cpu = np.empty(len(reqs) - warmup)
    tt, sleep = time.thread_time, time.sleep
    for i, frame in enumerate(reqs):
        clock[0] = t0 + 1e-3 * (i + 1)
        if i >= warmup and sleep_s:
            sleep(sleep_s)
        c0 = tt()
        proto.data_received(frame)
        if i >= warmup:
            cpu[i - warmup] = tt() - c0
    return cpu * 1e6, hashlib.sha1(b"".join(proto.transport.out)).hexdigest()[:12]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=3000, help="timed requests per case (default 3000)")
    args = ap.parse_args()
    if args.n < 10:
        print("error: -n must be at least 10", file=sys.stderr)
        return 2
    warmup = 300
    reqs = _requests(args.n + warmup)
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, {os.cpu_count()} CPUs, "
          f"load {' '.join(open('/proc/loadavg').read().split()[:3])}")
    print(f"emulator request path, §8 scene, compiled plant, {args.n} requests per case "
          "(1 ms of plant time apart), thread CPU per request\n")
    print("| path | warm p50 / p90 µs | after a 0.8 ms sleep p50 / p90 µs | replies SHA-1 |")
    print("|---|---|---|---|")
    shas = set()
    for path in ("lane", "handle_pdu", "python catch-up"):
        warm, sha_w = _run(path, reqs, warmup, 0.0)
        cold, sha_c = _run(path, reqs, warmup, 8e-4)
        shas |= {sha_w, sha_c}
        name = {"lane": "lane (as served)", "handle_pdu": "handle_pdu",
                "python catch-up": "handle_pdu, Python catch-up"}[path]
        print(f"| {name} | {np.percentile(warm, 50):.0f} / {np.percentile(warm, 90):.0f} | "
              f"{np.percentile(cold, 50):.0f} / {np.percentile(cold, 90):.0f} | {sha_w} |")
    print(f"\nload {' '.join(open('/proc/loadavg').read().split()[:3])}; replies "
          + ("identical on every path" if len(shas) == 1 else f"DIFFER: {sorted(shas)}"))
    return 0 if len(shas) == 1 else 1


if __name__ == "__main__":
    sys.exit(main())
