"""Reference-force switching and path following, measured in the emulated rig (lockstep).

    BRAKEBENCH_NO_REALTIME=1 .venv/bin/python bench/bench_switching.py [--quick] [--json]

Each run is the real loop (:class:`brakebench.control.loop.ControlLoop`) on Modbus TCP against
the emulator in this process, lockstep (one plant period per command: deterministic, as fast
as the CPU allows), rigid fidelity, the design's default profile. Scenarios:

* ``§8 after`` / ``§8 before`` — ``examples/wall_following.json`` (the wall at x = 0.3 m,
  1e7 N/m; press 3 N along +x, follow along −y at 50 mm/s for 4 s);
* ``arc out`` / ``arc in`` — a half-circle guide (centre (0.25, 0.10) m, radius 40 mm, from
  −90° to +90°, band 1 mm, 2e4 N/m) on the ``after`` design; the hand's target runs a half
  circle of radius 50 mm (``out``: it pulls the handle ~4 N outward) or 30 mm (``in``) at
  50 mm/s (the handle on the guide then moves at ~40 mm/s).

Figures over the follow phase (the ``follow_wall`` or ``circle`` segment), from the loop's
full-rate rows:

* switches: changes of the set of reference forces in use (the last non-empty set; a cycle out
  of contact does not end it); jump: |ΔF_disp| between the last cycle in contact before and the
  first after (max, median);
* F_disp rate: RMS of |ΔF_disp|/Δt over consecutive cycles in contact (kN/s) — the "jerk" of
  the displayed force;
* γ: max and mean over cycles that display something; penetration: max (wall: into it;
  guide: beyond the band);
* stuck: time the handle moves slower than 10 mm/s while the target moves;
* path error: wall |x − 0.3 m|, guide distance to the path (RMS, max);
* hand force along the path: RMS of F_h·t (t: the direction of travel along the wall or the
  guide's tangent), what the hand spends to move along it;
* compute: per-cycle time of :func:`brakebench.control.cycle.compute_cycle` replayed on the
  run's own inputs (p50/p99, µs; plain floats).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.guide import nearest
from brakebench.control.loop import LOG_COLUMNS, ControlLoop, LoopConfig
from brakebench.control.passive import ControlParams
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile
from brakebench.emulator.server import run_emulator_in_thread

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "wall_following.json"
C = {name: i for i, name in enumerate(LOG_COLUMNS)}
RUNNING = 2
DEG = math.pi / 180


class Rows:
    """A log sink that keeps the rows in memory."""

    error = None

    def __init__(self):
        self.rows: list[tuple] = []

    def begin(self, experiment_id: str, meta: dict) -> str:
        return ""

    def row(self, values: tuple) -> None:
        self.rows.append(values)

    def end(self, summary: dict) -> None:
        pass


def arc_doc(radius_target_m: float) -> dict:
    c = (0.25, 0.10)
    return {
        "name": "arc_guide", "design": "after", "control_rate_hz": 1000,
        "shapes": [{"kind": "guide", "band_m": 0.001, "stiffness_n_per_m": 2e4,
                    "path": {"kind": "arc", "center_m": list(c), "radius_m": 0.04,
                             "start_rad": -math.pi / 2, "end_rad": math.pi / 2}}],
        "hand": {"start_m": [c[0], c[1] - 0.04], "stiffness_n_per_m": 400.0,
                 "damping_ns_per_m": 10.0,
                 "segments": [
                     {"kind": "hold", "duration_s": 0.2},
                     {"kind": "line", "to_m": [c[0], c[1] - radius_target_m],
                      "speed_m_per_s": 0.05},
                     {"kind": "circle", "center_m": list(c), "radius_m": radius_target_m,
                      "speed_m_per_s": 0.05, "turns": 0.5},
                     {"kind": "hold", "duration_s": 0.3}]},
        "fidelity": {"level": "rigid", "brake_lag": False, "encoder_quantisation": True,
                     "sensor_noise": False},
        "seed": 0,
    }


def wall_doc(design: str) -> dict:
    doc = json.loads(EXAMPLE.read_text())
    doc["design"] = design
    return doc


SCENARIOS = {
    "§8 after": (lambda: wall_doc("after"), 2),
    "§8 before": (lambda: wall_doc("before"), 2),
    "arc out": (lambda: arc_doc(0.05), 2),
    "arc in": (lambda: arc_doc(0.03), 2),
}

#: (label, controller, ControlParams overrides)
SMOOTH = [
    ("approximation", "approximation", {}),
    ("coercive", "coercive", {}),
    ("smooth h=0 T=0", "smooth", {"hysteresis_rad": 0.0, "blend_s": 0.0}),
    ("smooth h=2° T=0", "smooth", {"hysteresis_rad": 2 * DEG, "blend_s": 0.0}),
    ("smooth h=0 T=10ms", "smooth", {"hysteresis_rad": 0.0, "blend_s": 0.010}),
    ("smooth h=2° T=5ms", "smooth", {"hysteresis_rad": 2 * DEG, "blend_s": 0.005}),
    ("smooth h=2° T=10ms (default)", "smooth", {}),
    ("smooth h=2° T=20ms", "smooth", {"hysteresis_rad": 2 * DEG, "blend_s": 0.020}),
    ("smooth h=2° T=50ms", "smooth", {"hysteresis_rad": 2 * DEG, "blend_s": 0.050}),
]
PATHFOLLOW = [
    ("pathfollow (default: 2°, 10 mm)", "pathfollow", {}),
    ("pathfollow 0.5°, 10 mm", "pathfollow", {"deadband_rad": 0.5 * DEG}),
    ("pathfollow 5°, 10 mm", "pathfollow", {"deadband_rad": 5 * DEG}),
    ("pathfollow 2°, 3 mm", "pathfollow", {"converge_m": 0.003}),
    ("pathfollow 2°, 30 mm", "pathfollow", {"converge_m": 0.03}),
]
QUICK = {"approximation", "coercive", "smooth h=2° T=10ms (default)",
         "pathfollow (default: 2°, 10 mm)"}


def run(doc: dict, controller: str, overrides: dict):
    exp = parse_experiment({**doc, "controller": controller})
    design = load_design(exp.design)
    prof = load_profile(None, design.limits)
    params = replace(ControlParams(tau_max_nm=prof.effective_torque_max_nm), **overrides)
    cyc = CycleConfig(design, controller, params, prof.torque_constant_nm_per_a,
                      prof.current_max_a)
    sink = Rows()
    with run_emulator_in_thread(design=exp.design, mode="lockstep", script=doc) as emu:
        dev = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=2.0)
        loop = ControlLoop(dev, cyc, LoopConfig(mode="lockstep", realtime=False,
                                                reconnect_interval_s=0.05), sink=sink)
        loop.start()
        try:
            t_end = time.monotonic() + 30
            while loop._fresh_cycles <= 5 and time.monotonic() < t_end:  # noqa: SLF001
                time.sleep(0.01)
            loop.request("start", "bench", exp)
            t_end = time.monotonic() + 60 + 30 * exp.duration_s
            while loop.last_summary is None and time.monotonic() < t_end:
                time.sleep(0.02)
            summary = loop.last_summary
        finally:
            loop.stop()
    if summary is None or summary["status"] != "completed":
        raise RuntimeError(f"{controller}: run did not complete: {summary}")
    return exp, cyc, [r for r in sink.rows if r[C["state"]] == RUNNING]


def segment_window(exp, index: int) -> tuple[float, float]:
    """Script-time interval of hand segment ``index``."""
    t = 0.0
    pos = exp.hand.start_m
    for i, s in enumerate(exp.hand.segments):
        if s.kind == "line":
            d = math.dist(pos, s.to_m) / s.speed_m_per_s
            pos = s.to_m
        elif s.kind == "circle":
            d = abs(s.turns) * 2 * math.pi * s.radius_m / s.speed_m_per_s
        else:
            d = s.duration_s
        if i == index:
            return t, t + d
        t += d
    raise IndexError(index)


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1)))]


def rms(xs: list[float]) -> float:
    return math.sqrt(sum(v * v for v in xs) / len(xs)) if xs else math.nan


def metrics(exp, cyc, rows, seg: int) -> dict:
    t0 = rows[0][C["t_s"]]
    lo, hi = segment_window(exp, seg)
    guide = exp.shapes[0] if exp.shapes else None
    wall = exp.walls[0] if exp.walls else None
    dt = 1.0 / exp.control_rate_hz
    jumps, rates, gam, err, f_along = [], [], [], [], []
    stuck = 0.0
    pen = 0.0
    in_use = None
    last_f = None
    prev_contact_f = None
    n_switch = 0
    for r in rows:
        t = r[C["t_s"]] - t0
        if not lo <= t <= hi:
            continue
        x, y = r[C["x_m"]], r[C["y_m"]]
        fx, fy = r[C["fdispx_n"]], r[C["fdispy_n"]]
        act = r[C["active"]]
        if act:
            if in_use is not None and act != in_use:
                n_switch += 1
                jumps.append(math.hypot(fx - last_f[0], fy - last_f[1]))
            in_use, last_f = act, (fx, fy)
            if prev_contact_f is not None:
                rates.append(math.hypot(fx - prev_contact_f[0], fy - prev_contact_f[1]) / dt)
            prev_contact_f = (fx, fy)
        else:
            prev_contact_f = None
        g = r[C["gamma_rad"]]
        if act and not math.isnan(g):
            gam.append(g)
        pen = max(pen, r[C["penetration_m"]])
        if math.hypot(r[C["vx_m_per_s"]], r[C["vy_m_per_s"]]) < 0.01:
            stuck += dt
        fhx, fhy = r[C["fhx_n"]], r[C["fhy_n"]]
        if guide is not None:
            n = nearest(guide.path, x, y)
            err.append(n.dist_m)
            f_along.append(fhx * n.tx + fhy * n.ty)
        else:
            nx, ny = wall.normal
            err.append(abs((x - wall.point_m[0]) * nx + (y - wall.point_m[1]) * ny))
            d = exp.hand.segments[seg].direction
            f_along.append(fhx * d[0] + fhy * d[1])
    # compute per cycle, replayed on this run's inputs
    times = []
    mem = None
    perf = time.perf_counter
    for r in rows[: min(len(rows), 3000)]:
        tb = (r[C["theta_b1_rad"]], r[C["theta_b2_rad"]], r[C["theta_b3_rad"]],
              r[C["theta_b4_rad"]])
        om = (r[C["omega_b1_rad_per_s"]], r[C["omega_b2_rad_per_s"]],
              r[C["omega_b3_rad_per_s"]], r[C["omega_b4_rad_per_s"]])
        fh = (r[C["fhx_n"]], r[C["fhy_n"]])
        a = perf()
        res = compute_cycle(cyc, exp.walls, tb, om, fh, exp.shapes, r[C["t_s"]], mem)
        times.append((perf() - a) * 1e6)
        mem = res.memory
    return {
        "switches": n_switch,
        "jump_max_n": max(jumps) if jumps else 0.0,
        "jump_p50_n": _pct(jumps, 0.5) if jumps else 0.0,
        "rate_rms_kn_per_s": rms(rates) / 1e3,
        "gamma_max_deg": math.degrees(max(gam)) if gam else math.nan,
        "gamma_mean_deg": math.degrees(sum(gam) / len(gam)) if gam else math.nan,
        "pen_max_mm": pen * 1e3,
        "stuck_s": stuck,
        "err_rms_mm": rms(err) * 1e3,
        "err_max_mm": max(err) * 1e3,
        "f_along_rms_n": rms(f_along),
        "compute_p50_us": _pct(times, 0.5),
        "compute_p99_us": _pct(times, 0.99),
    }


COLS = [("switches", "switches", "{:d}"), ("jump max N", "jump_max_n", "{:.1f}"),
        ("jump p50 N", "jump_p50_n", "{:.1f}"), ("F_disp rate rms kN/s", "rate_rms_kn_per_s",
                                                 "{:.2f}"),
        ("γ max °", "gamma_max_deg", "{:.1f}"), ("γ mean °", "gamma_mean_deg", "{:.1f}"),
        ("pen. max mm", "pen_max_mm", "{:.3f}"), ("stuck s", "stuck_s", "{:.3f}"),
        ("path err rms mm", "err_rms_mm", "{:.3f}"), ("path err max mm", "err_max_mm", "{:.3f}"),
        ("F_h along rms N", "f_along_rms_n", "{:.2f}"),
        ("compute p50 µs", "compute_p50_us", "{:.1f}"),
        ("compute p99 µs", "compute_p99_us", "{:.1f}")]


def table(title: str, results: list[tuple[str, dict]]) -> str:
    head = "| " + " | ".join(["controller"] + [c[0] for c in COLS]) + " |"
    sep = "|" + "---|" * (len(COLS) + 1)
    lines = [f"\n{title}\n", head, sep]
    for label, m in results:
        cells = []
        for _, key, fmt in COLS:
            v = m[key]
            cells.append("–" if isinstance(v, float) and math.isnan(v) else fmt.format(v))
        lines.append("| " + " | ".join([label] + cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="only the default of each controller")
    ap.add_argument("--only", choices=list(SCENARIOS), action="append")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"# bench_switching  {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  "
          f"load {open('/proc/loadavg').read().split()[:3]}", flush=True)
    out = {}
    for name, (make, seg) in SCENARIOS.items():
        if args.only and name not in args.only:
            continue
        variants = SMOOTH + (PATHFOLLOW if name.startswith("arc") else [])
        results = []
        for label, ctl, over in variants:
            if args.quick and label not in QUICK:
                continue
            exp, cyc, rows = run(make(), ctl, over)
            m = metrics(exp, cyc, rows, seg)
            results.append((label, m))
            print(f"  {name}: {label} done", file=sys.stderr, flush=True)
        out[name] = results
        print(table(name, results), flush=True)
    if args.json:
        print(json.dumps({k: dict(v) for k, v in out.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
