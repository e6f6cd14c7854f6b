"""§8 figures against the plant step, for both designs, with the CPU cost of each run.

    .venv/bin/python bench/bench_convergence.py --runs runs.jsonl            # every step, both
    .venv/bin/python bench/bench_convergence.py --runs runs.jsonl --design before --steps 1e-5
    .venv/bin/python bench/bench_convergence.py --runs runs.jsonl --table-only

Each run is the §8 script (examples/wall_following.json) in lockstep at 1 kHz against the
in-thread emulator, so its figures are deterministic; only the plant step changes. One JSON line
per run is appended to ``--runs`` (runs already there are not repeated, so a sweep can be split
into short invocations); the tables are printed from that file:

* per design, each figure at each step, the CPU seconds of the run (this process's CPU time:
  emulator, loop and Modbus all run in it), and the error against the finest step;
* the event-driven maxima (max γ, max penetration) as a range over the converged steps (those
  at or below ``--converged-from``, where the continuous figures have settled);
* which steps lie on the front of CPU cost against the error on the four figures, and where
  the ``accuracy`` presets fall on it.

``--static-scan`` prints instead the coercive rule's γ without dynamics, along the §8 wall
(docs/analysis.md, "§8's maximum γ against the paper's 65.8°"): F_d along the wall normal, every
hand-force direction 0–70° off the normal (leaning along −y), Eq. (1)'s signs of a steady slide
along −y, and the bound over every sign pattern.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loop_lockstep import EXAMPLE, figures, run_lockstep  # noqa: E402
from brakebench.control.experiment import ACCURACY_PRESETS  # noqa: E402

STEPS_S = (1e-3, 5e-4, 2.5e-4, 1e-4, 5e-5, 2.5e-5, 1e-5, 5e-6, 2.5e-6)
DESIGNS = ("after", "before")
#: the four figures of the front: key, title, decimals
FOUR = (("max_gamma_deg", "max γ [°]", 1), ("max_penetration_mm", "max penetration [mm]", 3),
        ("stuck_moving_s", "stuck while moving [s]", 3),
        ("distance_along_wall_m", "along wall [m]", 3))
LOCKSTEP_DEFAULT_STEP_S = 1e-3  #: min(period, 1 ms) at 1 kHz
PATH_Y_M = (0.12, -0.08)  #: the §8 script's travel along the wall x = 0.3 m


def _w(design, p):
    """The 2×4 force map W at handle position p, or None where p is not a valid pose."""
    import numpy as np
    from brakebench.control.kinematics import force_map, inverse_kinematics

    pose = inverse_kinematics(design, np.array([p]))
    return None if pose.status[0] != 0 else force_map(design, pose.theta).W[0]


def _scan(design, xw, ys, hand_deg, sign_sets):
    """Largest γ [°] of the coercive rule over wall points, hand directions and sign patterns;
    ``sign_sets(W)`` gives the patterns to try at a point. Returns (γ, y, hand°, label)."""
    import numpy as np
    from brakebench.control.coercive import coercive_choice

    best = (0.0, math.nan, math.nan, "")
    for y in ys:
        w = _w(design, (xw, y))
        if w is None:
            continue
        for signs in sign_sets(w):
            for a in hand_deg:
                fh = (math.cos(math.radians(a)), -math.sin(math.radians(a)))
                c = coercive_choice(list(w[0]), list(w[1]), signs, (-1.0, 0.0), fh)
                if c is not None and math.degrees(c[2]) > best[0]:
                    best = (math.degrees(c[2]), float(y), float(a),
                            f"R{c[0] + 1}{'+' if c[1] > 0 else '-'}")
    return best if np.isfinite(best[1]) else None


def _slide(w):
    """Eq. (1a)'s signs while the handle slides along −y: each brake opposes its rotation."""
    return [tuple(int(-math.copysign(1, o)) if o else 0 for o in w.T @ (0.0, -1.0))]


def _every(_w):
    return itertools.product((-1, 0, 1), repeat=4)


def static_scan() -> None:
    import numpy as np
    from brakebench.control.design import load_design

    path = np.linspace(*PATH_Y_M, 161)
    hand = np.arange(0.0, 70.01, 1.0)
    print("\n| design | wall | hand force off the normal | brake signs | max γ [°] | at y [m], "
          "hand [°], force |\n|---|---|---|---|---:|---|")
    for name in DESIGNS:
        d = load_design(name)
        for xw in (0.2, 0.25, 0.3, 0.35, 0.4, 0.5):
            g = _scan(d, xw, path, hand, _slide)
            print(f"| {name} | x = {xw} m, y {PATH_Y_M[0]}…{PATH_Y_M[1]} m | 0–70° | "
                  f"steady slide −y | {g[0]:.1f} | {g[1]:.4f}, {g[2]:.0f}, {g[3]} |")
        h = math.sqrt(0.6 ** 2 - 0.3 ** 2) - 1e-3
        g = _scan(d, 0.3, np.linspace(h, -h, 161), hand, _slide)
        print(f"| {name} | x = 0.3 m, the whole reachable line | 0–70° | steady slide −y | "
              f"{g[0]:.1f} | {g[1]:.4f}, {g[2]:.0f}, {g[3]} |")
        for a in (50.0, 60.0, 66.0, 70.0):
            g = _scan(d, 0.3, path[::2], [a], _every)
            print(f"| {name} | x = 0.3 m, y {PATH_Y_M[0]}…{PATH_Y_M[1]} m | {a:.0f}° | any of "
                  f"the 81 patterns | {g[0]:.1f} | {g[1]:.4f}, {g[2]:.0f}, {g[3]} |")
        sys.stdout.flush()


def load_runs(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def measure(path: Path, design: str, controller: str, step: float, repeat: int) -> dict:
    """Run ``repeat`` times (the figures must agree: lockstep is deterministic); the CPU and
    wall times are the minimum over the repeats."""
    doc = json.loads(EXAMPLE.read_text())
    cpus, walls, f = [], [], None
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        s, cols = run_lockstep(doc, design, controller, 1000.0, step, "implicit")
        cpus.append(time.process_time() - c0)
        walls.append(time.perf_counter() - w0)
        g = figures(s, cols)
        if f is not None and any(f[k] != g[k] for k, _, _ in FOUR):
            raise SystemExit(f"{design} {step:g} s: a repeat gave other figures")
        f = g
    cpu, wall = min(cpus), min(walls)
    row = {"design": design, "controller": controller, "plant_step_s": step, "cpu_s": cpu,
           "wall_s": wall, **{k: float(f[k]) for k, _, _ in FOUR}}
    with path.open("a") as fh:
        fh.write(json.dumps(row) + "\n")
    return row


def preset_step(name: str) -> float:
    """The lockstep plant step an accuracy preset gives at 1 kHz."""
    return ACCURACY_PRESETS[name].get("plant_step_s", LOCKSTEP_DEFAULT_STEP_S)


def tables(runs: list[dict], controller: str, converged_from: float) -> None:
    for design in DESIGNS:
        rs = sorted((r for r in runs if r["design"] == design and r["controller"] == controller),
                    key=lambda r: -r["plant_step_s"])
        if not rs:
            continue
        ref = rs[-1]
        print(f"\n### {design}, {controller} (errors against {ref['plant_step_s']:g} s)\n")
        print("| plant step [s] | presets | " + " | ".join(t for _, t, _ in FOUR)
              + " | CPU per run [s] | on the front |")
        print("|---:|---|" + "---:|" * (len(FOUR) + 1) + "---|")
        err = [[abs(r[k] - ref[k]) for k, _, _ in FOUR] for r in rs]
        for i, r in enumerate(rs):
            dominated = [rs[j]["plant_step_s"] for j in range(len(rs)) if j != i
                         and rs[j]["cpu_s"] < r["cpu_s"]
                         and all(a <= b for a, b in zip(err[j], err[i], strict=True))]
            front = "yes" if r is ref or not dominated else f"no: {max(dominated):g} s"
            presets = ", ".join(n for n in ACCURACY_PRESETS
                                if abs(preset_step(n) - r["plant_step_s"]) < 1e-12)
            print(f"| {r['plant_step_s']:g} | {presets} | "
                  + " | ".join(f"{r[k]:.{nd}f} ({e:.{nd}f})"
                               for (k, _, nd), e in zip(FOUR, err[i], strict=True))
                  + f" | {r['cpu_s']:.1f} | {front} |")
        conv = [r for r in rs if r["plant_step_s"] <= converged_from * (1 + 1e-9)]
        if not conv:
            continue
        print(f"\nover the steps ≤ {converged_from:g} s ({len(conv)} runs): "
              + "; ".join(f"{t} {min(r[k] for r in conv):.{nd}f}–{max(r[k] for r in conv):.{nd}f}"
                          for k, t, nd in FOUR))
        sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, help="JSON-lines file of runs (appended; required "
                    "unless --static-scan)")
    ap.add_argument("--design", choices=DESIGNS, nargs="+", default=list(DESIGNS))
    ap.add_argument("--controller", default="coercive")
    ap.add_argument("--steps", type=float, nargs="+", default=list(STEPS_S))
    ap.add_argument("--converged-from", type=float, default=1e-4,
                    help="the coarsest step counted in the ranges [s] (default 1e-4)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per step; CPU = their minimum")
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--static-scan", action="store_true",
                    help="the coercive rule's γ along the §8 wall, without dynamics")
    a = ap.parse_args()
    if a.static_scan:
        static_scan()
        return
    if a.runs is None:
        ap.error("--runs is required")
    if not a.table_only:
        run_lockstep(json.loads(EXAMPLE.read_text()), a.design[0], a.controller, 1000.0, 1e-3,
                     "implicit")  # warm-up: imports and compilation are not any step's cost
        done = {(r["design"], r["controller"], r["plant_step_s"]) for r in load_runs(a.runs)}
        for design in a.design:
            for step in a.steps:
                if (design, a.controller, step) in done:
                    continue
                r = measure(a.runs, design, a.controller, step, a.repeat)
                print(f"{design} {step:g} s: cpu {r['cpu_s']:.1f} s, wall {r['wall_s']:.1f} s",
                      file=sys.stderr, flush=True)
    tables(load_runs(a.runs), a.controller, a.converged_from)


if __name__ == "__main__":
    main()
