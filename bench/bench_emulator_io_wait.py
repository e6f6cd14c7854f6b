"""Block vs poll receive wait (device profile ``io_wait``): the loop's round trip and compute.

Run: ``.venv/bin/python bench/bench_emulator_io_wait.py [--seconds 20] [--runs 2]
[--emulator-priority P]``

Each run is ``brakebench timing --rate 1000 --seconds S [--emulator-priority P] --profile P``
(the same ``measure_timing``: the loop at 1 kHz in its own bench process, the emulator in realtime
mode in another, one FC23 per cycle) with a device profile whose only field is ``io_wait``; the
modes alternate (block, poll, block, poll, ...) so that a change in machine load hits both.
Prints one row per run (µs) and the load average before each.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=2, help="runs per mode (default 2)")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--emulator-priority", choices=("normal", "high", "fifo"), default="fifo")
    ap.add_argument("--modes", default="block,poll")
    ap.add_argument("--json", action="store_true", help="also print each run's JSON")
    args = ap.parse_args()

    from brakebench.cli import cmd_run, cmd_timing

    tmp = Path(tempfile.mkdtemp(prefix="brakebench-io-wait-"))
    rows = []
    modes = args.modes.split(",")
    print(f"loop {args.rate:g} Hz, {args.seconds:g} s per run, "
          f"emulator_priority={args.emulator_priority}")
    print(f"{'mode':6s} {'load':>5s} {'rt p50':>7s} {'rt p99':>7s} {'rt p99.9':>8s} "
          f"{'cmp p50':>7s} {'cmp p99':>7s} {'late p99':>8s} {'achieved':>9s} {'overruns':>8s}")
    for _ in range(args.runs):
        for mode in modes:
            prof = tmp / f"{mode}.json"
            prof.write_text(json.dumps({"name": f"emulator-{mode}", "io_wait": mode}))
            load = os.getloadavg()[0]
            r = cmd_timing.measure_timing(args.rate, args.seconds,
                                          emulator_priority=args.emulator_priority,
                                          profile=str(prof))
            if r.get("device", {}).get("io_wait") not in (None, mode):
                raise SystemExit(f"profile not applied: {r['device']}")
            rt, cp, la = r["roundtrip_us"], r["compute_us"], r["lateness_us"]
            rows.append((mode, r))
            print(f"{mode:6s} {load:5.2f} {rt['p50']:7.0f} {rt['p99']:7.0f} {rt['p999']:8.0f} "
                  f"{cp['p50']:7.1f} {cp['p99']:7.1f} {la['p99']:8.0f} "
                  f"{r['achieved_hz']:9.1f} {r['overrun_pct']:7.2f}%", flush=True)
            if args.json:
                print(json.dumps(cmd_run._clean(r)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
