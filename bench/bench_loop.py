"""Loop benchmarks: compute per cycle, velocity filters, control rate vs accuracy, timing, §8.

    .venv/bin/python bench/bench_loop.py                  # everything (≈ 10 min)
    .venv/bin/python bench/bench_loop.py --only compute   # one section: compute | cycle |
                                                          #   wake | process | telemetry |
                                                          #   spin | filters |
                                                          #   rates | convergence | timing | wall
    .venv/bin/python bench/bench_loop.py --only timing --seconds 60
    .venv/bin/python bench/bench_loop.py --only wall --figures docs/figures

Prints markdown tables. Timing figures depend on the machine *and on what else runs on it*:
on a shared VM they are noisy; run ``brakebench timing`` on an idle machine to judge yours.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
from pathlib import Path

import numpy as np

# the §8 sections in lockstep (wall, convergence, rates) and their run: bench/_loop_lockstep.py
from _loop_lockstep import bench_convergence, bench_rates, bench_wall
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.design import load_design
from brakebench.control.estimator import VelocityEstimator, VelocityFilter
from brakebench.control.experiment import parse_wall
from brakebench.control.kinematics import brake_angles, inverse_kinematics


def pct(a, q):
    return float(np.percentile(np.asarray(a), q))


# ------------------------------------------------------------------------------ compute
def bench_compute(n: int = 20000) -> None:
    print("\n## Compute per cycle (µs; estimation + FME + controller), one process, shared CPU\n")
    print("| controller | design | p50 | p99 |")
    print("|---|---|---:|---:|")
    rng = random.Random(1)
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7})
    for dn in ("after", "before"):
        d = load_design(dn)
        ys = np.linspace(-0.08, 0.12, 64)
        pts = np.stack([np.full_like(ys, 0.3005), ys], axis=1)
        tb = brake_angles(inverse_kinematics(d, pts).theta, d.k).tolist()
        for ctrl in ("passive", "approximation", "coercive"):
            cfg = CycleConfig(d, ctrl)
            res = {}
            for name, fn, m in (("fast", compute_cycle, n),):
                est = VelocityEstimator(VelocityFilter())
                ts = []
                pc = time.perf_counter_ns
                for k in range(m):
                    th = tb[k % len(tb)]
                    fh = (3.0 + rng.random(), -1.0 + 2 * rng.random())
                    t0 = pc()
                    om = est.update(k * 1e-3, th) or est.velocity
                    fn(cfg, (wall,), th, om, fh)
                    ts.append((pc() - t0) / 1e3)
                res[name] = ts
            print(f"| {ctrl} | {dn} | {pct(res['fast'], 50):.1f} | {pct(res['fast'], 99):.1f} |")


def _cold(buf: np.ndarray) -> None:
    """Touch one float per 64-byte line of ``buf``: what the cycle's code and data had in the
    caches is evicted (to the size of ``buf``)."""
    buf[::8] += 1.0


def bench_cycle(n_warm: int = 20000, n_cold: int = 2000) -> None:
    """The cycle alone (no estimator), its kernels interpreted against compiled
    (control/kernels/, ``compute_cycle`` against ``CompiledCycle``), warm and
    with the caches evicted before each cycle: a compute micro-benchmark on one CPU.

    Timed by the thread's CPU clock (``time.thread_time_ns``): on a shared host a preemption
    inside a cycle is not the cycle's cost, and the loop thread runs at SCHED_FIFO where none
    happens; the wall-clock p99 is printed beside it."""
    from brakebench.control import cycle as cyc

    from brakebench import jit

    print("\n## The cycle, Python against compiled (µs per cycle; after design, §8 wall, "
          "in contact)\n")
    print(f"CPUs: {os.cpu_count()}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
          f"; cpuidle driver: {_cpuidle()}\n")
    if not jit.available():
        print("numba not installed: nothing to compare")
        return
    cyc.warm_up()
    kernels = jit.compiled("brakebench.control.kernels.cycle")
    d = load_design("after")
    walls = (parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}),)
    ys = np.linspace(-0.08, 0.12, 64)
    pts = np.stack([np.full_like(ys, 0.3005), ys], axis=1)
    tb = brake_angles(inverse_kinematics(d, pts).theta, d.k).tolist()
    rng = random.Random(1)
    oms = [[rng.uniform(-0.5, 0.5) for _ in range(4)] for _ in range(64)]
    fhs = [(3.0 + rng.random(), -1.0 + 2 * rng.random()) for _ in range(64)]
    l2 = np.zeros(4 * 2**20 // 8)  # 4 MiB: twice this VM's L2
    llc = np.zeros(48 * 2**20 // 8)  # 48 MiB: more than its 35.8 MiB L3
    conds = (("back to back", n_warm, None), ("4 MiB touched", n_cold, l2),
             ("48 MiB touched", n_cold, llc), ("time.sleep(0.7 ms)", n_cold, "sleep"))
    cpu, wall = time.thread_time_ns, time.perf_counter_ns
    base = []
    for _ in range(n_warm):
        t0 = cpu()
        base.append((cpu() - t0) / 1e3)
    print(f"The clock pair itself: p50 {pct(base, 50):.2f} µs, p99 {pct(base, 99):.2f} µs "
          "(included in every figure).\n")
    print("| controller | before each cycle | Python CPU p50 | p99 | max | wall p99 "
          "| compiled CPU p50 | p99 | max | wall p99 | compiled core only CPU p50 | p99 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for ctrl in ("passive", "approximation", "coercive"):
        cfg = CycleConfig(d, ctrl)
        for cond, n, pre in conds:
            if ctrl != "coercive" and pre is not None:
                continue
            cc = cyc.CompiledCycle()
            cc(cfg, walls, tb[0], oms[0], fhs[0])  # packs cfg and walls once
            P, (W, S, E) = cyc.pack_config_array(cfg), cyc.pack_scene(walls, (), arrays=True)

            def core_fn(cfg, walls, th, om, fh, P=P, W=W, S=S, E=E, core=kernels.cycle_flat):
                # the compiled call alone: no CycleResult is made of what it returns
                core(P, W, S, E, th[0], th[1], th[2], th[3], om[0], om[1], om[2], om[3], fh[0],
                     fh[1])

            res = {}
            for name, fn in (("python", compute_cycle), ("compiled", cc), ("core", core_fn)):
                ts, ws = [], []
                for k in range(n):
                    if isinstance(pre, str):
                        time.sleep(7e-4)
                    elif pre is not None:
                        _cold(pre)
                    j = k % 64
                    th, om, fh = tb[j], oms[j], fhs[j]
                    w0, t0 = wall(), cpu()
                    fn(cfg, walls, th, om, fh)
                    t1, w1 = cpu(), wall()
                    ts.append((t1 - t0) / 1e3)
                    ws.append((w1 - w0) / 1e3)
                res[name] = (ts, ws)
            (py, pyw), (jt, jtw), (co, _) = res["python"], res["compiled"], res["core"]
            print(f"| {ctrl} | {cond} | {pct(py, 50):.1f} | {pct(py, 99):.1f} | {max(py):.1f} "
                  f"| {pct(pyw, 99):.1f} | {pct(jt, 50):.1f} | {pct(jt, 99):.1f} "
                  f"| {max(jt):.1f} | {pct(jtw, 99):.1f} | {pct(co, 50):.1f} "
                  f"| {pct(co, 99):.1f} |")


def _cpuidle() -> str:
    try:
        return Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        return "?"


def bench_wake(n: int = 3000) -> None:
    """The same cycle computed back to back, right after a 0.7 ms sleep, and after a 0.7 ms
    spin: what a blocking wait (the loop's sleep, a blocking socket read) costs the code that
    runs right after it."""
    print("\n## Compute right after waking (µs; coercive, after design, in contact)\n")
    print(f"cpuidle driver: {_cpuidle()}; CPUs: {os.cpu_count()}; "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| before each cycle | p50 | p99 |")
    print("|---|---:|---:|")
    d = load_design("after")
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7})
    ys = np.linspace(-0.08, 0.12, 64)
    pts = np.stack([np.full_like(ys, 0.3005), ys], axis=1)
    tb = brake_angles(inverse_kinematics(d, pts).theta, d.k).tolist()
    cfg = CycleConfig(d, "coercive")
    pc = time.perf_counter
    for how in ("nothing (back to back)", "time.sleep(0.7 ms)", "spin 0.7 ms"):
        est = VelocityEstimator(VelocityFilter())
        ts = []
        for k in range(n):
            if how.startswith("time.sleep"):
                time.sleep(7e-4)
            elif how.startswith("spin"):
                t_end = pc() + 7e-4
                while pc() < t_end:
                    pass
            th = tb[k % len(tb)]
            t0 = pc()
            om = est.update(k * 1e-3, th) or est.velocity
            compute_cycle(cfg, (wall,), th, om, (3.5, -0.4))
            ts.append((pc() - t0) * 1e6)
        print(f"| {how} | {pct(ts, 50):.1f} | {pct(ts, 99):.1f} |")


# ------------------------------------------------------------------------------ process
def bench_process(n: int = 5000) -> None:
    """The loop's whole per-cycle computation (``ControlLoop._process``: the checks, the
    velocity estimate, the cycle, the next command) of an armed loop, on recorded frames of a
    handle moving beside a wall, by engine: Python; the compiled cycle after the estimate in
    Python (what a ``window`` filter runs; here forced for the default ``lowpass``); the
    compiled cycle with the estimate in one call (``CompiledCycle.step``, the default). Back to
    back and after a 0.7 ms sleep."""
    from brakebench.control.estimator import parse_velocity_filter
    from brakebench.control.loop import ControlLoop, LoopConfig, State
    from brakebench.device.fake import FakeDevice
    from brakebench.device.protocol import SensorFrame

    print("\n## The loop's per-cycle computation, `ControlLoop._process` (µs; armed, coercive, "
          "after design, a 1e5 N/m wall)\n")
    print(f"cpuidle driver: {_cpuidle()}; CPUs: {os.cpu_count()}; "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| engine | before each cycle | p50 | p99 |")
    print("|---|---|---:|---:|")
    d = load_design("after")
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    ys = np.linspace(-0.08, 0.12, 500)
    pts = np.stack([0.3 + 0.002 * np.sin(ys * 40.0), ys], axis=1)
    tb = brake_angles(inverse_kinematics(d, pts).theta, d.k).tolist()
    frames = [SensorFrame(tuple(tb[k % len(tb)]), (3.5, -0.4), 1, 0, k + 1, k * 1e-3)
              for k in range(n)]
    pc = time.perf_counter
    vf = "lowpass"  # the default filter, which the one call computes
    for engine, one_call in (("python", False), ("compiled", False), ("compiled", True)):
        for how in ("back to back", "time.sleep(0.7 ms)"):
            loop = ControlLoop(FakeDevice(), CycleConfig(d, "coercive"),
                               LoopConfig(mode="realtime", realtime=False, cycle_engine=engine,
                                          velocity_filter=parse_velocity_filter(vf),
                                          current_tolerance_a=None),
                               walls=(wall,))
            loop.state = State.ARMED
            if not one_call:  # the estimate in Python, then the cycle
                loop._step = None  # noqa: SLF001
                loop._est = VelocityEstimator(loop.cfg.velocity_filter)  # noqa: SLF001
            for f in frames[:200]:  # warm-up: imports, the compiled overloads
                loop._process(f)  # noqa: SLF001
            loop._est.reset()  # noqa: SLF001
            loop._last_counter = None  # noqa: SLF001
            ts = []
            for f in frames:
                if how != "back to back":
                    time.sleep(7e-4)
                t0 = pc()
                loop._process(f)  # noqa: SLF001
                ts.append((pc() - t0) * 1e6)
            if loop.state is not State.ARMED:
                raise SystemExit(f"process: the loop left ARMED: {loop.fault}")
            label = {"python": "Python", "compiled": "compiled cycle, Python estimate"}[engine]
            if loop._step is not None:  # noqa: SLF001
                label = "one compiled call"
            print(f"| {label} | {how} | {pct(ts, 50):.1f} | {pct(ts, 99):.1f} |")


def bench_telemetry(n: int = 20000) -> None:
    """The loop's decimated telemetry buffer (a deque of 5 000): what one frame costs to keep
    and to expand, and how many young-generation collections filling and churning the buffer
    starts, for the frames as packed bytes (``TelemetryCodec``, as shipped) and as a tuple of
    the same fields (what the buffer held before). Collections counted with ``gc.callbacks``,
    the collector's thresholds left as they are; nothing else allocates meanwhile."""
    import gc
    import timeit
    from collections import deque

    from brakebench.control.loopstate import TelemetryCodec
    from brakebench.device.protocol import SensorFrame

    print(f"\n## The telemetry buffer: {n} frames into a deque of 5 000 (µs, and collections)\n")
    d = load_design("after")
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    tb = tuple(brake_angles(inverse_kinematics(d, np.array([[0.3005, 0.02]])).theta,
                            d.k)[0].tolist())
    frame = SensorFrame(tb, (3.5, -0.4), 1, 0, 1, 0.0)
    r = compute_cycle(CycleConfig(d, "coercive"), (wall,), tb, (0.1, -0.1, 0.0, 0.0),
                      (3.5, -0.4))
    cur = (0.5, 0.2, 0.0, 0.0)
    codec = TelemetryCodec()

    def as_tuple(seq, frame, r, current_a, state, exp_t_s):
        dd = r.decision
        return (seq, frame.t_s, exp_t_s, r.p_m, r.v_m_per_s, r.theta_rad, frame.theta_b_rad,
                frame.force_n, r.fd_n, dd.fx_n, dd.fy_n, dd.gamma_rad, dd.active, dd.pfc,
                dd.slip, dd.mode, tuple(current_a), r.max_penetration_m, state, r.w_rows,
                dd.signs)

    starts = [0]

    def count(phase, info):
        if phase == "start" and info["generation"] == 0:
            starts[0] += 1

    print("| frames kept as | keep one µs | expand one µs | young collections, buffer "
          f"filling (first 5 000) | young collections, buffer full (next {n - 5000}) |")
    print("|---|---:|---:|---:|---:|")
    cfg, tbl = CycleConfig(d, "coercive"), list(tb)
    for name, keep, expand in (("a tuple of the fields", as_tuple, None),
                               ("packed bytes", codec.pack, codec.unpack)):
        t_keep = min(timeit.repeat(lambda keep=keep: keep(1, frame, r, cur, "running", 0.5),
                                   number=20000, repeat=5)) / 20000 * 1e6
        exp_s = "n/a"
        if expand is not None:
            b = keep(1, frame, r, cur, "running", 0.5)
            exp_s = "{:.2f}".format(min(timeit.repeat(lambda b=b, e=expand: e(b), number=20000,
                                                      repeat=5)) / 20000 * 1e6)
        buf: deque = deque(maxlen=5000)
        counts = []
        gc.collect()
        gc.callbacks.append(count)
        try:
            for lo, hi in ((0, 5000), (5000, n)):
                starts[0] = 0
                for k in range(lo, hi):  # a new frame and cycle each time, as in the loop
                    f = SensorFrame(tuple(tbl), (3.5, -0.4), 1, 0, k + 1, k * 1e-3)
                    rk = compute_cycle(cfg, (wall,), f.theta_b_rad, (0.1, -0.1, 0.0, 0.0),
                                       f.force_n)
                    buf.append(keep(k + 1, f, rk, tuple(cur), "running", k * 1e-3))
                counts.append(starts[0])
        finally:
            gc.callbacks.remove(count)
        print(f"| {name} | {t_keep:.2f} | {exp_s} | {counts[0]} | {counts[1]} |")


# ------------------------------------------------------------------------------ spin
def bench_spin(quantiles=(0.99, 0.9, 0.5), seconds: float = 5.0, repeats: int = 3) -> None:
    """The loop's wait before each 1 ms deadline alone (``control.loop.DeadlineWait``: sleep
    to the deadline less the spin, then spin to it, the spin adapted every 256 sleeps) at each
    ``LoopConfig.spin_quantile``, at SCHED_FIFO 50 on the last CPU where permitted. The
    quantiles take turns, so a change in the host hits all."""
    import ctypes

    from brakebench.control.loop import DeadlineWait, LoopConfig

    rt = "SCHED_FIFO 50"
    try:
        ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK 1 ns, as the loop
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (OSError, AttributeError) as exc:
        rt = f"no real-time ({exc})"
    print(f"\n## The spin before each deadline ({rt}; {seconds:g} s per run, {repeats} runs "
          f"per quantile; load average {os.getloadavg()[0]:.1f})\n")
    print("| spin_quantile | CPU per cycle µs (thread, sleep + spin) | spin µs | "
          "lateness p50/p99/p99.9 µs |")
    print("|---:|---|---|---|")
    pc, n = time.perf_counter, int(seconds * 1000)
    rows: dict[float, list] = {q: [] for q in quantiles}
    for _ in range(repeats):
        for q in quantiles:
            wait = DeadlineWait(LoopConfig(spin_quantile=q))
            lat = np.empty(n)
            deadline = pc()
            c0 = time.thread_time()
            for i in range(n):
                deadline += 1e-3
                wait(deadline)
                lat[i] = pc() - deadline
            spin = wait.spin_s
            rows[q].append(((time.thread_time() - c0) / n * 1e6, spin * 1e6,
                            np.percentile(lat, [50, 99, 99.9]) * 1e6))
    for q, rs in rows.items():
        print(f"| {q:g} | {', '.join(f'{r[0]:.0f}' for r in rs)} "
              f"| {', '.join(f'{r[1]:.0f}' for r in rs)} "
              f"| {'; '.join('/'.join(f'{x:.0f}' for x in r[2]) for r in rs)} |")


# ------------------------------------------------------------------------------ filters
def bench_filters() -> None:
    print("\n## Velocity estimators: noise against lag (1 kHz, 40 000 counts/rev, shaft "
          "θ = 0.2 sin(2π·2 t) rad)\n")
    print("| filter | RMS error [rad/s] | noise (RMS of residual after best shift) [rad/s] "
          "| lag [ms] |")
    print("|---|---:|---:|---:|")
    dt, cpr = 1e-3, 40000
    t = np.arange(0, 4.0, dt)
    theta = 0.2 * np.sin(2 * np.pi * 2 * t)
    true_v = 0.2 * 2 * np.pi * 2 * np.cos(2 * np.pi * 2 * t)
    q = np.round(theta * cpr / (2 * np.pi)) * 2 * np.pi / cpr
    cases = [("diff", VelocityFilter(kind="diff")),
             ("window n=4", VelocityFilter(kind="window", window=4)),
             ("window n=10", VelocityFilter(kind="window", window=10)),
             ("lowpass 300 Hz", VelocityFilter(kind="lowpass", cutoff_hz=300)),
             ("lowpass 150 Hz (default)", VelocityFilter(kind="lowpass", cutoff_hz=150)),
             ("lowpass 50 Hz", VelocityFilter(kind="lowpass", cutoff_hz=50))]
    for name, f in cases:
        est = VelocityEstimator(f, n=1)
        v = np.array([est.update(tk, [qk])[0] for tk, qk in zip(t, q, strict=True)])
        sl = slice(500, None)
        rms = float(np.sqrt(np.mean((v[sl] - true_v[sl]) ** 2)))
        best = min(range(0, 40),
                   key=lambda s: np.mean((v[sl][s:] - true_v[sl][: len(v[sl]) - s]) ** 2))
        resid = v[sl][best:] - true_v[sl][: len(v[sl]) - best]
        print(f"| {name} | {rms:.4f} | {float(np.sqrt(np.mean(resid**2))):.4f}"
              f" | {best * dt * 1e3:.0f} |")


# ------------------------------------------------------------------------------ timing
def bench_timing(seconds: float, keep_awake: bool = False) -> None:
    from brakebench.cli.cmd_timing import measure_timing

    print(f"\n## Loop timing over Modbus TCP against the realtime emulator (bench and emulator "
          f"in their own processes; CPU shared with other work; {seconds:g} s at 1 kHz, "
          f"{seconds / 2:g} s at 2 kHz)\n")
    print("| rate | emulator | HTTP load (achieved) | achieved Hz | lateness p50/p99/p99.9 µs "
          "| overruns (%) | missed | FC23 p50/p99 µs | compute p50/p99 µs "
          "| io errors (link-down cycles) | SCHED_FIFO | dma 0 |")
    print("|---:|---|---:|---:|---|---:|---:|---|---|---:|---|---|")
    cases = [(1000.0, "fifo"), (2000.0, "fifo"), (1000.0, "high"), (1000.0, "normal")]
    for rate, prio in cases:
        for rps in (0.0, 300.0):
            secs = seconds if rate == 1000.0 else seconds / 2
            r = measure_timing(rate, secs, rps, emulator_priority=prio, keep_awake=keep_awake)
            lt, rt, ct = r["lateness_us"], r["roundtrip_us"], r["compute_us"]
            load = f"{rps:.0f}" + (f" ({r['http_load']['achieved_rps']:.0f})"
                                   if r.get("http_load") else "")
            emu = {"high": "nice -10", "fifo": "FIFO 40", "normal": "nice 0"}[prio] + (
                ", keep-awake" if keep_awake else "")
            g = lambda d, k: "-" if d.get(k) is None else f"{d[k]:.0f}"  # noqa: E731
            print(f"| {rate:.0f} | {emu} | {load} | {r['achieved_hz']:.1f} | {g(lt, 'p50')}/"
                  f"{g(lt, 'p99')}/{g(lt, 'p999')} | {r['overruns']} ({r['overrun_pct']:.2f}) | "
                  f"{r['missed_cycles']} | {g(rt, 'p50')}/{g(rt, 'p99')} | "
                  f"{g(ct, 'p50')}/{g(ct, 'p99')} | {r['io_errors']} ({r['link_down_cycles']}) | "
                  f"{'yes' if r['realtime'].get('sched_fifo') else 'no'} | "
                  f"{'yes' if r['realtime'].get('cpu_dma_latency') else 'no'} |")
            sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("compute", "cycle", "wake", "process", "telemetry", "spin",
                                       "filters", "rates", "convergence", "timing", "wall"))
    ap.add_argument("--all-rows", action="store_true",
                    help="convergence: all six §8 rows (default: after/coercive only)")
    ap.add_argument("--rate-plant-step-s", type=float, default=2.5e-5,
                    help="rates: the fixed plant step (default 2.5e-5 s)")
    ap.add_argument("--seconds", type=float, default=60.0, help="timing: seconds per case")
    ap.add_argument("--figures", type=Path, default=None, help="wall: write PNGs here")
    ap.add_argument("--keep-awake", action="store_true",
                    help="timing: keep the CPUs from halting (brakebench timing --keep-awake)")
    args = ap.parse_args()
    t0 = time.time()
    sections = [args.only] if args.only else ["compute", "cycle", "wake", "process", "telemetry",
                                              "filters", "rates", "convergence", "wall",
                                              "timing"]
    for s in sections:
        if s == "compute":
            bench_compute()
        elif s == "cycle":
            bench_cycle()
        elif s == "wake":
            bench_wake()
        elif s == "process":
            bench_process()
        elif s == "telemetry":
            bench_telemetry()
        elif s == "spin":
            bench_spin()
        elif s == "filters":
            bench_filters()
        elif s == "rates":
            bench_rates(args.rate_plant_step_s)
        elif s == "convergence":
            cases = ([(d, c) for d in ("after", "before")
                      for c in ("passive", "approximation", "coercive")] if args.all_rows
                     else [("after", "coercive")])
            bench_convergence(cases)
        elif s == "wall":
            bench_wall(args.figures)
        else:
            bench_timing(args.seconds, args.keep_awake)
    print(f"\n(total {time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
