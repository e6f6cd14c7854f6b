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
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_loop import EXAMPLE, figures, run_lockstep  # noqa: E402
from brakebench.control.experiment import ACCURACY_PRESETS  # noqa: E402

STEPS_S = (1e-3, 5e-4, 2.5e-4, 1e-4, 5e-5, 2.5e-5, 1e-5, 5e-6, 2.5e-6)
DESIGNS = ("after", "before")
#: the four figures of the front: key, title, decimals
FOUR = (("max_gamma_deg", "max γ [°]", 1), ("max_penetration_mm", "max penetration [mm]", 3),
        ("stuck_moving_s", "stuck while moving [s]", 3),
        ("distance_along_wall_m", "along wall [m]", 3))
LOCKSTEP_DEFAULT_STEP_S = 1e-3  #: min(period, 1 ms) at 1 kHz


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
    ap.add_argument("--runs", type=Path, required=True, help="JSON-lines file of runs (appended)")
    ap.add_argument("--design", choices=DESIGNS, nargs="+", default=list(DESIGNS))
    ap.add_argument("--controller", default="coercive")
    ap.add_argument("--steps", type=float, nargs="+", default=list(STEPS_S))
    ap.add_argument("--converged-from", type=float, default=1e-4,
                    help="the coarsest step counted in the ranges [s] (default 1e-4)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per step; CPU = their minimum")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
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
