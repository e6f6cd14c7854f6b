"""Scene primitives under every controller: §8 figures per primitive, and compute per cycle.

    BRAKEBENCH_NO_REALTIME=1 .venv/bin/python bench/bench_scenes.py            # ≈ 3 min
    .venv/bin/python bench/bench_scenes.py --only compute                      # compute only

Each scenario is an experiment document run like ``brakebench run`` (the bench and emulator
processes, lockstep, design ``after``, 1 kHz), so the figures are the run summary's (§8
machinery, control/loopstate.py ``account``):

* max pen: the deepest penetration into any primitive over the run (for a guide: the
  distance beyond its band), mm;
* stuck: time held in a pseudo friction cone against the hand while the hand's target moves
  (``stuck_moving_s``), s;
* max γ: the largest approximation angle, degrees;
* switch jump: the largest |ΔF_disp| between two consecutive cycles in which the set of active
  reference forces changes (from the log), N; median over those switches beside it;
* compute: :func:`compute_cycle` replayed in this process on every logged cycle's brake angles,
  velocity estimate and hand force (plain floats), p50 / p99 µs.

Then compute per cycle with 16 primitives in the scene, against the loop's 1 ms period and the
~50 µs compute aim. Deterministic inputs; the times are the machine's (shared: noisy).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.design import load_design
from brakebench.control.experiment import CONTROLLERS, parse_experiment
from brakebench.control.scene import desired_force_tuple
from brakebench.runtime.logwriter import read_log

from brakebench.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
C = [0.32, 0.05]  # scene centre: inside the ``after`` design's workspace
HAND = {"stiffness_n_per_m": 400.0, "damping_ns_per_m": 10.0}
CIRCLE_PATH = {"kind": "arc", "center_m": C, "radius_m": 0.03, "start_rad": 0.0,
               "end_rad": 2 * math.pi}


def _circle_hand(r: float, press_in_n: float, turns: float = 1.0) -> dict:
    return {**HAND, "start_m": [C[0] + r, C[1]], "segments": [
        {"kind": "hold", "duration_s": 0.2},
        {"kind": "circle", "center_m": C, "radius_m": r, "speed_m_per_s": 0.05, "turns": turns,
         "press_in_n": press_in_n}]}


def scenarios() -> dict[str, dict]:
    wall = json.loads((ROOT / "examples" / "wall_following.json").read_text())
    wall["hand"]["segments"][2]["duration_s"] = 2.0
    hexagon = [[C[0] + 0.03 * math.cos(i * math.pi / 3), C[1] + 0.03 * math.sin(i * math.pi / 3)]
               for i in range(6)]
    square = [[C[0] - 0.015, C[1] - 0.015], [C[0] + 0.015, C[1] - 0.015],
              [C[0] + 0.015, C[1] + 0.015], [C[0] - 0.015, C[1] + 0.015]]
    k = 1e6
    out = {
        "wall (§8)": wall,
        "corner of 2 walls": {
            "walls": [{"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7},
                      {"point_m": [0.3, 0.0], "normal": [0, 1], "stiffness_n_per_m": 1e7}],
            "hand": {**HAND, "start_m": [0.27, 0.05], "segments": [
                {"kind": "hold", "duration_s": 0.2},
                {"kind": "line", "to_m": [0.302, 0.04], "speed_m_per_s": 0.05},
                # slide down the first wall into the corner: lines with a press suffice
                {"kind": "line", "to_m": [0.302, -0.004], "speed_m_per_s": 0.03,
                 "press_n": [3.0, 0.0]},
                {"kind": "hold", "duration_s": 0.5, "press_n": [3.0, -3.0]}]}},
        "circle obstacle": {
            "shapes": [{"kind": "circle", "center_m": C, "radius_m": 0.02, "side": "outside",
                        "stiffness_n_per_m": k}],
            "hand": _circle_hand(0.02, 3.0)},
        "circle enclosure": {
            "shapes": [{"kind": "circle", "center_m": C, "radius_m": 0.03, "side": "inside",
                        "stiffness_n_per_m": k}],
            "hand": _circle_hand(0.03, -3.0)},
        "polygon obstacle (square)": {
            "shapes": [{"kind": "polygon", "vertices_m": square, "side": "outside",
                        "stiffness_n_per_m": k}],
            "hand": _circle_hand(0.02, 3.0)},
        "polygon enclosure (hexagon)": {
            "shapes": [{"kind": "polygon", "vertices_m": hexagon, "side": "inside",
                        "stiffness_n_per_m": k}],
            "hand": _circle_hand(0.03, -3.0)},
        "guide polyline (L)": {
            "shapes": [{"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 2e4,
                        "path": {"kind": "polyline",
                                 "points_m": [[0.26, 0.1], [0.34, 0.1], [0.34, 0.02]]}}],
            "hand": {**HAND, "start_m": [0.26, 0.1], "segments": [
                {"kind": "hold", "duration_s": 0.2},
                {"kind": "follow_path", "speed_m_per_s": 0.05, "press_left_n": 3.0,
                 "path": {"kind": "polyline",
                          "points_m": [[0.26, 0.1], [0.34, 0.1], [0.34, 0.02]]}}]}},
        "guide arc (circle)": {
            "shapes": [{"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 2e4,
                        "path": CIRCLE_PATH}],
            "hand": {**HAND, "start_m": [C[0] + 0.03, C[1]], "segments": [
                {"kind": "hold", "duration_s": 0.2},
                {"kind": "follow_path", "speed_m_per_s": 0.05, "press_left_n": 3.0,
                 "path": CIRCLE_PATH}]}},
    }
    for name, doc in out.items():
        doc.setdefault("name", "scene")
        doc["fidelity"] = {"level": "rigid", "brake_lag": False, "encoder_quantisation": True,
                           "sensor_noise": False}
        doc["control_rate_hz"] = 1000
        parse_experiment(doc)  # fail early, naming the scenario
        out[name] = doc
    return out


def pct(a, q) -> float:
    return float(np.percentile(np.asarray(a), q)) if len(a) else math.nan


def run_one(doc: dict, controller: str, data_dir: Path) -> tuple[dict, object]:
    p = data_dir / "exp.json"
    p.write_text(json.dumps({**doc, "controller": controller}))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli_main(["run", str(p), "--design", "after", "--summary-json",
                       "--data-dir", str(data_dir)])
    summary = json.loads(buf.getvalue().strip().splitlines()[-1])
    if rc != 0:
        raise SystemExit(f"{controller}: run failed: {summary.get('reason')}")
    return summary, read_log(summary["log_path"]).to_pandas()


def switch_jumps(t) -> np.ndarray:
    running = (t["state"].to_numpy() == 2)
    act = t["active"].to_numpy()
    fx, fy = t["fdispx_n"].to_numpy(), t["fdispy_n"].to_numpy()
    sw = np.nonzero((act[1:] != act[:-1]) & running[1:] & running[:-1])[0] + 1
    return np.hypot(fx[sw] - fx[sw - 1], fy[sw] - fy[sw - 1])


def replay_compute(cfg: CycleConfig, scene, t, n_max: int = 4000) -> tuple[list, list]:
    """compute_cycle and the scene alone, µs per call, on the logged cycles' inputs."""
    cols = [f"theta_b{i}_rad" for i in range(1, 5)]
    om = [f"omega_b{i}_rad_per_s" for i in range(1, 5)]
    step = max(1, len(t) // n_max)
    tb = t[cols].to_numpy()[::step].tolist()
    ob = t[om].to_numpy()[::step].tolist()
    fh = t[["fhx_n", "fhy_n"]].to_numpy()[::step].tolist()
    xy = t[["x_m", "y_m", "vx_m_per_s", "vy_m_per_s"]].to_numpy()[::step].tolist()
    pc = time.perf_counter_ns
    full, only = [], []
    for a, b, f, p in zip(tb, ob, fh, xy, strict=True):
        t0 = pc()
        compute_cycle(cfg, scene, a, b, f)
        t1 = pc()
        desired_force_tuple(scene, p[0], p[1], p[2], p[3])
        t2 = pc()
        full.append((t1 - t0) / 1e3)
        only.append((t2 - t1) / 1e3)
    return full, only


def bench_scenes(controllers) -> object:
    design = load_design("after")
    print("\n## Primitives × controllers (lockstep, design after, 1 kHz)\n")
    print("| primitive | controller | max pen mm | stuck s | max γ ° | switches | switch "
          "jump max N | median N | compute p50 µs | p99 µs | scene p50 µs | p99 µs |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    last_log = None
    with tempfile.TemporaryDirectory() as tmp:
        for name, doc in scenarios().items():
            exp = parse_experiment(doc)
            for ctrl in controllers:
                d = Path(tmp) / f"{len(os.listdir(tmp))}"
                d.mkdir()
                s, t = run_one(doc, ctrl, d)
                jumps = switch_jumps(t)
                full, only = replay_compute(CycleConfig(design, ctrl), exp.scene, t)
                print(f"| {name} | {ctrl} | {s['max_penetration_m'] * 1e3:.3f} | "
                      f"{s['stuck_moving_s']:.3f} | {s['max_gamma_deg']:.1f} | {len(jumps)} | "
                      f"{jumps.max() if len(jumps) else 0.0:.2f} | "
                      f"{np.median(jumps) if len(jumps) else 0.0:.2f} | "
                      f"{pct(full, 50):.1f} | {pct(full, 99):.1f} | {pct(only, 50):.2f} | "
                      f"{pct(only, 99):.2f} |", flush=True)
                last_log = t
    return last_log


def sixteen_scenes() -> dict[str, tuple]:
    def polygon(cx, cy, r, n):
        return [[cx + r * math.cos(2 * math.pi * i / n), cy + r * math.sin(2 * math.pi * i / n)]
                for i in range(n)]

    def guide(cx, cy, n):
        pts = [[cx + 0.004 * i, cy + 0.01 * (i % 2)] for i in range(n)]
        return {"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 2e4,
                "path": {"kind": "polyline", "points_m": pts}}

    wall = {"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}
    circle = {"kind": "circle", "center_m": C, "radius_m": 0.02, "side": "outside",
              "stiffness_n_per_m": 1e6}
    docs = {
        "16 walls": {"walls": [wall] * 16},
        "4 walls + 4 circles + 4 octagons + 4 guides (8 points)": {
            "walls": [wall] * 4,
            "shapes": [circle] * 4
            + [{"kind": "polygon", "vertices_m": polygon(0.2, 0.0, 0.02, 8), "side": "outside",
                "stiffness_n_per_m": 1e6}] * 4 + [guide(0.2, 0.1, 8)] * 4},
        "16 polygons of 16 vertices (obstacles, handle outside)": {"shapes": [
            {"kind": "polygon", "vertices_m": polygon(0.2, 0.0, 0.02, 16), "side": "outside",
             "stiffness_n_per_m": 1e6}] * 16},
        "16 polygons of 16 vertices (enclosures, handle outside)": {"shapes": [
            {"kind": "polygon", "vertices_m": polygon(0.2, 0.0, 0.02, 16), "side": "inside",
             "stiffness_n_per_m": 1e6}] * 16},
        "16 guides of 16 points": {"shapes": [guide(0.2, 0.1, 16)] * 16},
    }
    return {k: parse_experiment({"duration_s": 1.0, **v}).scene for k, v in docs.items()}


def bench_sixteen(t) -> None:
    design = load_design("after")
    print("\n## Compute per cycle with 16 primitives (replayed §8 cycles, coercive)\n")
    print("| scene | compute p50 µs | p99 µs | scene p50 µs | p99 µs | p99 / 1 ms period "
          "| p99 / 50 µs aim |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    cfg = CycleConfig(design, "coercive")
    for name, scene in {"1 wall (§8)": parse_experiment(scenarios()["wall (§8)"]).scene,
                        **sixteen_scenes()}.items():
        full, only = replay_compute(cfg, scene, t)
        p99 = pct(full, 99)
        print(f"| {name} | {pct(full, 50):.1f} | {p99:.1f} | {pct(only, 50):.2f} | "
              f"{pct(only, 99):.2f} | {p99 / 1000:.1%} | {p99 / 50:.0%} |", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=("scenes", "compute"))
    ap.add_argument("--controllers", nargs="*", default=list(CONTROLLERS),
                    help="default: every controller in control/ CONTROLLERS")
    args = ap.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"date {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, load "
          f"{Path('/proc/loadavg').read_text().split()[:3]}, controllers {args.controllers}")
    if args.only == "compute":
        with tempfile.TemporaryDirectory() as tmp:
            _, t = run_one(scenarios()["wall (§8)"], "coercive", Path(tmp))
    else:
        t = bench_scenes(args.controllers)
        if args.only == "scenes":
            return 0
        with tempfile.TemporaryDirectory() as tmp:
            _, t = run_one(scenarios()["wall (§8)"], "coercive", Path(tmp))
    bench_sixteen(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
