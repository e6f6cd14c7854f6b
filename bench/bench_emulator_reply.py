"""Where the emulator's FC23 reply time goes (realtime mode, its own process).

Run: ``.venv/bin/python bench/bench_emulator_reply.py [-n 5000] [--fifo]``

A plain pymodbus sync client sends one FC23 (write the command block, read the input block)
per millisecond to an emulator child process started with phase timers (perf_counter) around
the request handling (``pdu``: the realtime plant catch-up to the request's arrival, parse,
write, read, encode: the reply path), the catch-up alone (``catchup``) and the whole
``data_received`` callback. ``sample_age`` is wall time minus plant time of the state a reply
carries. ``--fifo`` runs both processes at SCHED_FIFO 40 (needs root).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pct(v: list[float]) -> str:
    v = sorted(v)
    n = len(v)
    return f"{v[n // 2]:7.0f} {v[int(n * 0.9)]:7.0f} {v[int(n * 0.99)]:7.0f} {n:7d}"


def serve(argv: list[str]) -> int:
    """Child: the emulator CLI with phase timers; prints the samples (us) on exit."""
    import atexit

    from brakebench.emulator import modbus_tcp, rig, server

    clock = time.perf_counter
    stats: dict[str, list[float]] = {"pdu": [], "catchup": [], "data_received": [], "age": []}

    def wrap_on_request(f):
        def on_request(self, now_s):
            t = clock()
            f(self, now_s)
            stats["catchup"].append((clock() - t) * 1e6)

        return on_request

    def wrap_read(f):
        def read(self, unit, address, count, now_s):
            words = f(self, unit, address, count, now_s)
            stats["age"].append((now_s - self.t0_wall_s - self.state.t_s) * 1e6)
            return words

        return read

    def wrap_pdu(f):
        def handle(*a):
            t = clock()
            r = f(*a)
            stats["pdu"].append((clock() - t) * 1e6)
            return r

        return handle

    def wrap_dr(f):
        def data_received(self, data):
            t = clock()
            f(self, data)
            stats["data_received"].append((clock() - t) * 1e6)

        return data_received

    rig.EmulatedRig.on_request = wrap_on_request(rig.EmulatedRig.on_request)
    rig.EmulatedRig.read = wrap_read(rig.EmulatedRig.read)
    modbus_tcp.handle_pdu = wrap_pdu(modbus_tcp.handle_pdu)
    P = modbus_tcp.ModbusServerProtocol
    P.data_received = wrap_dr(P.data_received)

    def dump() -> None:
        for k, v in stats.items():
            print(k, *(f"{x:.1f}" for x in v), file=sys.stderr, flush=True)

    atexit.register(dump)
    return server.main(argv)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=5000, help="FC23 transactions (default 5000)")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO 40 for both processes")
    args = ap.parse_args()
    from brakebench.device import registers as R
    from pymodbus.client import ModbusTcpClient

    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
    cmd = [sys.executable, __file__, "--serve", "--port", "0", "--mode", "realtime"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    port = int(line.split("listening on", 1)[1].split()[0].rsplit(":", 1)[1])
    m = R.DEFAULT_MAP
    cmd_sig, inp_sig = m.block("command"), m.block("input")
    wa = min(s.address for s in cmd_sig)
    wc = max(s.end for s in cmd_sig) - wa
    ra = min(s.address for s in inp_sig)
    rc = max(s.end for s in inp_sig) - ra
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=0.05, retries=0)
    client.connect()
    rts: list[float] = []
    nxt = time.perf_counter()
    for i in range(args.n):
        nxt += 0.001
        d = nxt - time.perf_counter()
        if d > 2e-4:
            time.sleep(d - 2e-4)
        while time.perf_counter() < nxt:
            pass
        t = time.perf_counter()
        rr = client.readwrite_registers(
            read_address=ra,
            read_count=rc,
            write_address=wa,
            values=[0, i & 0xFFFF, *([0] * (wc - 2))],
            device_id=cmd_sig[0].unit_id,
        )
        rts.append((time.perf_counter() - t) * 1e6)
        if rr.isError():
            raise SystemExit(f"FC23 failed: {rr}")
    client.close()
    proc.terminate()
    _, err = proc.communicate(10)
    print(f"{args.n} FC23 at 1 kHz, fifo={args.fifo}, load {os.getloadavg()[0]:.2f}")
    print(f"{'us':24s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'n':>7s}")
    print(f"{'client roundtrip':24s} {_pct(rts)}")
    for row in err.splitlines():
        name, *vals = row.split()
        if vals and name in ("pdu", "catchup", "data_received", "age"):
            label = {"age": "sample_age"}.get(name, "server " + name)
            print(f"{label:24s} {_pct([float(x) for x in vals])}")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--serve"]:
        sys.exit(serve(sys.argv[2:]))
    sys.exit(main())
