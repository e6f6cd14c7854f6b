"""``brakebench timing`` (cyclictest-style): the loop's timing against the emulator.

* ``timing [--rate HZ] [--seconds S] [--http-load RPS] [--beside CMD] [--json] [--rig …]`` —
  arms the loop (no walls, so zero currents) over Modbus TCP against the emulator in realtime
  mode (its own processes) and reports achieved rate, wake-up lateness p50/p99/p99.9 (skipped
  deadlines included), overruns, FC23 round trip, compute per cycle, faults latched, the CPU
  of the bench processes and the real-time settings obtained. ``--http-load`` adds a FastAPI
  process answering RPS requests per second, ``--beside`` any command, while it measures.
  Exit 0 when :data:`TIMING_TARGETS` were met, 1 when not (or when the bench faulted).

It drives the bench process through :class:`brakebench.runtime.client.BenchClient`;
:func:`measure_timing` is what the benchmarks in ``bench/`` call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from brakebench.control.model.enums import PRIORITIES
from brakebench.control.model.limits import CONTROL_RATE_RANGE_HZ

from .cmd_run import _bench_errors_as_one_line, _clean


def _start_http_load(rps: float, seconds: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "brakebench.runtime.httpload", "--rps", str(rps),
                          "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline()
    if "port" not in line:
        p.kill()
        raise OSError("http load process did not start")
    return p


#: what ``brakebench timing`` holds a run to (exit code 1 when missed): achieved rate at least
#: this share of the asked rate, overruns at most this share of cycles, no fault
TIMING_TARGETS = {"min_rate_pct": 99.5, "max_overrun_pct": 0.5}


class Beside:
    """A command run beside a timing measurement (its own process group, ended afterwards) and a
    probe of the host's responsiveness: the wall time of ``python3 -c pass``, every second."""

    def __init__(self, cmd: str | None):
        import threading

        self.cmd = cmd
        self.proc = None
        if cmd:
            self.proc = subprocess.Popen(cmd, shell=True, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL, start_new_session=True)
        self.probe_s: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._probe, daemon=True, name="probe")
        self._thread.start()

    def _probe(self) -> None:
        while not self._stop.wait(1.0):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-S", "-c", "pass"], check=False)
            self.probe_s.append(time.perf_counter() - t)

    def stop(self) -> dict:
        import os
        import signal

        self._stop.set()
        self._thread.join(30)
        rc = None
        if self.proc is not None:
            rc = self.proc.poll()
            if rc is None:
                try:
                    os.killpg(self.proc.pid, signal.SIGTERM)
                    self.proc.wait(10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(10)
        p = sorted(self.probe_s)
        return {"command": self.cmd, "exited_early_with": rc,
                "probe_runs": len(p), "probe_max_s": p[-1] if p else None,
                "probe_p50_s": p[len(p) // 2] if p else None}


def measure_timing(rate_hz: float, seconds: float, http_rps: float = 0.0, rig: str = "emulator",
                   design: str = "after", realtime: bool = True,
                   plant_step_s: float | None = None, emulator_priority: str = "fifo",
                   profile: str | None = None, keep_awake: bool = False,
                   beside: str | None = None, settle_s: float = 1.0,
                   spin_quantile: float | None = None) -> dict:
    """Arm the bench (no walls: zero currents; every cycle one FC23 at the full rate), measure
    for ``seconds`` while ``beside`` runs, and return the loop's figures, the faults latched
    meanwhile, the CPU cost of the bench processes and the responsiveness probe."""
    from brakebench.realtime.accounting import cpu_steal_s, host_steal_s
    from brakebench.runtime.client import BenchClient

    with tempfile.TemporaryDirectory(prefix="brakebench-timing-") as tmp:
        opts = {"plant_step_s": plant_step_s} if plant_step_s else None
        client = BenchClient.spawn(rig=rig, design=design, emulator_mode="realtime",
                                   data_dir=tmp, rate_hz=rate_hz, realtime=realtime,
                                   profile=profile, keep_awake=keep_awake,
                                   emulator_options=opts, emulator_priority=emulator_priority,
                                   spin_quantile=spin_quantile,
                                   # this process stays where it is, so what runs beside
                                   # starts where any other program would: on every CPU
                                   keep_off=False)
        load = side = None
        try:
            time.sleep(settle_s)  # let both processes settle
            t_end = time.monotonic() + 10.0
            while True:  # a slow start may have latched a fault: clear it, then arm
                st = client.status()
                try:
                    if st["state"] == "faulted" and st["rig"]["link_ok"]:
                        client.reset_fault()
                    elif st["state"] == "idle" and st["rig"]["link_ok"]:
                        client.arm()
                        break
                except Exception:  # noqa: BLE001 - retried until the deadline
                    if time.monotonic() > t_end:
                        raise
                if time.monotonic() > t_end:
                    raise ValueError(f"timing: the bench did not become ready to arm within "
                                     f"10 s (state {st['state']}, fault {st['fault']})")
                time.sleep(0.1)
            side = Beside(beside)
            if http_rps > 0:
                load = _start_http_load(http_rps, seconds + 2.0)
            faults0 = len(client.status()["faults"])
            n_faults0 = client.timing()["fault_count"]
            t0 = client.timing()
            loop_cpu = (t0["realtime"].get("cpus") or {}).get("loop")
            steal0 = (host_steal_s(), cpu_steal_s(loop_cpu) if loop_cpu is not None else None)
            w0 = time.monotonic()
            client.status()  # starts the CPU window
            windows = _sample_windows(client, seconds)
            st = client.status()
            t1 = client.timing()
            steal1, w1 = (host_steal_s(), cpu_steal_s(loop_cpu) if loop_cpu is not None
                          else None), time.monotonic()
            t1 = client.timing(window=max(2, t1["cycles"] - t0["cycles"]))
        finally:
            beside_result = side.stop() if side is not None else None
            try:
                client.disarm()
            except Exception:  # noqa: BLE001 - faulted or gone: nothing to disarm
                pass
            client.close()
            load_result = None
            if load is not None:
                out, _ = load.communicate(timeout=60)
                lines = [ln for ln in out.splitlines() if ln.strip()]
                load_result = json.loads(lines[-1]) if lines else None
    cycles = t1["cycles"] - t0["cycles"]
    new_faults = st["faults"][faults0:] if t1["fault_count"] - n_faults0 <= 10 else st["faults"]
    r = {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "http_load_rps": http_rps,
        "emulator_plant_step_s": plant_step_s,
        "emulator_priority": t1.get("emulator_priority"),
        "http_load": load_result,
        "beside": beside_result,
        "achieved_hz": t1["achieved_hz_window"] if "achieved_hz_window" in t1 else None,
        "cycles": cycles,
        "overruns": t1["overruns"] - t0["overruns"],
        "overrun_pct": 100.0 * (t1["overruns"] - t0["overruns"]) / max(1, cycles),
        "missed_cycles": t1["missed_cycles"] - t0["missed_cycles"],
        "io_errors": t1["io_errors"] - t0["io_errors"],
        "link_down_cycles": t1["link_down_cycles"] - t0["link_down_cycles"],
        "faults": t1["fault_count"] - n_faults0,
        "fault_reasons": [f[2] for f in new_faults],
        "lateness_us": t1["lateness_us"],
        "period_us": t1["period_us"],
        "roundtrip_us": t1["roundtrip_us"],
        "compute_us": t1["compute_us"],
        "realtime": {**t1["realtime"], **{k: st["realtime"].get(k) for k in
                                          ("loop_wait_ms_per_s", "throttled", "steal_pct")}},
        "cost": st.get("cost"),
        # the hypervisor's steal over the window, % of the loop's CPU and of all CPUs
        "steal_pct": {"loop_cpu": _pct(steal0[1], steal1[1], w1 - w0),
                      "all_cpus": _pct(steal0[0], steal1[0], (w1 - w0) * (os.cpu_count() or 1))},
        "windows": windows,
        "spin_us": st["loop"].get("spin_us"),
        "device": t1["device"],
        "state": st["state"],
        "fault": st["fault"],
    }
    r["targets"] = timing_verdict(r)
    return r


def _pct(a: float | None, b: float | None, over_s: float) -> float | None:
    return None if a is None or b is None or over_s <= 0 else 100.0 * (b - a) / over_s


def _sample_windows(client, seconds: float) -> list[dict]:
    """The bench's 1 s windows over the run: run-queue waits of the loop thread and of the
    emulator, and the fault count, so that a fault can be read against what waited when."""
    out = []
    t_end = time.monotonic() + seconds
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            return out
        time.sleep(min(1.0, left))
        st = client.status()
        rt = st["realtime"]
        out.append({"t_s": round(seconds - max(0.0, t_end - time.monotonic()), 2),
                    "loop_wait_ms_per_s": rt.get("loop_wait_ms_per_s"),
                    "emulator_wait_ms_per_s": rt.get("emulator_wait_ms_per_s"),
                    "faults": len(st["faults"]), "state": st["state"]})


def timing_verdict(r: dict) -> dict:
    """Which of :data:`TIMING_TARGETS` a timing result missed (empty ``missed``: all met)."""
    missed = []
    if r["achieved_hz"] is None or r["achieved_hz"] < r["rate_hz"] * TIMING_TARGETS[
            "min_rate_pct"] / 100:
        missed.append(f"achieved {r['achieved_hz'] or 0:.1f} Hz < "
                      f"{TIMING_TARGETS['min_rate_pct']:g} % of {r['rate_hz']:g} Hz")
    if r["overrun_pct"] > TIMING_TARGETS["max_overrun_pct"]:
        missed.append(f"overruns {r['overrun_pct']:.2f} % > {TIMING_TARGETS['max_overrun_pct']} %")
    if r["faults"] or r["state"] == "faulted":
        missed.append(f"{r['faults']} fault(s) latched"
                      + (f", ended {r['state']} ({r['fault']})" if r["state"] == "faulted"
                         else ""))
    return {**TIMING_TARGETS, "missed": missed}


def cmd_timing(args: argparse.Namespace) -> int:
    return _bench_errors_as_one_line(_timing, args)


def _timing(args: argparse.Namespace) -> int:
    lo, hi = CONTROL_RATE_RANGE_HZ
    if not lo <= args.rate <= hi:
        raise ValueError(f"--rate: must be in [{lo:g}, {hi:g}] Hz, got {args.rate:g}")
    if not 1 <= args.seconds <= 3600:
        raise ValueError(f"--seconds: must be in [1, 3600] s, got {args.seconds:g}")
    if not 0 <= args.http_load <= 5000:
        raise ValueError(f"--http-load: must be in [0, 5000] req/s, got {args.http_load:g}")
    if args.spin_quantile is not None and not 0 <= args.spin_quantile <= 1:
        raise ValueError(f"--spin-quantile: must be in [0, 1], got {args.spin_quantile:g}")
    r = _clean(measure_timing(args.rate, args.seconds, args.http_load, args.rig, args.design,
                              not args.no_rt, args.plant_step_s, args.emulator_priority,
                              args.profile, args.keep_awake, args.beside,
                              spin_quantile=args.spin_quantile))
    if args.json:
        print(json.dumps(r))
    else:
        print_timing(r)
    return 1 if r["targets"]["missed"] else 0


def print_timing(r: dict) -> None:
    f = lambda d, k: "-" if d.get(k) is None else f"{d[k]:.0f}"  # noqa: E731
    print(f"loop {r['rate_hz']:g} Hz armed for {r['seconds']:g} s, http load "
          f"{r['http_load_rps']:g} req/s"
          + (f" (achieved {r['http_load']['achieved_rps']:.0f})" if r.get("http_load") else ""))
    b = r.get("beside")
    if b and b["command"]:
        print(f"  beside: {b['command']}" + (f" (exited early, code {b['exited_early_with']})"
                                             if b["exited_early_with"] is not None else ""))
    print(f"  achieved_hz   {r['achieved_hz']:.1f}   cycles {r['cycles']}   overruns "
          f"{r['overruns']} ({r['overrun_pct']:.3f} %)   missed {r['missed_cycles']}"
          f"   io_errors {r['io_errors']}   link-down cycles {r['link_down_cycles']}"
          f"   faults {r['faults']}"
          + (f"   spin {r['spin_us']:.0f} µs" if r.get("spin_us") is not None else ""))
    for key in ("lateness_us", "roundtrip_us", "compute_us", "period_us"):
        d = r[key]
        print(f"  {key:<13} p50 {f(d, 'p50'):>6}  p99 {f(d, 'p99'):>6}  p99.9 {f(d, 'p999'):>6}"
              f"  max {f(d, 'max'):>6}")
    dev = r.get("device") or {}
    for d in dev.get("devices") or ():  # a profile's devices: the round trip of each
        rt = d.get("roundtrip_us") or {}
        print(f"  device {d['name']:<10} {d['url']} unit {d['unit']}: {d['transfers_per_cycle']}"
              f" transfers/cycle (FC {','.join(map(str, d['cycle_functions']))}), round trip "
              f"p50 {f(rt, 'p50')} µs  p99 {f(rt, 'p99')} µs")
    if dev.get("substitutes") is not None:
        print("  substitutes: " + (", ".join(dev["substitutes"]) or "none"))
    cost = r.get("cost") or {}
    cpu = cost.get("cpu_pct") or {}
    if cpu:
        print("  cpu (% of one core): " + ", ".join(
            f"{k} {v:.1f}" for k, v in cpu.items() if v is not None)
            + (f", total {cost['total_cpu_pct']:.1f}" if cost.get("total_cpu_pct") else ""))
    steal = r.get("steal_pct") or {}
    if steal.get("all_cpus") is not None:
        print(f"  host steal: {steal['all_cpus']:.2f} % of all CPUs"
              + (f", {steal['loop_cpu']:.2f} % of the loop's"
                 if steal.get("loop_cpu") is not None else ""))
    if b and b["probe_runs"]:
        print(f"  host: `python -c pass` p50 {b['probe_p50_s']:.3f} s, max {b['probe_max_s']:.3f} s"
              f" over {b['probe_runs']} runs")
    rt = r["realtime"]
    print(f"  realtime: SCHED_FIFO {'yes' if rt.get('sched_fifo') else 'no'}, "
          f"cpu_dma_latency {'held at 0' if rt.get('cpu_dma_latency') else 'no'}, "
          f"mlockall {'yes' if rt.get('mlockall') else 'no'}, "
          f"keep-awake {'on' if rt.get('keep_awake') else 'off'}, "
          f"emulator {(r.get('emulator_priority') or {}).get('policy', '-')}"
          + (f"; loop waited {rt['loop_wait_ms_per_s']:.1f} ms/s for a CPU"
             if rt.get("loop_wait_ms_per_s") is not None else "")
          + ("; RT THROTTLED" if rt.get("throttled") else "")
          + ("; " + "; ".join(rt.get("notes", [])) if rt.get("notes") else ""))
    cpus, kp = rt.get("cpus") or {}, rt.get("kernel_preemption") or {}
    if cpus or kp:
        print(f"  cpus: loop {cpus.get('loop', '-')}, the bench's other threads "
              f"{','.join(map(str, cpus.get('cpus', []))) or '-'}; kernel preemption "
              f"{kp.get('model', 'unknown')}" + (f" ({kp['source']})" if kp.get("source") else "")
              + (f": {kp['note']}" if kp.get("note") else ""))
    ws = r.get("windows") or []
    ew = [w["emulator_wait_ms_per_s"] for w in ws if w.get("emulator_wait_ms_per_s") is not None]
    lw = [w["loop_wait_ms_per_s"] for w in ws if w.get("loop_wait_ms_per_s") is not None]
    if ew or lw:
        print("  run-queue wait, worst 1 s window: "
              + (f"loop {max(lw):.1f} ms/s" if lw else "loop -")
              + (f", emulator {max(ew):.1f} ms/s" if ew else ", emulator -"))
    for prev, w in zip(ws, ws[1:], strict=False):
        if w["faults"] > prev["faults"]:
            print(f"  fault in the window ending at {w['t_s']:.1f} s: run-queue wait loop "
                  f"{w['loop_wait_ms_per_s'] or 0:.1f} ms/s, emulator "
                  f"{w['emulator_wait_ms_per_s'] or 0:.1f} ms/s")
    print(f"  state after: {r['state']}" + (f" (fault: {r['fault']})" if r["fault"] else ""))
    for reason in r.get("fault_reasons", [])[:5]:
        print(f"  fault: {reason}")
    missed = r["targets"]["missed"]
    print("  targets: met" if not missed else "  targets MISSED: " + "; ".join(missed))
    ls = (r.get("steal_pct") or {}).get("loop_cpu")
    if missed and ls is not None and ls >= 0.1:
        print(f"  (the hypervisor took {ls:.2f} % of the loop's CPU meanwhile: {10 * ls:.0f} ms/s"
              " in which no cycle could run)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("timing", help="loop timing against the emulator (like cyclictest)")
    p.add_argument("--rate", type=float, default=1000.0, help="loop rate in Hz (default 1000)")
    p.add_argument("--seconds", type=float, default=10.0, help="measurement time (default 10)")
    p.add_argument("--http-load", type=float, default=0.0, metavar="RPS",
                   help="also load a FastAPI process with RPS requests/s")
    p.add_argument("--rig", default="emulator",
                   help="emulator (default), modbus://HOST:PORT, or profile (--profile's devices)")
    p.add_argument("--design", default="after")
    p.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO")
    p.add_argument("--emulator-priority", choices=PRIORITIES, default="fifo",
                   help="the emulator's scheduling: fifo = SCHED_FIFO 40 on the loop's CPU within "
                        "a CPU budget (default, as `serve`), high = nice -10, normal")
    p.add_argument("--beside", metavar="CMD",
                   help="run the shell command CMD beside the measurement (ended afterwards) and "
                        "probe the host: the wall time of `python -c pass` every second")
    p.add_argument("--plant-step-s", type=float, default=None,
                   help="emulator's internal plant step (default: the emulator's, 0.25 ms)")
    p.add_argument("--profile", help="device profile JSON (device/profile.py)")
    p.add_argument("--keep-awake", action="store_true",
                   help="keep every CPU from halting (a SCHED_IDLE busy loop per CPU, like the "
                        "kernel's idle=poll): what the machine can do without its idle states")
    p.add_argument("--spin-quantile", type=float, default=None, metavar="Q",
                   help="the quantile of the sleep's wake-up overshoot the loop spins for before "
                        "each deadline (default 0.9; higher spins longer, for a lower lateness p99 "
                        "at more CPU)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_timing)
