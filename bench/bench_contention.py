"""What the bench costs, and whether its 1 kHz loop holds beside other work.

    .venv/bin/python bench/bench_contention.py [--seconds 60] [--cost-seconds 20]
        [--cases quiet,hogs,make-test,second-bench] [--skip-cost] [--keep-awake] [--json]

**Cost.** Starts ``brakebench serve`` as ``make run`` does (emulated rig in realtime mode,
nothing armed, nobody at the page) and reads every process of the bench from ``/proc/PID/stat``
(utime + stime) over ``--cost-seconds``: idle, then with the §8 experiment
(examples/wall_following.json, lengthened to cover the window) running at 1 kHz. Prints % of
one core per process and in total.

**Holding.** For each case, ``brakebench timing`` (the loop armed at 1 kHz over Modbus TCP
against the realtime emulator, its own processes) for ``--seconds``, with beside it:

* ``quiet`` — nothing;
* ``hogs`` — four CPU hogs at normal priority (``stress-ng --cpu 4`` where installed, else
  four Python busy loops);
* ``make-test`` — ``make test`` in a fresh clone of this checkout (its venv made beforehand,
  so the window covers the test run itself);
* ``second-bench`` — a second emulated bench, itself armed at 1 kHz (``brakebench timing``).

Meanwhile a probe runs ``python -c pass`` every second and records its wall time. Prints one
row per case: achieved rate, overruns, faults, lateness (skipped deadlines included), compute,
FC23 round trip, CPU of the measured bench, the loop thread's run-queue wait, the probe's
worst wall time and whether the targets (>= 99.5 % of the rate, overruns <= 0.5 %, no fault,
in-loop compute p99 <= 50 µs, ``python -c pass`` <= 0.5 s) held. The machine's load average
is printed before and after each case.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from brakebench.cli.cmd_timing import measure_timing
from brakebench.realtime.accounting import process_cpu_s

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "wall_following.json"


def _tree(root: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat", "rb") as f:
                    ppid = int(f.read().rsplit(b")", 1)[1].split()[1])
            except OSError:
                continue
            kids.setdefault(ppid, []).append(int(p))
    out, i = [root], 0
    while i < len(out):
        out += kids.get(out[i], [])
        i += 1
    return out


def _name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    text = " ".join(c.decode(errors="replace") for c in cmd)
    for key, label in (("benchproc", "bench process"), ("brakebench.emulator", "emulator"),
                       ("serve", "service")):
        if key in text:
            return label
    return Path(cmd[0].decode()).name if cmd and cmd[0] else "?"


def cpu_over(root: int, seconds: float) -> list[tuple[str, int, float]]:
    """(name, pid, % of one core) for every process in root's tree over ``seconds``."""
    pids = _tree(root)
    a = {p: process_cpu_s(p) for p in pids}
    t0 = time.monotonic()
    time.sleep(seconds)
    dt = time.monotonic() - t0
    out = []
    for p in pids:
        b = process_cpu_s(p)
        if a[p] is not None and b is not None:
            out.append((_name(p), p, 100.0 * (b - a[p]) / dt))
    return out


def start_service(data: Path, plant_engine: str = "auto", idle_rate_hz: float | None = None
                  ) -> tuple[subprocess.Popen, str, str]:
    extra = ["--idle-rate-hz", str(idle_rate_hz)] if idle_rate_hz else []
    p = subprocess.Popen([sys.executable, "-m", "brakebench", "serve", "--port", "0",
                          "--data-dir", str(data), "--plant-engine", plant_engine, *extra],
                         stdout=subprocess.PIPE, text=True,
                         cwd=data.parent, start_new_session=True)
    line = p.stdout.readline()
    m = re.search(r"(http://[^/]+)/ui/#token=(\S+)", line)
    if not m:
        p.kill()
        raise SystemExit(f"the service did not start: {line!r}")
    return p, m.group(1), m.group(2)


def _wait(pred, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.2)
    return False


def bench_cost(seconds: float, plant_engine: str = "auto", idle_rate_hz: float | None = None
               ) -> dict:
    with tempfile.TemporaryDirectory(prefix="brakebench-cost-") as tmp:
        proc, base, token = start_service(Path(tmp) / "data", plant_engine, idle_rate_hz)
        try:
            c = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"},
                             timeout=30)
            if not _wait(lambda: c.get("/api/bench").json()["rig"]["link_ok"], 60):
                raise SystemExit("the bench did not come up")
            time.sleep(2.0)
            idle = cpu_over(proc.pid, seconds)
            lease = c.post("/api/control", json={"client": "bench_contention"}).json()["lease"]
            c.headers["X-Bench-Lease"] = lease
            doc = json.loads(EXAMPLE.read_text())
            doc["duration_s"] = seconds + 15.0
            if "hand" in doc:  # the hand script must last as long: hold at its end
                doc["hand"].setdefault("segments", []).append(
                    {"kind": "hold", "duration_s": seconds + 15.0})
            rec = c.post("/api/experiments", json=doc)
            rec.raise_for_status()
            eid = rec.json()["id"]
            c.post(f"/api/experiments/{eid}/run").raise_for_status()
            if not _wait(lambda: c.get("/api/bench").json()["state"] == "running", 60):
                raise SystemExit(f"the §8 experiment did not start: {c.get('/api/bench').json()}")
            time.sleep(2.0)
            armed = cpu_over(proc.pid, seconds)
            st = c.get("/api/bench").json()
            c.post(f"/api/experiments/{eid}/cancel")
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    return {"idle": idle, "armed": armed, "armed_state": st["state"],
            "armed_rate_hz": st["loop"]["achieved_hz"], "fault": st["fault"]}


def print_cost(r: dict, seconds: float, engine: str = "auto", idle_rate_hz=None) -> None:
    rate = f" --idle-rate-hz {idle_rate_hz:g}" if idle_rate_hz else ""
    print(f"\n## Cost: `brakebench serve --plant-engine {engine}{rate}` (emulated rig, realtime), "
          f"{seconds:g} s per phase, load {' '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    print("| process | idle, nothing armed [% of one core] | §8 running at 1 kHz [%] |")
    print("|---|---:|---:|")
    order = {"service": 0, "bench process": 1, "emulator": 2}
    names = sorted({n for n, _, _ in r["idle"] + r["armed"]},
                   key=lambda n: (order.get(n, 3), n))
    tot_i = tot_a = 0.0
    for n in names:
        i = sum(v for m, _, v in r["idle"] if m == n)
        a = sum(v for m, _, v in r["armed"] if m == n)
        tot_i += i
        tot_a += a
        print(f"| {n} | {i:.1f} | {a:.1f} |")
    print(f"| **total** | **{tot_i:.1f}** | **{tot_a:.1f}** |")
    bench_i = sum(v for m, _, v in r["idle"] if m in ("bench process", "emulator"))
    bench_a = sum(v for m, _, v in r["armed"] if m in ("bench process", "emulator"))
    print(f"\nbench process + emulator: idle {bench_i:.1f} % (target <= 10), §8 at 1 kHz "
          f"{bench_a:.1f} % (target <= 40); loop during §8: {r['armed_rate_hz']:.1f} Hz, "
          f"state {r['armed_state']}" + (f" ({r['fault']})" if r["fault"] else ""))


def _hogs_cmd(n: int) -> str:
    if shutil.which("stress-ng"):
        return f"stress-ng --cpu {n} --quiet"
    loop = "while True: pass"
    return " & ".join([f"{sys.executable} -c '{loop}'"] * n) + " & wait"


def _make_test_clone(tmp: Path) -> str:
    clone = tmp / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    print(f"(preparing {clone}: make install, untimed)", flush=True)
    done = subprocess.run(["make", "-C", str(clone), "install"], stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    if done.returncode:  # its output only when it failed: pip's warnings are not the benchmark's
        sys.stderr.write(done.stderr)
        raise SystemExit(f"make install in {clone} failed (exit code {done.returncode})")
    return f"make -C {clone} test"


def bench_cases(cases: list[str], seconds: float,
                keep_awake: bool = False) -> list[tuple[str, dict, tuple, tuple]]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="brakebench-contention-") as tmp:
        for case in cases:
            if case == "quiet":
                cmd = None
            elif case == "hogs":
                cmd = _hogs_cmd(4)
            elif case == "make-test":
                cmd = _make_test_clone(Path(tmp))
            elif case == "second-bench":
                cmd = (f"{sys.executable} -m brakebench timing --rate 1000 "
                       f"--seconds {seconds + 20:g} --json")
            else:
                raise SystemExit(f"--cases: unknown case {case!r}")
            before = os.getloadavg()
            r = measure_timing(1000.0, seconds, beside=cmd, settle_s=5.0 if cmd else 1.0,
                               keep_awake=keep_awake)
            rows.append((case, r, before, os.getloadavg()))
            print(f"({case} done: {r['achieved_hz']:.1f} Hz)", flush=True)
    return rows


#: the holding targets beyond ``brakebench timing``'s (rate, overruns, faults)
MAX_COMPUTE_P99_US = 50.0
MAX_PROBE_S = 0.5


def holding_missed(r: dict) -> list[str]:
    """Every holding target a case missed: ``brakebench timing``'s, the in-loop compute p99
    and the probe's worst ``python -c pass``."""
    missed = list(r["targets"]["missed"])
    p99 = (r.get("compute_us") or {}).get("p99")
    if p99 is None or p99 > MAX_COMPUTE_P99_US:
        missed.append(f"compute p99 {'-' if p99 is None else f'{p99:.0f}'} µs > "
                      f"{MAX_COMPUTE_P99_US:g} µs")
    probe = (r.get("beside") or {}).get("probe_max_s")
    if probe is not None and probe > MAX_PROBE_S:
        missed.append(f"`python -c pass` {probe:.2f} s > {MAX_PROBE_S:g} s")
    return missed


def print_cases(rows, seconds: float, keep_awake: bool = False) -> None:
    print(f"\n## Holding: the loop armed at 1 kHz for {seconds:g} s beside other work"
          + (", keep-awake on" if keep_awake else "") + "\n")
    print("| beside | load 1-min before/after | achieved Hz | overruns % | faults | lateness "
          "p50/p99/p99.9 µs | compute p50/p99 µs | FC23 p50/p99 µs | CPU bench+emulator % "
          "| loop run-queue wait ms/s | steal on the loop's CPU % | `python -c pass` max s "
          "| targets |")
    print("|---|---|---:|---:|---:|---|---|---|---:|---:|---:|---:|---|")
    g = lambda d, k: "-" if d.get(k) is None else f"{d[k]:.0f}"  # noqa: E731
    for case, r, before, after in rows:
        lt, ct, rt = r["lateness_us"], r["compute_us"], r["roundtrip_us"]
        cost = (r.get("cost") or {}).get("total_cpu_pct")
        wait = r["realtime"].get("loop_wait_ms_per_s")
        probe = (r.get("beside") or {}).get("probe_max_s")
        steal = (r.get("steal_pct") or {}).get("loop_cpu")
        missed = holding_missed(r)
        print(f"| {case} | {before[0]:.1f}/{after[0]:.1f} | {r['achieved_hz']:.1f} | "
              f"{r['overrun_pct']:.2f} | {r['faults']} | {g(lt, 'p50')}/{g(lt, 'p99')}/"
              f"{g(lt, 'p999')} | {g(ct, 'p50')}/{g(ct, 'p99')} | {g(rt, 'p50')}/{g(rt, 'p99')} "
              f"| {'-' if cost is None else f'{cost:.1f}'} | "
              f"{'-' if wait is None else f'{wait:.1f}'} | "
              f"{'-' if steal is None else f'{steal:.2f}'} | "
              f"{'-' if probe is None else f'{probe:.2f}'} | "
              f"{'met' if not missed else 'MISSED: ' + '; '.join(missed)} |")
    for case, r, _, _ in rows:  # what latched, in words (the table counts them)
        for reason in r.get("fault_reasons", [])[:5]:
            print(f"\n{case}: fault: {reason}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per loaded case (default 60)")
    ap.add_argument("--cost-seconds", type=float, default=20.0, help="per cost phase (20)")
    ap.add_argument("--cases", default="quiet,hogs,make-test,second-bench")
    ap.add_argument("--skip-cost", action="store_true")
    ap.add_argument("--keep-awake", action="store_true",
                    help="the measured bench keeps every CPU from halting (brakebench serve "
                         "--keep-awake): the holding cases only")
    ap.add_argument("--idle-rates-hz", default="",
                    help="comma-separated idle loop rates to cost, one after the other (default: "
                         "the bench's)")
    ap.add_argument("--plant-engines", default="auto",
                    help="comma-separated emulator plant engines to cost, one after the other "
                         "(auto, python, compiled; default auto)")
    ap.add_argument("--json", action="store_true", help="also print the raw results")
    args = ap.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}, {os.cpu_count()} CPUs, load "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if not args.skip_cost:
        rates = [float(x) for x in args.idle_rates_hz.split(",") if x] or [None]
        for engine in [e for e in args.plant_engines.split(",") if e]:
            for rate in rates:
                cost = bench_cost(args.cost_seconds, engine, rate)
                print_cost(cost, args.cost_seconds, engine, rate)
            if args.json:
                print(json.dumps(cost))
    cases = [c for c in args.cases.split(",") if c]
    if cases:
        rows = bench_cases(cases, args.seconds, args.keep_awake)
        print_cases(rows, args.seconds, args.keep_awake)
        if args.json:
            print(json.dumps([{"case": c, **r, "holding_missed": holding_missed(r)}
                              for c, r, _, _ in rows]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
